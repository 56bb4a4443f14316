"""Summaries: runs that diverged anywhere are excluded, whatever step they diverged at."""

import pytest
import torch

from bcr_torch.running.experiment import inverse_wishart, summarise
from bcr_torch.storage.trace import Trace


def test_a_run_that_diverges_inside_the_window_is_excluded():
    steps, runs = 10, 3
    zeros = torch.zeros(steps, runs, dtype=torch.float64)
    trace = Trace(gain_error=torch.ones(steps, runs, dtype=torch.float64), cost=zeros.clone(),
                  gain_first=zeros.clone(), gain_mean=torch.zeros(steps, 1, 1),
                  gain_var=torch.zeros(steps, 1, 1), states=torch.zeros(steps, 1, 1),
                  param_mean=zeros.clone(), param_std=zeros.clone(),
                  failed_solves=torch.zeros(steps, dtype=torch.int64),
                  diverged=torch.tensor([False, False, True]), expected_cost=zeros.clone(),
                  max_state_norm=torch.zeros(runs, dtype=torch.float64),
                  new_models=torch.zeros(runs, dtype=torch.int64), ess=zeros.clone(),
                  resamples=torch.zeros(runs, dtype=torch.int64))
    trace.gain_error[:, 2] = 100.0
    trace.gain_error[8:, 2] = float("nan")  # run 2 diverged at step 8, inside the window
    summary = summarise(trace, window=5)
    assert summary["gain_error"]["mean"] == 1.0 and summary["diverged_runs"] == 1


@pytest.mark.parametrize("dof", [2, 10])
def test_inverse_wishart_draws_have_the_inverse_wishart_moments(dof):
    """Seeded, 20000 draws, p = 2, scale I: the inverse of a draw is Wishart(dof, I) with mean
    dof I; for dof = 10 the draw itself has mean I / (dof - p - 1). Each entry's sample mean
    within 4 Monte Carlo standard errors (sample sd / sqrt(20000))."""
    n = 20000
    draws = inverse_wishart((n,), 2, dof, torch.Generator().manual_seed(0))
    checks = [(torch.linalg.inv(draws), dof * torch.eye(2, dtype=torch.float64))]
    if dof > 2 + 3:  # the inverse Wishart's variance is finite
        checks.append((draws, torch.eye(2, dtype=torch.float64) / (dof - 2 - 1)))
    for sample, mean in checks:
        se = sample.std(0) / n**0.5
        assert bool(((sample.mean(0) - mean).abs() < 4 * se).all()), (sample.mean(0), se)


def _trace(gain_error: torch.Tensor) -> Trace:
    steps, runs = gain_error.shape
    zeros = torch.zeros(steps, runs, dtype=torch.float64)
    return Trace(gain_error=gain_error, cost=zeros.clone() + 1.0, gain_first=zeros.clone(),
                 gain_mean=torch.zeros(steps, 1, 1), gain_var=torch.zeros(steps, 1, 1),
                 states=torch.zeros(steps, 1, 1), param_mean=zeros.clone(),
                 param_std=zeros.clone(), failed_solves=torch.zeros(steps, dtype=torch.int64),
                 diverged=torch.zeros(runs, dtype=torch.bool), expected_cost=zeros.clone(),
                 max_state_norm=torch.zeros(runs, dtype=torch.float64),
                 new_models=torch.zeros(runs, dtype=torch.int64), ess=zeros.clone(),
                 resamples=torch.zeros(runs, dtype=torch.int64))


def test_runs_whose_reference_gain_failed_are_left_out_and_counted():
    gain_error = torch.tensor([[1.0, 5e72, 3.0]] * 4, dtype=torch.float64)  # run 1: bad L*
    ok = torch.tensor([True, False, True])
    summary = summarise(_trace(gain_error), window=2, reference_ok=ok)
    assert summary["reference_failed"] == 1
    assert summary["gain_error"]["mean"] == 2.0 and summary["gain_error"]["runs"] == 2
    assert summary["gain_error"]["median_all"] == 2.0  # not counted as a diverged (inf) run
    assert summarise(_trace(gain_error), window=2)["gain_error"]["mean"] > 1e72


