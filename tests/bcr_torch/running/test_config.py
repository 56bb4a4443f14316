"""Experiment configs: every shipped config loads; bad keys, types and values are named."""

import pytest

from bcr_torch.running.config import ConfigError, list_experiments, load_config, parse_override


def test_all_paper_experiments_ship_and_load():
    names = list_experiments()
    assert {"pointmass", "random-plants", "direct-massless", "direct-random"} <= set(names)
    for name in names:
        cfg = load_config(name)
        assert cfg.name == name and cfg.window <= cfg.steps


def test_overrides_apply_and_parse_as_toml():
    cfg = load_config("pointmass", ["runs=7", 'posterior.backend="ukf"', "posterior.alpha=0.1",
                                    "controllers=[\"bcr\"]"])
    assert cfg.runs == 7 and cfg.posterior.backend == "ukf" and cfg.posterior.alpha == 0.1
    assert cfg.controllers == ["bcr"]
    assert parse_override("posterior.backend=pf") == (["posterior", "backend"], "pf")


def test_shorter_run_keeps_the_share_of_the_summary_window():
    cfg = load_config("pointmass", ["steps=500"])
    assert cfg.window == 300  # 3000 of 5000 steps in the full config


@pytest.mark.parametrize("override, match", [
    (["bogus=1"], "unknown config key bogus"),
    (["posterior.bogus=1"], "unknown config key posterior.bogus"),
    (["runs=\"many\""], "runs must be int"),
    (["runs=0"], "runs must be >= 1"),
    (["posterior.backend=\"kalmann\""], "posterior.backend must be one of"),
    (["controllers=[\"pi\"]"], "controllers must be one of oracle, ce, ce-explore, ts, bcr, ofu"),
    (["window=99999"], "window"),
    (["runs"], "--set expects key=value"),
    (["task.start_radius=-1"], "task.start_radius must be > 0"),
    (["posterior.prior_std=0"], "posterior.prior_std must be > 0"),
    (["posterior.alpha=2"], "posterior.alpha must be <= 1"),
    (["task.divergence_bound=0.5"], "task.divergence_bound"),
    (["paper.ce=5"], "paper.ce must be \\[mean, sem\\]"),
    (['controllers=["ce","ce"]'], "must not repeat"),
    (["posterior.options.ukf=3"], "posterior.options.ukf must be a table"),
    (['explore.scale="units"'], "explore.scale must be one of noise, absolute"),
    (['controllers=["ce(sigma0=1)"]'], "'ce' takes no parameters"),
    (['controllers=["ce-explore(foo=1)"]'], r"\[explore\] has no setting 'foo'"),
    (['controllers=["ce-explore(sigma0=-1)"]'],
     r"controllers: 'ce-explore\(sigma0=-1\)': explore.sigma0 must be >= 0"),
    (['controllers=["ce-explore(sigma0=0.3)","ce-explore(sigma0=.3)"]'], "must not repeat"),
    (['controllers=["ce-explore(sigma0=)"]'], "is not name=value"),
])
def test_bad_overrides_are_named(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config("pointmass", override)


def test_a_controller_label_sets_its_table_on_a_copy():
    from bcr_torch.controllers.registry import (
        build_controller,
        configured_for,
        split_controller_list,
    )

    cfg = load_config("laplacian", ['controllers=["ce","ce-explore(sigma0=0.3)",'
                                    '"bayes-lqr(num_samples=8)"]'])
    key, configured = configured_for("ce-explore(sigma0=0.3)", cfg)
    assert key == "ce-explore" and configured.explore.sigma0 == 0.3
    assert cfg.explore.sigma0 == 0.1  # the experiment's own config is untouched
    _, counted = configured_for("bayes-lqr(num_samples=8)", cfg)
    assert counted.bayes_lqr.num_samples == 8 and isinstance(counted.bayes_lqr.num_samples, int)
    assert build_controller("ce-explore(sigma0=1, tau=4)", cfg).tau == 4.0
    assert split_controller_list("ce, ce-explore(sigma0=0.3,tau=2),bcr") == [
        "ce", "ce-explore(sigma0=0.3,tau=2)", "bcr"]


def test_unknown_experiment_lists_the_valid_ones():
    with pytest.raises(ConfigError, match="unknown experiment 'nope'; valid: .*pointmass"):
        load_config("nope")


def test_malformed_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("runs = = 3\n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_config(str(bad))


def test_a_byte_order_mark_at_the_start_is_accepted(tmp_path):
    """Some editors write one; TOML is UTF-8 and the mark is not part of the text."""
    path = tmp_path / "bom.toml"
    path.write_bytes("\ufeffruns = 3\n".encode())
    assert load_config(str(path)).runs == 3


def test_overrides_must_be_a_list_of_key_value_strings():
    """One string used to be read a character at a time ("--set expects key=value, got 'r'")."""
    for bad in ("runs=3", "t", [3]):
        with pytest.raises(ConfigError, match='overrides must be a list of "key=value" strings'):
            load_config("pointmass", bad)
    assert load_config("pointmass", ("runs=3",)).runs == 3


_LINEAR_2X1 = ('[plant]\ntype = "linear"\nF = [[1.0, 0.1], [0.0, 1.0]]\nG = [[0.0], [0.1]]\n'
               'noise_std = 0.1\n')


@pytest.mark.parametrize("cost, match", [
    ("", r"the config has no \[cost\] table, and the default cost.Q .* 4x4 .* \(2x2\)"),
    ("[cost]\nR = [[1.0]]\n", r"cost.Q is not set, and the default cost.Q"),
    ("[cost]\nQ = 1.0\n", r"cost.R is not set, and the default cost.R .* 2x2 .* \(1x1\)"),
])
def test_a_cost_the_config_leaves_out_is_named_as_missing(tmp_path, cost, match):
    """Not "cost.Q ... got shape (4, 4)", a key the file never wrote, at build time."""
    path = tmp_path / "mine.toml"
    path.write_text(_LINEAR_2X1 + cost)
    with pytest.raises(ConfigError, match=match):
        load_config(str(path))
    path.write_text(_LINEAR_2X1 + "[cost]\nQ = 1.0\nR = [[1.0]]\n")
    assert load_config(str(path)).cost.Q == 1.0


def test_backend_options_are_per_backend_and_checked():
    cfg = load_config("direct-massless", ['posterior.backend="pf"'])
    assert cfg.posterior.backend_options() == {"num_particles": 1000}
    assert load_config("direct-massless").posterior.backend_options() == {"preset": "unweighted"}
    with pytest.raises(ConfigError, match="backend 'ukf' has no option 'bogus'; valid: preset"):
        load_config("direct-massless", ["posterior.options.ukf.bogus=1"])


def test_cost_matrices_and_dof_are_checked_by_name():
    from bcr_torch.running.experiment import build_task

    with pytest.raises(ConfigError, match="cost.Q must be a 4x4 list of lists of numbers"):
        build_task(load_config("pointmass", ['cost.Q=[[1,0],[0]]']))
    with pytest.raises(ConfigError, match="cost.dof must be >="):
        load_config("direct-random", ["cost.dof=1"])
    with pytest.raises(ConfigError, match="pi.improve_every must be >= 1"):
        load_config("direct-massless", ["pi.improve_every=0"])


def test_controllers_default_to_every_controller_of_the_kind(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('kind = "direct"\n[plant]\ntype = "massless"\n'
                    '[cost]\nQ = [[1.0, 0], [0, 1.0]]\nR = [[1.0, 0], [0, 1.0]]\n'
                    '[task]\nstart = "sphere"\ncost_noise_std = 0.3\n')
    assert load_config(str(path)).controllers == ["pi", "bcr", "oracle"]


def test_the_unit_of_work_is_plain_picklable_data():
    import pickle

    cfg = load_config("pointmass", ["runs=3", 'posterior.backend="ukf"'])
    again = pickle.loads(pickle.dumps(cfg))
    assert again == cfg and again.to_dict() == cfg.to_dict()


def _numeric_fields(cls=None, prefix=""):
    """Every int and float field of the config tree, by walking the dataclasses."""
    import dataclasses
    import typing

    from bcr_torch.running.config import ExperimentConfig

    cls = cls or ExperimentConfig
    for f in dataclasses.fields(cls):
        hint = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(hint):
            yield from _numeric_fields(hint, f"{prefix}{f.name}.")
        elif hint in (int, float) or "float" in str(hint):
            yield f"{prefix}{f.name}"


@pytest.mark.parametrize("key", sorted(_numeric_fields()))
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_nan_and_inf_are_rejected_in_every_numeric_field(key, value):
    from bcr_torch.running.config import load_config

    experiment = "random-plants" if key.startswith("plant.") else "pointmass"
    if key.startswith(("swingup.", "mpc.")):
        experiment = "pendulum-swingup"  # checked where they are used
    if value == "inf" and key in ("task.reset_bound", "task.divergence_bound",
                                  "swingup.track_limit"):
        cfg = load_config(experiment, [f"{key}={value}"])  # a bound that never triggers
        assert cfg.task.reset_bound > 0
        return
    with pytest.raises(ConfigError, match=key.split(".")[-1]):
        load_config(experiment, [f"{key}={value}"])


@pytest.mark.parametrize("matrix", ["cost.Q", "cost.R", "posterior.prior_mean"])
def test_nan_inside_a_matrix_is_rejected(matrix):
    from bcr_torch.running.config import load_config

    with pytest.raises(ConfigError, match=matrix.split(".")[-1]):
        load_config("pointmass", [f"{matrix}=[[nan, 0], [0, 1]]"])


@pytest.mark.parametrize("seed", [-1, 2**63, 2**64 - 1])
def test_seeds_outside_the_generator_range_are_rejected(seed):
    from bcr_torch.running.config import load_config

    with pytest.raises(ConfigError, match="seed"):
        load_config("pointmass", [f"seed={seed}"])


def test_overrides_given_as_an_iterator_are_all_applied():
    cfg = load_config("pointmass", (o for o in ["runs=3", "steps=7"]))
    assert (cfg.runs, cfg.steps) == (3, 7)


def test_validate_returns_a_checked_copy_and_leaves_the_config_as_loaded():
    import dataclasses as _dataclasses

    from bcr_torch.running.config import ExperimentConfig, from_dict

    raw = from_dict(ExperimentConfig, {"name": "x", "kind": "indirect", "steps": 40,
                                       "plant": {"type": "laplacian"}, "cost": {"Q": 1.0,
                                                                             "R": 1.0}})
    before = _dataclasses.asdict(raw)
    checked = raw.validate()
    assert checked is not raw
    assert _dataclasses.asdict(raw) == before  # nothing filled in on the original
    assert raw.controllers == [] and raw.window == 0 and raw.task.trial_length == 0
    assert checked.controllers and checked.window == 20 and checked.task.trial_length == 40
