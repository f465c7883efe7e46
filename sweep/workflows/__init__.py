"""Workflows above the measuring core that use identify: predictions and margins tables,
the heertjes2006 reproduction."""
