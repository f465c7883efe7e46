"""Measurement campaigns: spec, journals, output, run; executors (serial, pool, Dask)."""
