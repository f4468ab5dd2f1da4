"""Example plug-ins for the OPA benchmark: a trivial adaptation method and a noisy-ground-truth
pose estimator (docs/benchmark.md states the two contracts they implement)."""
