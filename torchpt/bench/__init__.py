"""Benchmarks: run time against error, Mitsuba comparison, numerical stress."""
