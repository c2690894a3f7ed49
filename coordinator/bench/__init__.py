"""Benchmarks: the engine against its oracle, the fleet under load."""
