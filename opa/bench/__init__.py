"""Benchmarks behind `opa bench tasks|perception|policy|episode` (timings belong here, never in tests)."""
