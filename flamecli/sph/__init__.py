"""The SPH and PBF numerics: kernels, particle state, the numba set-up (jit), the PBF
stages, the heat operator and the fire stages.  Pure functions over arrays; imports
nothing of flamecli above it."""
