"""Plants, the named systems of the literature, plant types for configs, and LQ tasks."""
