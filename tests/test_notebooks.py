"""Every notebook in ``notebooks/`` runs top to bottom (smoke size) and is stored stripped.

Execution: nbclient with kernel ``python3``, ``SMOKE_TEST=1`` and ``OMP_NUM_THREADS=1`` in the
environment, working directory a temporary folder (so no output lands in the repository).
The ``python3`` kernel spec is written into a temporary Jupyter data folder for *this*
interpreter and put first on ``JUPYTER_PATH``, so the test never picks up a ``python3`` kernel
of another Python (e.g. one in ``~/.local/share/jupyter``) and works on a fresh venv.

Stripped: no outputs, no execution counts (our stand-in for nbstripout). To strip a notebook:
``nbformat`` read, clear ``outputs`` and ``execution_count`` of every code cell, write.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 300
KERNEL = "python3"


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """A ``python3`` kernel spec for this interpreter, first on ``JUPYTER_PATH``."""
    pytest.importorskip("ipykernel")
    from ipykernel.kernelspec import install

    prefix = tmp_path_factory.mktemp("jupyter")
    install(kernel_name=KERNEL, prefix=str(prefix))
    data_dir = prefix / "share" / "jupyter"
    saved = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "SMOKE_TEST", "OMP_NUM_THREADS")}
    os.environ["JUPYTER_PATH"] = os.pathsep.join(
        p for p in (str(data_dir), saved["JUPYTER_PATH"]) if p)
    os.environ["SMOKE_TEST"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        yield data_dir
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def test_kernel_spec_runs_this_interpreter(kernel_env):
    from jupyter_client.kernelspec import KernelSpecManager

    spec = KernelSpecManager().get_kernel_spec(KERNEL)
    assert Path(spec.resource_dir).is_relative_to(kernel_env), spec.resource_dir
    assert Path(spec.argv[0]).resolve() == Path(sys.executable).resolve(), spec.argv


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, kernel_env, tmp_path):
    nbclient = pytest.importorskip("nbclient")
    notebook = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        notebook, kernel_name=KERNEL, timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError naming the failing cell


def test_notebooks_exist():
    assert NOTEBOOKS, "no notebooks found in notebooks/"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_stripped(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    dirty = [i for i, cell in enumerate(notebook.cells) if cell.cell_type == "code"
             and (cell.get("outputs") or cell.get("execution_count") is not None)]
    assert not dirty, f"{path.name}: cells {dirty} carry outputs or execution counts"
    # Stray outputs can also hide in the raw JSON (e.g. a hand-edited file).
    raw = json.loads(path.read_text())
    assert all(not c.get("outputs") for c in raw["cells"] if c["cell_type"] == "code")
