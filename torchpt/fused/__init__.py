"""Fused stages of the bounce: one kernel (Triton on CUDA, C on the CPU) in place of a
stage's whole-batch tensor operations, for the scenes it takes; the torch code stays the
reference."""
