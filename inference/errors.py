"""Exceptions raised at the boundary of the ``inference`` package.

Their home is :mod:`bcr_torch.errors`, the project's one root of bad-input errors (an
``InputError`` is a ValueError: ``except InputError`` catches the backends' errors too); this
module names the two the backends raise.
"""

from __future__ import annotations

from bcr_torch.errors import InferenceInputError, KernelUnavailable

__all__ = ["InferenceInputError", "KernelUnavailable"]
