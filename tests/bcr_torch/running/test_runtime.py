"""No global side effects: whatever the library sets for a while, the caller gets back."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from bcr_torch.controllers import Oracle
from bcr_torch.running.runtime import flush_denormal, flush_denormal_enabled, intra_op_threads
from bcr_torch.running.simulate import simulate


@pytest.fixture
def restore_torch_settings():
    threads, flush = torch.get_num_threads(), flush_denormal_enabled()
    yield
    torch.set_num_threads(threads)
    torch.set_flush_denormal(flush)


@pytest.mark.parametrize("caller_flushes", [True, False])
def test_simulate_restores_the_callers_flush_denormal(scalar_task, caller_flushes,
                                                      restore_torch_settings):
    torch.set_flush_denormal(caller_flushes)
    seen = []
    simulate(scalar_task, Oracle(), 3, seed=0, progress=lambda k: seen.append(
        flush_denormal_enabled()))
    assert seen == [True, True, True]  # flushing inside the loop
    assert flush_denormal_enabled() == caller_flushes
    tiny = torch.tensor([2.5e-310], dtype=torch.float64)
    assert bool((tiny * 1.0 == 0).item()) == caller_flushes  # checked by arithmetic itself


def test_simulate_runs_with_the_given_threads_and_restores_them(scalar_task,
                                                                restore_torch_settings):
    torch.set_num_threads(2)
    seen = []
    simulate(scalar_task, Oracle(), 2, seed=0, threads=1,
             progress=lambda k: seen.append(torch.get_num_threads()))
    assert seen == [1, 1] and torch.get_num_threads() == 2
    simulate(scalar_task, Oracle(), 1, seed=0, threads=None,
             progress=lambda k: seen.append(torch.get_num_threads()))
    assert seen[-1] == 2


def test_settings_come_back_after_an_error(restore_torch_settings):
    torch.set_flush_denormal(False)
    torch.set_num_threads(2)
    with pytest.raises(RuntimeError), intra_op_threads(1), flush_denormal():
        assert torch.get_num_threads() == 1 and flush_denormal_enabled()
        raise RuntimeError("boom")
    assert torch.get_num_threads() == 2 and not flush_denormal_enabled()
    with pytest.raises(ValueError, match="threads"):
        with intra_op_threads(0):
            pass


def test_importing_and_plotting_leave_matplotlib_and_torch_defaults_alone(tmp_path):
    code = (
        "import matplotlib, torch\n"
        "matplotlib.use('svg')\n"
        "import bcr_torch, bcr_torch.running.plots, bcr_torch.benchmarks.timing as t\n"
        "from bcr_torch.cli import main\n"
        f"assert main(['run', 'random-plants', '--runs', '2', '--steps', '6', '--quiet', "
        f"'--controllers', 'ce', '--out', {str(tmp_path / 'r')!r}]) == 0\n"
        "with t.pinned_threads():\n"
        "    pass\n"
        "print(matplotlib.get_backend(), torch.get_default_dtype())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[-1].split() == ["svg", "torch.float32"]
    assert (tmp_path / "r" / "learning_curves.png").stat().st_size > 0


def test_thread_settings_have_one_home():
    """Only bcr_torch/running/runtime.py sets torch's or BLAS's thread counts; the CLI, the
    sweep cells and the benchmarks go through its context manager."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[3] / "bcr_torch"
    setters = ("set_num_threads(", "threadpool_limits(")
    offenders = sorted(str(p.relative_to(root)) for p in root.rglob("*.py")
                       if p.name != "runtime.py" and any(s in p.read_text() for s in setters))
    assert offenders == []


def test_intra_op_threads_with_blas_restores_both_counts():
    import torch
    from threadpoolctl import threadpool_info

    from bcr_torch.running.runtime import intra_op_threads

    before_torch = torch.get_num_threads()
    before_blas = sorted(p["num_threads"] for p in threadpool_info())
    with intra_op_threads(1, blas=True):
        assert torch.get_num_threads() == 1
        assert all(p["num_threads"] == 1 for p in threadpool_info())
    assert torch.get_num_threads() == before_torch
    assert sorted(p["num_threads"] for p in threadpool_info()) == before_blas


def test_the_kernel_list_has_one_home():
    """The CLI's defaults, config.json's record and the resume check read one list."""
    from pathlib import Path

    from bcr_torch.running.kernels import compiled_kernels, kernels_in_use

    assert set(compiled_kernels()) == set(kernels_in_use()) == {"riccati", "kalman", "loop"}
    root = Path(__file__).resolve().parents[3] / "bcr_torch"
    listing = [str(p.relative_to(root)) for p in root.rglob("*.py")
               if "riccati_kernel.KERNEL, _kalman_kernel.KERNEL" in p.read_text()
               or '"riccati": riccati_kernel.KERNEL' in p.read_text()]
    assert listing == ["running/kernels.py"]
