"""Benchmarks that print numbers: each times the project against its reference-style baseline."""
