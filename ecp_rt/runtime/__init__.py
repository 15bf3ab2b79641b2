"""The real-time run: the fixed-rate loop, its stops, commands, clocks, real-time
settings, timing statistics, the per-tick sample record, and the assembly of a run."""
