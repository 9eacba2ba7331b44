"""Training jobs that fit torchpt's learnable parts to its own renders.

:mod:`torchpt.training.denoiser`: the À-Trous denoiser's φ's (``torchpt train-denoiser``).
"""
