"""FRF comparison reports: build the report objects, draw their figures, write HTML."""
