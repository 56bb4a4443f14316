"""Experiment configs (TOML), shipped inside the package as ``bcr_torch.experiments``."""
