"""Start-up: what ``bcr --help`` and ``bcr list`` load (a fresh interpreter each). The time
itself is the benchmark's to print (``bcr bench startup``), not a test's to assert."""

from __future__ import annotations

import inspect
import json
import subprocess
import sys

HEAVY = ("scipy.stats", "matplotlib", "ray", "pandas", "pytorch_mppi")


def _loaded_after(argv: list[str]) -> set[str]:
    code = ("import json, sys\nimport bcr_torch.cli as cli\n"
            "try:\n    cli.main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "print(json.dumps(sorted(sys.modules)), file=sys.stderr)")
    done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                          check=True)
    return set(json.loads(done.stderr.strip().splitlines()[-1]))


def test_help_loads_neither_torch_nor_any_heavy_library():
    loaded = _loaded_after(["--help"])
    assert "torch" not in loaded and not loaded & set(HEAVY)


def test_list_loads_no_heavy_library_it_does_not_need():
    loaded = _loaded_after(["list"])
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


def test_the_public_names_are_the_objects_of_their_modules():
    """Every lazily exported name is the object its module defines, also after every
    submodule has been imported (a submodule of the same name must not shadow it)."""
    import importlib
    import pkgutil

    import bcr_torch.inference as inference

    import bcr_torch
    import bcr_torch.sweep as sweep

    for package in (sweep, inference):
        for info in pkgutil.iter_modules(package.__path__):
            importlib.import_module(f"{package.__name__}.{info.name}")
    for package in (bcr_torch, inference, sweep):
        exports = getattr(package, "_EXPORTS", {})
        for name in package.__all__:
            value = getattr(package, name)
            if name in exports:
                home = importlib.import_module(exports[name], package.__name__)
                assert value is getattr(home, name), (package.__name__, name)
            assert not inspect.ismodule(value), (package.__name__, name)
        assert set(package.__all__) <= set(dir(package))
