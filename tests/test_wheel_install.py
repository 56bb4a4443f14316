"""A non-editable install works: the wheel carries the experiments and the kernel source."""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_wheel_install_lists_and_runs_experiments(tmp_path):
    wheels = tmp_path / "wheels"
    # Built from a copy without build outputs: a stale build/ folder of an earlier layout
    # would otherwise put files into the wheel that the tree no longer has.
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", ".pytest_cache", "results",
        "runs"))
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-v", "--no-deps",
                            "--no-build-isolation", "-w", str(wheels), str(source)],
                           check=True, capture_output=True, text=True)
    assert "BuildBackendWarning" not in build.stdout + build.stderr  # no folder left out
    (wheel,) = wheels.glob("bcr_torch-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    shipped = sorted(n.removeprefix("bcr_torch/experiments/") for n in names
                     if n.startswith("bcr_torch/experiments/") and n.endswith(".toml"))
    assert shipped == sorted(p.relative_to(ROOT / "experiments").as_posix()
                             for p in (ROOT / "experiments").rglob("*.toml"))
    assert "bcr_torch/control/csrc/dare.cpp" in names
    assert "bcr_torch/inference/csrc/kalman.cpp" in names
    # The backends install inside the package: no top-level `inference` to clobber another's.
    assert not any(n.startswith("inference/") for n in names)
    assert "bcr_torch/inference/kalman.py" in names
    # Every module of every subpackage ships (a subpackage missing from `packages` would
    # not), and nothing else: the wheel's modules are the tree's.
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "bcr_torch").rglob("*.py")}
    modules |= {"bcr_torch/" + p.relative_to(ROOT).as_posix()
                for folder in ("inference", "experiments") for p in (ROOT / folder).rglob("*.py")}
    assert {n for n in names if n.endswith(".py")} == modules
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    site = Path(subprocess.run([str(venv / "bin" / "python"), "-c",
                                "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # torch, pyro and the rest come from this environment through a .pth line (its own .pth
    # files, the editable install of this checkout among them, are not processed there).
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"),
                    "install", "--quiet", "--no-deps", "--no-index", str(wheel)], check=True)
    work = tmp_path / "elsewhere"  # not the checkout: nothing importable from the cwd
    work.mkdir()
    bcr = str(venv / "bin" / "bcr")
    where = subprocess.run([str(venv / "bin" / "python"), "-c",
                            "import bcr_torch; print(bcr_torch.__file__)"], cwd=work,
                           check=True, capture_output=True, text=True).stdout
    assert str(site) in where  # the installed copy, not this checkout
    found = subprocess.run([str(venv / "bin" / "python"), "-c",
                            "import importlib.util as u, bcr_torch.inference as i; "
                            "print(i.__file__, u.find_spec('inference'))"],
                           cwd=work, check=True, capture_output=True, text=True).stdout
    assert str(site) in found and found.strip().endswith("None")
    listed = subprocess.run([bcr, "list"], cwd=work, capture_output=True, text=True)
    assert listed.returncode == 0, listed.stderr
    assert "pointmass" in listed.stdout and "direct-random" in listed.stdout
    run = subprocess.run([bcr, "run", "pointmass", "--runs", "2", "--steps", "5", "--quiet",
                          "--controllers", "ce,bcr"], cwd=work, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "bcr" in run.stdout
    sweep = subprocess.run([bcr, "sweep", "--help"], cwd=work, capture_output=True, text=True)
    assert sweep.returncode == 0 and "--grid" in sweep.stdout
    suite = subprocess.run([bcr, "suite", "--quick", "--systems", "laplacian", "--regimes",
                            "primed", "--controllers", "oracle,ce", "--out", "s", "--quiet",
                            "--workers", "1"], cwd=work, capture_output=True, text=True)
    assert suite.returncode == 0, suite.stderr  # the shipped suite file is found
    assert (work / "s" / "scoreboard.csv").is_file()
