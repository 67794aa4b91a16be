"""The built-in operator: a synthesised headset trace sent over a real WebSocket client."""

# The built-in operator's sample rate in the demo and the benchmarks: a Quest's 72 Hz, 0.1 % fast. At 60 Hz every
# sample would land at one point of the 120 Hz tick all run long; at exactly 72 Hz (3 samples per 5 ticks) at three
# points 2.8 ms apart, so arrival -> command was whatever phase the start-up gave (samples waiting a whole tick:
# 0.1-16 % of them in runs of the same code). 0.1 % off sweeps those points across the tick by 1 ms a second: every
# run sees every phase, as a headset's arrivals do through a network's jitter. (Here, not in a submodule: the CLI
# builds its defaults from it without importing the operator.)
OPERATOR_RATE_HZ = 72.07