def test_an_unstabilizable_fixed_plant_is_refused_in_one_line(tmp_path, capsys):
    """A fixed plant no controller can stabilise never runs (random plants keep their per-run
    flag: test_runs_whose_reference_gain_failed_are_left_out_and_counted)."""
    from bcr_torch.cli import main
    from tests.bcr_torch.helpers import linear_plant_config

    config = linear_plant_config(tmp_path, "unstab", "[[1.2, 0.0], [0.0, 0.5]]",
                                 "[[0.0], [1.0]]", runs=3, steps=20, controllers='["ce", "bcr"]')
    assert main(["run", str(config), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "lambda = 1.2 of F cannot be stabilised" in err
    assert not (tmp_path / "r").exists()


def test_a_run_whose_reference_failed_has_no_gain_error():
    """Through the API a batch may hold a plant without a stabilising L*: its gain error is
    NaN (not a distance to a failed solve), the other runs' are as alone."""
    from bcr_torch.controllers import Oracle
    from bcr_torch.running.simulate import simulate
    from bcr_torch.systems.plants import LinearGaussianPlant
    from bcr_torch.systems.tasks import LQTask

    f64 = torch.float64
    F = torch.tensor([[[0.9]], [[1.2]]], dtype=f64)
    G = torch.tensor([[[1.0]], [[0.0]]], dtype=f64)  # run 1: no input reaches the mode
    task = LQTask(LinearGaussianPlant(F, G, 0.01 * torch.eye(1, dtype=f64)),
                  torch.eye(1, dtype=f64), torch.eye(1, dtype=f64), num_runs=2)
    assert task.optimal.ok.tolist() == [True, False]
    trace = simulate(task, Oracle(), 10, seed=0, progress=False)
    assert bool(trace.gain_error[:, 1].isnan().all())
    assert bool((trace.gain_error[:, 0] == 0).all())  # the oracle acts with L* itself


def test_config_json_is_strict_json_and_resumes(tmp_path):
    """Infinite bounds are written as "inf" (JSON has no infinity), read back as floats; the
    same command then recognises its own folder."""
    import json as _json

    from bcr_torch.running.config import config_from_json, load_config
    from bcr_torch.running.experiment import run_experiment

    cfg = load_config("laplacian", ["runs=2", "steps=5", 'controllers=["oracle", "ce"]'])
    assert cfg.task.reset_bound == float("inf")
    run_experiment(cfg, tmp_path, quiet=True)

    def refuse(constant):
        raise ValueError(f"non-strict JSON constant {constant}")

    saved = _json.loads((tmp_path / "config.json").read_text(), parse_constant=refuse)
    assert saved["config"]["task"]["reset_bound"] == "inf"
    assert config_from_json(saved["config"]) == cfg.to_dict()
    run_experiment(cfg, tmp_path, quiet=True)  # the same config: resumes, no refusal


@pytest.mark.parametrize("experiment", ["laplacian", "direct-massless", "pendulum"])
def test_the_built_experiments_controllers_run_as_fresh_ones(experiment):
    """A config is built once (build_experiment starts every controller to check it) and the
    run uses those objects: start() must leave nothing of an earlier start or run behind.
    Each controller, after the preflight start and a run on another seed, gives the trace of
    a controller built afresh, bit for bit."""
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import build_controller, build_experiment, build_task
    from bcr_torch.running.simulate import simulate

    cfg = load_config(experiment, ["runs=3", "steps=30"])
    built = build_experiment(cfg)
    assert list(built.controllers) == cfg.controllers
    for key, used in built.controllers.items():
        simulate(built.task, used, 12, seed=cfg.seed + 7, progress=False)
        again = simulate(built.task, used, cfg.steps, cfg.seed, progress=False)
        fresh = simulate(build_task(cfg), build_controller(key, cfg), cfg.steps, cfg.seed,
                         progress=False)
        for field in (*Trace.STEP_FIELDS, *Trace.RUN_FIELDS):
            a, b = getattr(again, field), getattr(fresh, field)
            assert torch.equal(a.isnan(), b.isnan()) if a.is_floating_point() else True
            assert torch.equal(a.nan_to_num(), b.nan_to_num()), (experiment, key, field)


def test_build_experiment_refuses_a_run_that_cannot_fit_before_allocating():
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import build_experiment
    from bcr_torch.running.resources import MemoryRefused

    cfg = load_config("random-plants", ["plant.state_dim=30000", "runs=100"])
    with pytest.raises(MemoryRefused, match="n = 30000 states"):
        build_experiment(cfg)


@pytest.mark.parametrize("horizon", ["1e5", "1e9"])
def test_a_swingup_horizon_that_cannot_fit_is_refused_before_the_planner_allocates(horizon):
    """The planner's rollouts count: mpc.horizon_s = 1e9 used to ask pytorch-mppi for 320 GB
    and 1e5 grew past 6.5 GB; both are refused naming the horizon, before anything is built."""
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import build_experiment
    from bcr_torch.running.resources import MemoryRefused

    cfg = load_config("cartpole-swingup", [f"mpc.horizon_s={horizon}"])
    with pytest.raises(MemoryRefused, match="mpc.horizon_s"):
        build_experiment(cfg)


def test_a_folder_written_before_a_setting_existed_resumes(tmp_path):
    """config.json without a setting added since (bcr.whiten_steps, at its default, the old
    behaviour) is the same config; with that setting at another value it is not."""
    import json as _json

    from bcr_torch.errors import ConfigError
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import run_experiment

    cfg = load_config("laplacian", ["runs=2", "steps=5", 'controllers=["oracle", "ce"]'])
    run_experiment(cfg, tmp_path, quiet=True)
    path = tmp_path / "config.json"
    saved = _json.loads(path.read_text())
    del saved["config"]["bcr"]["whiten_steps"]  # as an earlier version wrote it
    path.write_text(_json.dumps(saved))
    (tmp_path / "bcr-manifest.json").unlink()  # the manifest vouches for the edited file
    run_experiment(cfg, tmp_path, quiet=True)  # resumes
    other = load_config("laplacian", ["runs=2", "steps=5", 'controllers=["oracle", "ce"]',
                                      "bcr.whiten_steps=3"])
    with pytest.raises(ConfigError, match="different"):
        run_experiment(other, tmp_path, quiet=True)
