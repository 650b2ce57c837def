"""Benchmarks of the uw360 stages, the timing harness they share, and their recorded results."""
