"""Exceptions raised at the API boundary of ``bcr_torch``.

They subclass builtins so ``except ValueError`` keeps working for users who do not know them.
"""

from __future__ import annotations


class InputError(ValueError):
    """An argument has the wrong shape, value or property; the message names the argument."""


class SolverError(RuntimeError):
    """A solve failed for at least one batch element and the caller asked for ``throw=True``."""


class ConfigError(InputError):
    """A config file or override is malformed; the message names the key."""


class OutputError(OSError):
    """An output file or folder cannot be created or written; the message names it."""


class Interrupted(Exception):
    """Raised after Ctrl-C once the checkpoint is safely written."""


class WorkerDied(Exception):
    """A worker process ended without a result (killed, or out of memory)."""


class ExperimentFailed(Exception):
    """An experiment raised on a worker; the message names it and the error."""
