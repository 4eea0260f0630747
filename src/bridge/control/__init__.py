"""control: what both a robot and the sim need to execute a chunk — gains, interpolation, safety."""
