"""Public names that import on first use (PEP 562), for packages whose ``__init__`` should not
load every module behind them: importing a light module of the package (the kernel switch,
the errors) or the command line then costs only what it touches."""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str], namespace: dict):
    """``(__getattr__, __dir__)`` for ``package``: ``exports`` maps a public name to the
    module (absolute, or relative to ``package``) that defines it; a name looked up once is
    kept in ``namespace`` (the package's globals) as a plain attribute."""

    def __getattr__(name: str):
        if name in exports:
            value = getattr(importlib.import_module(exports[name], package), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
