"""Exceptions raised at the boundary of the ``inference`` package."""

from __future__ import annotations

# The project's one root of bad-input errors (a ValueError): ``except InputError`` catches the
# backends' errors too. bcr_torch.errors is a leaf module (it imports nothing of the project).
from bcr_torch.errors import InputError

__all__ = ["InferenceInputError", "KernelUnavailable"]


class InferenceInputError(InputError):
    """Bad input to a filter, model, drift or transform.

    The message names the argument, the expected shape or property, and what was received.
    A filter that raises this leaves its state exactly as it was before the call.
    """


class KernelUnavailable(RuntimeError):
    """A compiled kernel was asked for (``BCR_*_BACKEND=cpp`` or ``kernel="cpp"``) and cannot be
    built or loaded here; the message names the setting and why (one line)."""
