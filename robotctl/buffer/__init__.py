"""The servo-rate buffer: trajectories of future joint targets in, one target per servo cycle
out; its cross-process transport (ipc) and trajectory files."""
