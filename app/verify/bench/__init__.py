"""Benchmarks behind ``rnav bench``: each prints a table and writes its figures as JSON."""
