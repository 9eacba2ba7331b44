"""Benchmarks: run time against error, render throughput per stage, one profiled batch, the
Mitsuba comparison, numerical stress."""
