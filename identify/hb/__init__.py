"""Harmonic balance of Lur'e loops: the system, the AFT, prediction, Floquet stability,
continuation."""
