"""The docstring examples run as doctests: every module of the package whose source holds one
(found by reading the sources, so a new example is picked up without a list to keep)."""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest


def _modules_with_examples() -> list[str]:
    import bcr_torch.inference

    names = []
    for package in (bcr_torch, bcr_torch.inference):
        root = Path(package.__file__).parent
        for source in sorted(root.rglob("*.py")):
            if ">>> " in source.read_text():
                parts = source.relative_to(root).with_suffix("").parts
                parts = parts[:-1] if parts[-1] == "__init__" else parts
                names.append(".".join((package.__name__, *parts)))
    return sorted(names)


MODULES = _modules_with_examples()


def test_the_examples_are_found():
    assert {"bcr_torch.control.riccati", "bcr_torch.inference.registry"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS,
                             raise_on_error=False, report=True)
    assert result.attempted > 0 and result.failed == 0, result
