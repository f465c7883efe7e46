"""Model fits to measured FRFs: the result, the drive's plant, its dead zone, rational and
vector fitting, parameter files."""
