"""The ``bcr`` CLI as a user meets it: listing, a tiny run with results, resume, bad input."""

import json
import time

import pytest

from bcr_torch.cli import main


def test_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "pointmass" in out and "direct-random" in out


@pytest.mark.parametrize("argv, match", [
    (["run", "nope"], "unknown experiment 'nope'"),
    (["run", "pointmass", "--backend", "foo"], "unknown backend 'foo'; valid: kalman"),
    (["run", "pointmass", "--controllers", "ce,xx"], "controllers must be one of"),
    (["run", "pointmass", "--runs", "0"], "--runs must be >= 1"),
    (["run", "pointmass", "--set", "nonsense=1"], "unknown config key nonsense"),
    (["run", "pointmass", "--steps", "x"], "invalid int value"),
    (["run", "pointmass", "--set", "posterior.prior_std=0"], "posterior.prior_std must be > 0"),
    (["run", "direct-massless", "--set", "task.cost_noise_std=0"], "cost_noise_std"),
    (["--threads", "0", "list"], "must be between 1 and 1024, got 0"),
    (["run", "pointmass", "--threads", "0"], "must be between 1 and 1024"),
    (["--threads", "100000", "list"], "must be between 1 and 1024, got 100000"),
    (["run", "pointmass", "--seed", "-3"], "seed must be an integer in [0, "),
    (["run", "pointmass", "--set", "task.divergence_bound=nan"], "task.divergence_bound"),
    (["run", "pointmass", "--runs", "1000000", "--controllers", "ce"], "GiB of memory"),
    # Refused from the config's sizes alone (building it would take 80 GB first).
    (["run", "random-plants", "--set", "plant.state_dim=100000"],
     "with n = 100000 states and m = 2 inputs needs about"),
    (["run", "pointmass", "--runs", "2", "--steps", "5", "--out", ""], "--out must name"),
    (["reproduce", "--jobs", "0"], "--jobs must be >= 1, got 0"),
    (["run", "pointmass", "--controllers", ","], "--controllers names no controller"),
    (["sweep", "pointmass", "--controllers", " , ", "--out", "nowhere"],
     "--controllers names no controller (got ' , ')"),
    (["reproduce", "--jobs", "two"], "invalid int value: 'two'"),
])
def test_bad_input_exits_2_with_one_line(argv, match, capsys):
    with pytest.raises(SystemExit) as stop:
        code = main(argv)
        raise SystemExit(code)
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


def test_tiny_run_writes_results_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["run", "random-plants", "--runs", "3", "--steps", "30", "--out", str(out),
            "--quiet", "--controllers", "ce,bcr,oracle"]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["experiment"] == "random-plants"
    assert set(res["controllers"]) == {"ce", "bcr", "oracle"}
    for key in ("gain_error", "cost"):
        assert {"mean", "sem"} <= set(res["controllers"]["bcr"][key])
    assert "failed_solves" in res["controllers"]["ce"] and "wall_seconds" in res
    assert res["paper"]["bcr"] == [0.111, 0.001]
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["seed"] == 0 and "torch" in config["versions"]
    assert (out / "trace_bcr.npz").exists() and (out / "learning_curves.png").exists()
    first = capsys.readouterr().out
    # Same command again: finished controllers are loaded, the numbers are the same.
    assert main(argv) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["controllers"] == res["controllers"]
    assert "random-plants" in first


