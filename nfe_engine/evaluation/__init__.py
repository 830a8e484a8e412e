"""Measuring: the model against the synthetic oracle (`nfe eval`), edits and inversion, and benchmarks (`nfe bench`)."""
