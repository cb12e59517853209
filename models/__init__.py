"""Models: the BP-HMM, emission families, the POMDP container, the driver-assistance testbed."""