def test_plot_without_results_is_a_clean_error(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    assert "no config.json" in capsys.readouterr().err


def _takes_ctrl_c():
    """SIGINT's default action in the child, as under a terminal (a test run started as a
    background job passes SIGINT on ignored, which bcr then respects)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("how,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_ctrl_c_saves_and_the_same_command_resumes_exactly(tmp_path, how, code):
    """Ctrl-C and SIGTERM alike: a checkpoint at the next step, one line, 128 + the signal,
    and the same command resumes to the numbers of an uninterrupted run."""
    import signal
    import subprocess
    import sys
    import time

    # Long enough to be still running when the stop arrives (the compiled closed-loop step
    # runs 1200 steps in well under a second).
    common = ["-m", "bcr_torch.cli", "run", "random-plants", "--runs", "3", "--steps", "3000",
              "--controllers", "bcr", "--quiet", "--set", "checkpoint_every=100"]
    ref_dir, run_dir = tmp_path / "ref", tmp_path / "run"
    subprocess.run([sys.executable, *common, "--out", str(ref_dir)], check=True,
                   capture_output=True)
    proc = subprocess.Popen([sys.executable, *common, "--out", str(run_dir)],
                            stderr=subprocess.PIPE, text=True, preexec_fn=_takes_ctrl_c)
    deadline = time.time() + 60
    while not (run_dir / "checkpoint_bcr").exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(getattr(signal, how))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "run the same command again to resume" in err and len(err.splitlines()) == 1
    assert (how == "SIGTERM") == ("stopped by SIGTERM" in err)
    assert any((run_dir / "checkpoint_bcr").glob("state_*.pt"))  # saved at that moment
    subprocess.run([sys.executable, *common, "--out", str(run_dir)], check=True,
                   capture_output=True)
    ref = json.loads((ref_dir / "results.json").read_text())["controllers"]
    got = json.loads((run_dir / "results.json").read_text())["controllers"]
    assert got == ref


def test_results_json_is_strict_json_and_diverged_runs_are_excluded(tmp_path, capsys):
    out = tmp_path / "r"
    # Run 0 of three random plants is held with zero gain by CE and leaves a tight bound.
    argv = ["run", "random-plants", "--runs", "3", "--steps", "40", "--controllers", "ce",
            "--set", "task.divergence_bound=5", "--set", "task.reset_bound=1000",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    text = (out / "results.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    res = json.loads(text)["controllers"]["ce"]
    assert res["diverged_runs"] >= 1
    if res["diverged_runs"] == 3:
        assert res["gain_error"]["mean"] is None


def test_threads_flag_is_accepted_after_the_subcommand(capsys):
    import torch

    before = torch.get_num_threads()
    try:
        assert main(["list", "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_controller_without_stabilizing_gains_says_so(tmp_path, capsys):
    # Unstable plant, CE with the default prior: its estimates rarely have a stabilizing gain.
    from tests.bcr_torch.helpers import linear_plant_config

    config = linear_plant_config(tmp_path, "unstable", "[[1.05, 0.1], [0.0, 1.02]]",
                                 "[[0.0], [0.1]]", runs=4, steps=100, controllers='["ce"]')
    assert main(["run", str(config), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    res = json.loads((tmp_path / "r" / "results.json").read_text())["controllers"]["ce"]
    assert res["failed_solve_fraction"] == res["failed_solves"] / (4 * 100)
    warned = [line for line in capsys.readouterr().err.splitlines() if "stabilizing gain" in line]
    assert (len(warned) == 1) == (res["failed_solve_fraction"] > 0.5)
    assert res["failed_solve_fraction"] > 0.5  # this plant and prior: about 0.75


def test_threads_flag_reaches_the_simulation(monkeypatch):
    import sys

    import torch

    # The package re-exports the function under the module's name.
    simulate_module = sys.modules["bcr_torch.running.simulate"]
    seen = []
    real = simulate_module._simulate

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(simulate_module, "_simulate", spy)
    before = torch.get_num_threads()
    try:
        assert main(["run", "pointmass", "--runs", "2", "--steps", "3", "--quiet",
                     "--controllers", "ce", "--threads", "2"]) == 0
    finally:
        torch.set_num_threads(before)
    assert seen == [2]


def test_ctrl_c_outside_the_step_loop_is_one_line(monkeypatch, capsys):
    import bcr_torch.running.experiment as experiment

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiment, "build_experiment", interrupted)
    assert main(["run", "pointmass", "--runs", "2", "--steps", "3", "--quiet"]) == 130
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "run the same command again" in err


def test_a_zero_paper_mean_gives_no_ratio_instead_of_a_crash(capsys):
    assert main(["run", "pointmass", "--runs", "2", "--steps", "5", "--quiet",
                 "--controllers", "ce,bcr", "--set", "paper.bcr=[0.0, 0.1]",
                 "--set", "paper.ce=[1.0, 0.1]"]) == 0
    assert "ratio" in capsys.readouterr().out


@pytest.mark.parametrize("variable", ["BCR_RICCATI_BACKEND", "BCR_KALMAN_BACKEND"])
def test_a_bad_kernel_switch_fails_at_start_in_one_line(variable, monkeypatch, capsys):
    monkeypatch.setenv(variable, "fortran")
    with pytest.raises(SystemExit) as stop:
        main(["run", "laplacian", "--runs", "2", "--steps", "3"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"{variable} must be one of auto, cpp, torch, got 'fortran'" in err


def test_a_particle_count_does_not_leak_into_svi(capsys):
    """A flat options table written for the particle filter, run under SVI: an error naming
    the option and the backend (it used to become SVI's ELBO draws)."""
    code = main(["run", "laplacian", "--runs", "2", "--steps", "3", "--backend", "svi",
                 "--set", "posterior.options={num_particles = 1000}"])
    assert code == 2
    err = capsys.readouterr().err
    assert "backend 'svi' has no option 'num_particles'" in err and "elbo_draws" in err


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("bcr: error: "), err
    return err


def test_a_huge_integer_and_a_deep_nesting_are_one_line(tmp_path, capsys):
    huge = "9" * 400
    err = _one_line_error(capsys, ["run", "pointmass", "--set", f"plant.mass={huge}"])
    assert "plant.mass must be a number a float can hold" in err
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 3000 + "]" * 3000 + "\n")
    assert "nest too deeply" in _one_line_error(capsys, ["run", str(deep)])
    assert "nests too deeply" in _one_line_error(
        capsys, ["run", "pointmass", "--set", "x=" + "[" * 3000 + "]" * 3000])


def test_a_path_component_too_long_is_one_line(tmp_path, capsys):
    err = _one_line_error(capsys, ["run", "pointmass", "--runs", "2", "--steps", "3",
                                   "--out", str(tmp_path / ("a" * 300))])
    assert "cannot create --out folder" in err and "too long" in err


def test_a_trace_replaced_by_a_folder_is_one_line(tmp_path, capsys):
    args = ["run", "pointmass", "--runs", "2", "--steps", "5", "--quiet", "--controllers",
            "ce", "--out", str(tmp_path / "r")]
    assert main(args) == 0
    capsys.readouterr()
    (tmp_path / "r" / "trace_ce.npz").unlink()
    (tmp_path / "r" / "trace_ce.npz").mkdir()
    assert "is a folder or a link, not a trace file" in _one_line_error(capsys, args)


@pytest.mark.parametrize("address", ["127.0.0.1:1", "auto"])
def test_a_ray_address_without_a_cluster_is_one_line(address, tmp_path, capsys):
    pytest.importorskip("ray")
    start = time.perf_counter()
    err = _one_line_error(capsys, ["sweep", "pointmass", "--seeds", "0", "--set", "runs=2",
                                   "--set", "steps=3", "--engine", "ray", "--address", address,
                                   "--out", str(tmp_path / "s"), "--quiet"])
    assert f"--address {address}:" in err
    assert time.perf_counter() - start < 60  # not ray.init's minutes of waiting


def test_an_inherited_ignored_sigint_stays_ignored_and_sigterm_is_caught():
    """A shell's background job inherits SIGINT ignored: the step loop keeps it so (as the
    suite's driver always did), while SIGTERM still stops it at a step boundary."""
    import signal

    from bcr_torch.running.simulate import _deferred_interrupt

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with _deferred_interrupt() as flag:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGTERM)
            assert flag[0] == signal.SIGTERM
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_unusable_kernel_cache_with_cpp_asked_is_one_line(tmp_path):
    """BCR_RICCATI_BACKEND=cpp where the kernel cannot be built (the cache is not a folder
    that can exist): one line naming the setting, exit 2, no chained traceback."""
    import os
    import subprocess
    import sys

    blocker = tmp_path / "a file"
    blocker.write_text("")
    env = {**os.environ, "BCR_RICCATI_BACKEND": "cpp", "BCR_TORCH_CACHE": str(blocker / "x")}
    done = subprocess.run([sys.executable, "-m", "bcr_torch.cli", "run", "random-plants",
                           "--runs", "2", "--steps", "5", "--quiet"], env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("bcr: error: BCR_RICCATI_BACKEND=cpp but the Riccati kernel")
    assert "Traceback" not in done.stderr and len(done.stderr.splitlines()) == 1


def test_run_figures_flag_draws_all_the_summary_or_none(tmp_path):
    from bcr_torch.cli import main

    drawn = {}
    for figures in ("all", "summary", "none"):
        out = tmp_path / figures
        assert main(["run", "pointmass", "--runs", "2", "--steps", "120", "--controllers",
                     "bcr,oracle", "--quiet", "--figures", figures, "--out", str(out)]) == 0
        drawn[figures] = sorted(p.name for p in out.glob("*.png"))
    assert drawn["none"] == []
    assert drawn["summary"] == ["learning_curves.png", "regret.png"]
    assert set(drawn["summary"]) < set(drawn["all"])
    assert "fig1a_parameter_estimate.png" in drawn["all"]
    import pytest as _pytest

    with _pytest.raises(SystemExit) as stop:
        main(["run", "pointmass", "--figures", "some"])
    assert stop.value.code == 2
