"""What checks rnav: fault injection, generated bad input, the benchmarks."""
