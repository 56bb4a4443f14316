"""Generic Bayesian filtering of slowly drifting parameters."""
