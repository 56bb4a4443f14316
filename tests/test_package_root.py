"""One package root: the checkout's inference/ and experiments/ folders are importable as
bcr_torch.inference and bcr_torch.experiments (pyproject's package-dir mapping), nothing else
of the checkout is, and each class has one identity."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

PROBE = """
import importlib
import bcr_torch, bcr_torch.errors, bcr_torch.inference, bcr_torch.experiments
for name in ("bcr_torch.bcr_torch", "bcr_torch.tests", "bcr_torch.notebooks"):
    try:
        importlib.import_module(name)
    except ModuleNotFoundError:
        continue
    raise SystemExit(f"{name} imported")
assert bcr_torch.inference.InferenceInputError is bcr_torch.errors.InferenceInputError
assert issubclass(bcr_torch.errors.InferenceInputError, bcr_torch.errors.InputError)
print(bcr_torch.inference.__file__)
"""


def test_the_checkout_has_one_package_root():
    # From the checkout's root, where the folders beside bcr_torch/ are on the cwd's path.
    done = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert Path(done.stdout.strip()) == ROOT / "inference" / "__init__.py"


def test_control_code_imports_no_private_helper_of_the_backends():
    """The helpers both sides use live in bcr_torch.support, not in inference's private
    modules (the compiled Kalman kernel is the backends' own, selected from the control
    side)."""
    private = ("inference._registry", "inference._lazy", "inference._cpp_build",
               "inference._checks")
    offenders = [str(path.relative_to(ROOT)) for path in (ROOT / "bcr_torch").rglob("*.py")
                 if any(name in path.read_text() for name in private)]
    assert offenders == []
