"""Swing-up episodes: common random numbers (a controller's states against a hand-written loop
over the same noise stream), the success rule on the states, and the summary's interval."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from bcr_torch.analysis.scoring import paired_ratio
from bcr_torch.cli import main
from bcr_torch.controllers.base import Controller
from bcr_torch.running.simulate import PLANT_STREAM
from bcr_torch.running.swingup import (
    SwingUpResult,
    format_summary,
    simulate_swingup,
    strongest_reference,
    summarise_swingup,
    wilson_interval,
)
from bcr_torch.systems.swingup import pendulum_swingup


class ConstantTorque(Controller):
    key = "constant"

    def __init__(self, torque):
        self.torque = torque

    def act(self, x):
        return torch.full((x.shape[0], 1), self.torque, dtype=x.dtype), self.gain


def _by_hand(task, torque, seed):
    """The episode written out: numpy pendulum, noise from the plant stream in step order."""
    gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    theta = task.plant.theta.numpy()
    mass, length, damping = theta.T
    chol = np.linalg.cholesky(task.plant.noise_cov.numpy())
    x = np.tile(task.start.numpy(), (task.num_runs, 1))
    u = np.clip(torque, -task.plant.u_max, task.plant.u_max)
    dt, states = 0.05, []
    for _ in range(task.steps):
        z = torch.randn(task.num_runs, 2, generator=gen, dtype=torch.float64).numpy()
        inertia = mass * length**2
        rate = x[:, 1] + dt * (9.81 / length * np.sin(x[:, 0]) - damping / inertia * x[:, 1]
                               + u / inertia)
        x = np.stack([x[:, 0] + dt * rate, rate], axis=1) + z @ chol.T
        states.append(x)
    return np.stack(states)


def test_every_controller_meets_the_same_noise():
    task = pendulum_swingup(5, seed=4)
    for torque in (0.0, 10.0):  # 10 is clipped to u_max
        result = simulate_swingup(task, ConstantTorque(torque), seed=7)
        np.testing.assert_allclose(result.states.numpy(), _by_hand(task, torque, 7),
                                   rtol=0, atol=1e-12)
        assert bool((result.inputs.abs() <= task.plant.u_max).all())


def test_a_hanging_pendulum_never_succeeds_and_its_cost_is_the_stage_costs_summed():
    task = pendulum_swingup(4, seed=0)
    result = simulate_swingup(task, ConstantTorque(0.0), seed=0)
    assert not bool(result.success.any()) and not bool(result.diverged.any())
    x = torch.cat([task.start.expand(1, 4, 2), result.states[:-1]])
    torch.testing.assert_close(result.cost, task.cost(x, result.inputs))
    summary = summarise_swingup({"constant": result}, dt=0.05)["constant"]
    assert summary["success_rate"] == 0.0 and math.isnan(summary["time_to_success_median"])
    assert summary["cost_mean"] == float(result.cost.sum(0).mean())


def test_the_wilson_interval_is_the_closed_form():
    for wins, n in ((0, 10), (7, 10), (95, 100), (100, 100)):
        z = 1.959963984540054
        p = wins / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        low, high = wilson_interval(wins, n)
        assert math.isclose(low, max(0.0, centre - half), abs_tol=1e-12)
        assert math.isclose(high, min(1.0, centre + half), abs_tol=1e-12)


def _wilson_closed_form(wins, n, z=1.959963984540054):
    p = wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def _fake(success, cost, steps=4):
    """A result of len(success) runs: success_step 2 where True, -1 where not, the total
    cost `cost` spread over the steps."""
    runs = len(success)
    total = torch.tensor(cost, dtype=torch.float64)
    return SwingUpResult(torch.zeros(steps, runs, 2, dtype=torch.float64),
                         torch.zeros(steps, runs, 1, dtype=torch.float64),
                         (total / steps).expand(steps, runs).clone(),
                         torch.tensor([2 if s else -1 for s in success]),
                         torch.zeros(runs, dtype=torch.bool), torch.zeros(runs, dtype=torch.bool),
                         seconds_per_step=0.001)


def test_success_on_solved_is_over_the_runs_the_strongest_reference_solves():
    energy = _fake([1, 1, 1, 1, 1, 1, 1, 0, 1, 1], [10.0] * 10)  # solves 9 of 10
    oracle = _fake([1, 1, 1, 1, 1, 0, 1, 0, 0, 1], [20.0] * 10)  # 7 of 10
    learner = _fake([1, 0, 1, 1, 1, 1, 0, 1, 1, 1], [30.0, 99.0, 30.0, 30.0, 30.0, 30.0, 99.0,
                                                    99.0, 30.0, 30.0])
    results = {"energy-oracle": energy, "oracle": oracle, "ce": learner}
    assert strongest_reference(results) == "energy-oracle"
    summary = summarise_swingup(results, dt=0.05)
    entry = summary["ce"]
    # Solved (by energy-oracle): all but run 7; ce succeeds on 7 of those 9 (not 1, 6).
    assert entry["solved_by"] == "energy-oracle" and entry["solved_runs"] == 9
    assert entry["success_on_solved"] == pytest.approx(7 / 9)
    assert entry["success_rate"] == pytest.approx(8 / 10)
    for (wins, n), key in (((7, 9), "success_on_solved_ci"), ((8, 10), "success_ci")):
        from scipy.stats import binomtest

        scipy_ci = binomtest(wins, n).proportion_ci(0.95, method="wilson")
        assert entry[key] == pytest.approx((scipy_ci.low, scipy_ci.high), abs=1e-12)
        assert entry[key] == pytest.approx(_wilson_closed_form(wins, n), abs=1e-12)
    assert summary["energy-oracle"]["success_on_solved"] == 1.0
    assert summary["oracle"]["success_on_solved"] == pytest.approx(7 / 9)
    # Cost: over the MPPI oracle's, on the runs both solve (0, 2, 3, 4, 9): 30 / 20 each.
    assert entry["cost_reference"] == "oracle" and entry["cost_compared_runs"] == 5
    assert entry["cost_over_oracle"] == pytest.approx(1.5)
    both = np.array([1, 0, 1, 1, 1, 0, 0, 0, 0, 1], dtype=bool)
    expected = paired_ratio(np.where(both, learner.cost.sum(0).numpy(), np.nan),
                            np.where(both, oracle.cost.sum(0).numpy(), np.nan))
    assert entry["cost_over_oracle_ci"] == (expected.low, expected.high)
    # And over energy-oracle's (the strongest), on the runs both solve: 30 / 10 on 7 runs.
    assert entry["cost_over_reference"] == pytest.approx(3.0)
    assert entry["cost_reference_runs"] == 7
    assert "cost_over_reference" not in summarise_swingup(
        {"oracle": oracle, "ce": learner}, dt=0.05)["ce"]  # the oracle is both references
    table = format_summary(summary)
    assert "over the 9 runs energy-oracle solves" in table and "0.78" in table
    assert table.splitlines()[0].split()[:4] == ["controller", "success", "95%", "CI"]


def test_the_strongest_reference_is_the_one_that_solves_most_and_ties_go_to_energy():
    two, three = _fake([1, 1, 0], [1.0] * 3), _fake([1, 1, 1], [1.0] * 3)
    assert strongest_reference({"energy-oracle": two, "oracle": three}) == "oracle"
    assert strongest_reference({"oracle": two, "energy-oracle": two}) == "energy-oracle"
    assert strongest_reference({"ce": three}) is None
    summary = summarise_swingup({"ce": three, "bcr": two}, dt=0.05)
    assert "success_on_solved" not in summary["ce"] and "cost_over_oracle" not in summary["ce"]
    assert "on solved" not in format_summary(summary).splitlines()[-1]
    nothing = summarise_swingup({"oracle": _fake([0, 0, 0], [1.0] * 3), "ce": two}, dt=0.05)
    assert math.isnan(nothing["oracle"]["success_on_solved"])
    assert nothing["oracle"]["solved_runs"] == 0
    assert all(math.isnan(v) for v in nothing["oracle"]["success_on_solved_ci"])


# ------------------------------------------------------------------ `bcr run` of a swing-up
TINY = ["--runs", "3", "--steps", "40", "--quiet", "--set", "mpc.samples=16",
        "--set", "mpc.horizon_s=0.5", "--set", "mpc.draws=2"]


def _results(folder):
    res = json.loads((folder / "results.json").read_text())
    return {key: {k: v for k, v in entry.items() if k != "ms_per_step"}
            for key, entry in res["controllers"].items()}, res


def test_bcr_run_writes_each_controllers_episodes_and_a_rerun_loads_them(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "pendulum-swingup", *TINY, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "success" in printed and "bayes-mpc" in printed
    first, res = _results(out)
    assert list(first) == ["energy-oracle", "oracle", "ce", "bcr", "bayes-mpc"]
    assert all(0.0 <= entry["success_rate"] <= 1.0 for entry in first.values())
    assert all(entry["solved_by"] in ("energy-oracle", "oracle") and "success_on_solved" in entry
               and entry["cost_reference"] == "oracle" for entry in first.values())
    assert (out / "swingup_angles.png").exists()
    assert main(["run", "pendulum-swingup", *TINY, "--out", str(out)]) == 0
    again, resumed = _results(out)
    assert again == first
    # each controller's simulation time survives the resume (it was null for every one)
    seconds = res["wall_seconds_by_controller"]
    assert all(s is not None and s > 0 for s in seconds.values())
    assert resumed["wall_seconds_by_controller"] == pytest.approx(seconds, rel=1e-12)


def test_a_damaged_episodes_file_is_run_again_to_the_same_numbers(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["run", "pendulum-swingup", *TINY, "--controllers", "oracle,bcr", "--out", str(out)]
    assert main(argv) == 0
    first, before = _results(out)
    (out / "bcr-manifest.json").unlink()  # the episodes' own read-back check (no manifest)
    path = out / "episodes_bcr.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # one flipped byte inside a stored array
    path.write_bytes(bytes(data))
    capsys.readouterr()
    assert main(argv) == 0
    assert "episodes_bcr.npz did not read back whole; running bcr again" in \
        capsys.readouterr().err
    again, res = _results(out)
    assert again == first
    # oracle's episodes were loaded: its time as recorded; bcr ran again
    assert res["wall_seconds_by_controller"]["oracle"] == pytest.approx(
        before["wall_seconds_by_controller"]["oracle"], rel=1e-12)
    assert res["wall_seconds_by_controller"]["bcr"] is not None


def test_a_cartpole_swingup_flags_carts_that_leave_the_track(tmp_path):
    """A track of +-1 mm: the first push takes every cart off it; none succeeds, each is
    counted off the track, and its episode costs the penalty from then on."""
    out = tmp_path / "run"
    assert main(["run", "cartpole-swingup", *TINY, "--steps", "60", "--set",
                 "swingup.hold_s=0.2", "--controllers", "oracle", "--set",
                 "swingup.track_limit=0.001", "--out", str(out)]) == 0
    _, res = _results(out)
    entry = res["controllers"]["oracle"]
    assert entry["off_track_runs"] == 3 and entry["success_rate"] == 0.0
    assert entry["cost_median"] > 100.0 * 40  # the penalty on most of the 60 steps


@pytest.mark.parametrize("setting, match", [
    ("swingup.hold_s=100", "swingup.hold_s (100.0 s = 2000 steps"),
    ("swingup.state_weights=[1.0]", "swingup.state_weights must be 2 numbers"),
    ("swingup.track_limit=0", "swingup.track_limit must be > 0"),
    ("mpc.samples=0", "mpc.samples must be >= 1"),
    ("mpc.horizon_s=nan", "mpc.horizon_s must be a number"),
    ("bcr.temperature=\"information\"", "bcr.temperature must be a number for the swing-up"),
    ("plant.type=\"point_mass\"", "does not fit kind 'swingup'"),
])
def test_bad_swingup_settings_exit_2_in_one_line(setting, match, capsys):
    assert main(["run", "pendulum-swingup", *TINY, "--set", setting]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


def test_load_runs_reads_a_swingup_folder(tmp_path):
    """Per run: success, time to success (the results' median is its median over the runs
    that succeeded), the episode's total cost; the manifest vouches for runs.csv."""
    import numpy as _np

    from bcr_torch.analysis.run_table import SWINGUP_COLUMNS, load_runs

    out = tmp_path / "run"
    assert main(["run", "pendulum-swingup", *TINY, "--out", str(out), "--quiet"]) == 0
    table = load_runs(out)
    columns = list(table.columns) if hasattr(table, "columns") else list(table)
    assert columns == list(SWINGUP_COLUMNS)
    summary, _ = _results(out)
    controllers = _np.asarray(table["controller"])
    for key, entry in summary.items():
        mine = controllers == key
        success = _np.asarray(table["success"])[mine]
        assert success.mean() == pytest.approx(entry["success_rate"])
        times = _np.asarray(table["time_to_success"])[mine]
        assert _np.isnan(times[success == 0]).all()
        if success.any():
            assert _np.median(times[success == 1]) == pytest.approx(
                entry["time_to_success_median"])
    manifest = (out / "bcr-manifest.json").read_text()
    assert "runs.csv" in manifest
