"""Benchmarks of the project (`pmcore bench ...`): figures printed and written as JSON."""
