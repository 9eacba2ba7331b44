"""Geometry: packed primitives, transforms, intersection kernels and accelerators."""
