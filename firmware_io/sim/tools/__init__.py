"""Commands that drive the simulated cell or read its truth (scan, benchmarks)."""
