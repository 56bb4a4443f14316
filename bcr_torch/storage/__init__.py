"""Files of a run: atomic writes, checkpoints and the trace of a finished run."""
