"""``bcr suite`` as a user runs it: a small suite file, the scoreboard recomputed from the
cells' traces with numpy, resume, regimes that do not apply, bad input."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from bcr_torch.cli import main
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.storage.trace import load_trace
from bcr_torch.suite.plan import load_suite, plan_suite, system_info
from bcr_torch.suite.regimes import PIN_STD, REGIMES
from bcr_torch.sweep.grid import SweepError

SUITE = """
description = "two systems, two regimes"
base = "laplacian"
systems = ["laplacian", "random"]
regimes = ["primed", "known-F"]
controllers = ["oracle", "ce", "ce-explore", "bcr"]
explore_levels = [0.3, 1.0]
seeds = "0-1"
runs = 3
steps = 40
[quick]
seeds = "0"
runs = 2
steps = 20
"""


# ce-explore runs once per explore level, each an ordinary controller of the cell.
LABELS = ("oracle", "ce", "ce-explore(sigma0=0.3)", "ce-explore(sigma0=1)", "bcr")


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("suite")
    (root / "small.toml").write_text(SUITE)
    out = root / "out"
    code = main(["suite", str(root / "small.toml"), "--out", str(out), "--workers", "2",
                 "--quiet"])
    return root, out, code


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_the_scoreboard_is_the_pooled_paired_regret_of_the_traces(suite_run, capsys):
    root, out, code = suite_run
    assert code == 0
    rows = {(r["system"], r["regime"], r["controller"]): r
            for r in _rows(out / "scoreboard.csv")}
    # random x known-F does not apply (one plant per run): left out, the rest are there.
    assert {(s, g) for s, g, _ in rows} == {("laplacian", "primed"), ("laplacian", "known-F"),
                                            ("random", "primed")}
    checked = 0
    for system, regime in [("laplacian", "primed"), ("laplacian", "known-F")]:
        regrets = {}
        for key in LABELS:
            per_seed = []
            for seed in (0, 1):
                folder = out / "cells" / f"system={system}__regime={regime}__seed={seed}"
                trace = load_trace(folder / f"trace_{key}.npz").cost.numpy()
                oracle = load_trace(folder / "trace_oracle.npz").cost.numpy()
                per_seed.append((trace - oracle).sum(0))  # independent of runs.csv
            regrets[key] = np.concatenate(per_seed)
        for key, values in regrets.items():
            row = rows[(system, regime, key)]
            assert int(row["runs"]) == 6
            np.testing.assert_allclose(float(row["regret_vs_oracle_mean"]), values.mean(),
                                       rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(float(row["regret_vs_oracle_median"]),
                                       np.median(values), rtol=1e-12, atol=1e-12)
        baselines = [k for k in LABELS if k.startswith("ce")]
        best = min(baselines, key=lambda k: regrets[k].mean())
        best_median = min(baselines, key=lambda k: np.median(regrets[k]))
        bcr = rows[(system, regime, "bcr")]
        assert bcr["best_ce_baseline"] == best
        assert bcr["best_ce_baseline_median"] == best_median
        assert int(bcr["excluded_runs"]) == 0
        if np.median(regrets[best_median]) > 0:
            np.testing.assert_allclose(float(bcr["median_ratio_to_best_ce"]),
                                       np.median(regrets["bcr"])
                                       / np.median(regrets[best_median]), rtol=1e-12)
            assert (float(bcr["median_ratio_ci95_low"]) <= float(bcr["median_ratio_to_best_ce"])
                    <= float(bcr["median_ratio_ci95_high"]))
        if regrets[best].mean() <= 0:  # a baseline that beat the oracle: no ratio to speak of
            assert bcr["ratio_to_best_ce"] == bcr["ratio_ci95_low"] == ""
            continue
        np.testing.assert_allclose(float(bcr["ratio_to_best_ce"]),
                                   regrets["bcr"].mean() / regrets[best].mean(), rtol=1e-12)
        low, high = float(bcr["ratio_ci95_low"]), float(bcr["ratio_ci95_high"])
        assert low <= float(bcr["ratio_to_best_ce"]) <= high
        checked += 1
    assert checked >= 1
    J = float(rows[("laplacian", "primed", "ce")]["J_star"])
    np.testing.assert_allclose(J, float(build_task(load_config("laplacian")).optimal_cost[0]),
                               rtol=1e-12)
    md = (out / "scoreboard.md").read_text()
    assert "Ratio of mean regrets" in md and "Ratio of median regrets" in md
    assert "## primed" in md and "## known-F" in md and "random x known-F" in md
    assert (out / "scoreboard.png").stat().st_size > 1000


def test_known_f_pins_f_and_learns_g(suite_run):
    _, out, _ = suite_run
    cfg = json.loads((out / "cells" / "system=laplacian__regime=known-F__seed=0" /
                      "config.json").read_text())["config"]
    std = np.array(cfg["posterior"]["prior_std"])
    mean = np.array(cfg["posterior"]["prior_mean"])
    F = system_info("laplacian").F.numpy()
    np.testing.assert_array_equal(mean[:, :3], F)
    assert (std[:, :3] == PIN_STD).all() and (std[:, 3:] == 1.0).all()
    assert cfg["task"]["prime_steps"] == 0


def test_the_same_command_resumes_without_rerunning(suite_run, capsys):
    root, out, _ = suite_run
    before = (out / "scoreboard.csv").read_text()
    assert main(["suite", str(root / "small.toml"), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr()
    assert "(0 now, 6 before)" in printed.out
    assert "random x known-F left out" in printed.err
    assert (out / "scoreboard.csv").read_text() == before


def test_quick_takes_the_smoke_size_and_says_so(tmp_path, capsys):
    (tmp_path / "small.toml").write_text(SUITE)
    spec = load_suite(str(tmp_path / "small.toml"), quick=True)
    assert (spec.runs, spec.steps, spec.seeds) == (2, 20, [0])
    code = main(["suite", str(tmp_path / "small.toml"), "--quick", "--systems", "laplacian",
                 "--regimes", "primed", "--controllers", "oracle,ce", "--out",
                 str(tmp_path / "q"), "--quiet", "--workers", "1"])
    assert code == 0
    assert "smoke size" in capsys.readouterr().err
    assert "smoke size" in (tmp_path / "q" / "scoreboard.md").read_text()


def test_runs_and_steps_flags_replace_the_files_sizes(tmp_path):
    (tmp_path / "small.toml").write_text(SUITE)
    spec = load_suite(str(tmp_path / "small.toml"), quick=True, runs=3, steps=7)
    assert (spec.runs, spec.steps) == (3, 7)
    plan, _ = plan_suite(spec)
    assert {(c.config["runs"], c.config["steps"]) for c in plan.cells} == {(3, 7)}
    for bad in (0, -1, True):
        with pytest.raises(SweepError, match="--runs"):
            load_suite(str(tmp_path / "small.toml"), runs=bad)


def test_the_cells_run_each_explore_level_in_units_of_the_noise_scale(suite_run):
    _, out, _ = suite_run
    folder = out / "cells" / "system=laplacian__regime=primed__seed=0"
    cfg = json.loads((folder / "config.json").read_text())["config"]
    assert cfg["controllers"] == list(LABELS)
    assert cfg["explore"]["scale"] == "noise"
    results = json.loads((folder / "results.json").read_text())
    assert set(LABELS) <= set(results["controllers"])


def test_the_scoreboard_figure_draws_either_statistic(suite_run, tmp_path):
    from bcr_torch.suite.scoreboard import build_scoreboard, scoreboard_figure

    _, out, _ = suite_run
    rows = build_scoreboard(out, json.loads((out / "sweep.json").read_text()))
    for statistic in ("mean", "median"):
        scoreboard_figure(rows, list(LABELS), tmp_path / f"{statistic}.png", statistic)
        assert (tmp_path / f"{statistic}.png").stat().st_size > 1000


def test_the_default_and_stress_suites_plan_every_regime_between_them():
    planned = set()
    for name in ("default", "stress"):
        plan, skipped = plan_suite(load_suite(name, quick=True))
        assert len({dict(c.settings)["system"] for c in plan.cells}) >= 8
        planned |= {dict(c.settings)["regime"] for c in plan.cells}
        assert all(s["reason"] for s in skipped)
    assert planned == set(REGIMES)


def test_the_stress_regimes_change_only_what_they_name():
    """Against the catalogue's own matrices: noise x0.01 / x100 of the system's noise, the
    prior std 0.1 / 10, the prior mean [F, -G]; each primed and unprimed."""
    from bcr_torch.systems.catalogue import MATRIX_SYSTEMS

    def config(regime, system="uav"):
        info = system_info(system)
        return load_config("laplacian", [*_system_overrides(system),
                                         *REGIMES[regime].overrides(info, 1000)])

    uav = MATRIX_SYSTEMS["uav"]
    for start, prime_steps in (("primed", 100), ("unprimed", 0)):
        for name, factor in (("low", 0.01), ("high", 100.0)):
            cfg = config(f"noise-{name}-{start}")
            np.testing.assert_allclose(cfg.plant.noise_cov, factor * np.eye(4), rtol=1e-15)
            assert cfg.task.prime_steps == prime_steps
        for name, std in (("narrow", 0.1), ("broad", 10.0)):
            assert config(f"prior-{name}-{start}").posterior.prior_std == std
        mean = np.array(config(f"wrong-sign-{start}").posterior.prior_mean)
        np.testing.assert_array_equal(mean, np.hstack([uav.F, -np.array(uav.G)]))
    assert isinstance(REGIMES["wrong-sign-primed"].overrides(system_info("random"), 10), str)
    assert isinstance(REGIMES["noise-low-unprimed"].overrides(system_info("point-mass"), 10),
                      str)


def _system_overrides(system: str) -> list[str]:
    from bcr_torch.systems.catalogue import SYSTEMS

    s = SYSTEMS[system]
    over = [f'plant.type="{s.plant["type"]}"', "plant.F=[]", "plant.G=[]", "plant.noise_cov=[]"]
    for key in ("Q", "R"):
        over.append(f"cost.{key}={json.dumps(s.cost[key])}")
    return over


@pytest.mark.parametrize("argv, match", [
    (["--systems", "nope"], "--systems: unknown name 'nope'"),
    (["--regimes", "primed,primed"], "--regimes: a name repeats"),
    (["--controllers", ","], "--controllers: no names given"),
    (["--seeds", "3-1"], "--seeds '3-1': the range 3-1 is empty"),
    (["--engine", "spark"], "--engine must be one of local, ray"),
    (["--address", "auto"], "needs --engine ray"),
    (["--explore-levels", "0.1,0,1"], "every sigma0 level must be a finite number > 0"),
    (["--explore-levels", "0.1,-1"], "every sigma0 level must be a finite number > 0"),
    (["--explore-levels", "a"], "'a' is not a number"),
    (["--statistic", "trimmed"], "--statistic must be one of mean, median"),
])
def test_bad_input_exits_2_with_one_line(argv, match, tmp_path, capsys):
    code = main(["suite", "--out", str(tmp_path / "x"), *argv])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    assert not (tmp_path / "x").exists()


def test_an_unknown_suite_names_the_shipped_ones(tmp_path, capsys):
    assert main(["suite", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "unknown suite 'nope'; shipped: default" in capsys.readouterr().err


def test_regime_overrides_are_valid_for_every_system():
    """Each regime either applies to a system, and then its cell's config loads and validates
    with its overrides (plan_suite builds every cell's config), or says why not in words."""
    from bcr_torch.suite.plan import SuiteSpec, plan_suite
    from bcr_torch.systems.catalogue import SYSTEMS

    spec = SuiteSpec("all", "every system x every regime", "laplacian", list(SYSTEMS),
                     list(REGIMES), ["ce", "bcr", "oracle"], [0], runs=2, steps=20)
    plan, skipped = plan_suite(spec)  # raises naming the cell whose config does not validate
    applied = {dict(c.settings)["regime"] for c in plan.cells}
    for row in skipped:
        assert isinstance(row["reason"], str) and row["reason"]
    from bcr_torch.systems.catalogue import output_feedback_systems

    for name in output_feedback_systems():  # skipped, with the reason, for every regime
        assert sum(row["system"] == name and "output-feedback" in row["reason"]
                   for row in skipped) == len(REGIMES)
    pairs = {(dict(c.settings)["system"], dict(c.settings)["regime"]) for c in plan.cells}
    assert len(pairs) + len(skipped) == len(SYSTEMS) * len(REGIMES)
    assert applied == set(REGIMES)  # every regime applies to some system
    for cell in plan.cells:  # and its overrides reached the validated config
        info = system_info(dict(cell.settings)["system"])
        over = REGIMES[dict(cell.settings)["regime"]].overrides(info, 20)
        for item in over:
            key, _, _ = item.partition("=")
            section, _, field = key.partition(".")
            assert section in cell.config and (not field or field in cell.config[section]), \
                (cell.id, key)
    assert math.isfinite(PIN_STD) and PIN_STD > 0


def test_load_runs_reads_every_cell_of_a_suite_with_its_settings(suite_run):
    import bcr_torch

    _, out, _ = suite_run
    table = bcr_torch.load_runs(out)
    assert len(table) == 6 * len(LABELS) * 3  # cells x controllers x runs
    assert set(table["system"]) == {"laplacian", "random"}
    assert set(table["regime"]) == {"primed", "known-F"} and set(table["seed"]) == {0, 1}
    rows = _rows(out / "scoreboard.csv")
    ce = table[(table["system"] == "laplacian") & (table["regime"] == "primed")
               & (table["controller"] == "ce")]
    expected = next(float(r["regret_vs_oracle_mean"]) for r in rows
                    if (r["system"], r["regime"], r["controller"]) == ("laplacian", "primed", "ce"))
    np.testing.assert_allclose(ce["regret_vs_oracle"].mean(), expected, rtol=1e-12)
