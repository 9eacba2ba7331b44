"""Fused CUDA stages of the bounce: one Triton kernel in place of a stage's whole-batch
tensor operations, for the scenes it takes; the torch code stays the reference."""
