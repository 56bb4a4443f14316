"""Exceptions raised at the API boundary of ``bcr_torch``.

They subclass builtins so ``except ValueError`` keeps working for users who do not know them.
"""

from __future__ import annotations

import signal


class InputError(ValueError):
    """An argument has the wrong shape, value or property; the message names the argument."""


class InferenceInputError(InputError):
    """Bad input to a filter, model, drift or transform of :mod:`bcr_torch.inference`.

    The message names the argument, the expected shape or property, and what was received.
    A filter that raises this leaves its state exactly as it was before the call.
    """


class KernelUnavailable(RuntimeError):
    """A compiled kernel was asked for (``BCR_*_BACKEND=cpp`` or ``kernel="cpp"``) and cannot be
    built or loaded here; the message names the setting and why (one line)."""


class SolverError(RuntimeError):
    """A solve failed for at least one batch element and the caller asked for ``throw=True``."""


class ConfigError(InputError):
    """A config file or override is malformed; the message names the key."""


class OutputError(OSError):
    """An output file or folder cannot be created or written; the message names it."""


class Interrupted(Exception):
    """Raised after Ctrl-C (SIGINT) or SIGTERM once the checkpoint is safely written;
    ``signum`` is the signal (the command line exits with 128 + it: 130 or 143)."""

    def __init__(self, message: str, signum: int = signal.SIGINT):
        super().__init__(message)
        self.signum = int(signum)


class Terminated(KeyboardInterrupt):
    """SIGTERM where no step loop catches it (set-up, saving, a sweep's driver): handled as a
    Ctrl-C is, by every ``except KeyboardInterrupt``, and exits with 143 instead of 130."""


class WorkerDied(Exception):
    """A worker process ended without a result (killed, or out of memory)."""


class ExperimentFailed(Exception):
    """An experiment raised on a worker; the message names it and the error."""
