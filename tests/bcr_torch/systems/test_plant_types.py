"""One registry of plant types: any linear plant from a config, errors that name the key."""

import json

import pytest
import torch

from bcr_torch.cli import main
from bcr_torch.errors import InputError
from bcr_torch.running.config import ConfigError, PlantConfig, load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.systems.plant_types import PLANT_TYPES
from bcr_torch.systems.plants import Plant

LINEAR_TOML = """
name = "mine"
kind = "indirect"
runs = 3
steps = 20
window = 10
controllers = ["oracle", "ce", "bcr"]

[plant]
type = "linear"
F = {F}
G = {G}
noise_cov = {noise}

[cost]
Q = 1.0
R = [[2.0]]

[task]
start = "fixed"
x0 = [1.0, -1.0]
trial_length = 100
reset_bound = inf

[posterior]
drift = "none"
"""


def _write(tmp_path, F="[[0.9, 0.1], [0.0, 1.05]]", G="[[0.0], [1.0]]",
           noise="[[0.01, 0.0], [0.0, 0.02]]"):
    path = tmp_path / "mine.toml"
    path.write_text(LINEAR_TOML.format(F=F, G=G, noise=noise))
    return str(path)


def test_every_registered_type_builds_a_plant():
    for name, plant_type in PLANT_TYPES.items():
        p = PlantConfig(type=name, noise_std=0.01, F=[[1.0]], G=[[1.0]])
        plant = plant_type.build(p, 3, torch.Generator().manual_seed(0))
        assert isinstance(plant, Plant), name
        assert plant.noise_cov.shape[-1] == plant.state_dim


def test_a_linear_plant_config_builds_exactly_the_matrices_given(tmp_path):
    cfg = load_config(_write(tmp_path))
    task = build_task(cfg)
    assert torch.equal(task.plant.F, torch.tensor([[0.9, 0.1], [0.0, 1.05]], dtype=torch.float64))
    assert torch.equal(task.plant.G, torch.tensor([[0.0], [1.0]], dtype=torch.float64))
    assert torch.equal(task.plant.noise_cov.diagonal(), torch.tensor([0.01, 0.02],
                                                                     dtype=torch.float64))
    assert torch.equal(task.Q, torch.eye(2, dtype=torch.float64))
    assert torch.equal(task.initial_states(torch.Generator()),
                       torch.tensor([[1.0, -1.0]] * 3, dtype=torch.float64))


@pytest.mark.parametrize("matrices, match", [
    ({"F": "[[0.9, 0.1]]"}, "plant.F must be a square"),
    ({"F": "[[0.9, 0.1], [0.0]]"}, "plant.F must be a list of lists of numbers \\(rows of"),
    ({"F": "[[true, 0.1], [0.0, 1.0]]"}, "plant.F must be a list of lists of numbers"),
    ({"F": '[["a", 0.1], [0.0, 1.0]]'}, "plant.F must be"),
    ({"F": "[[nan, 0.1], [0.0, 1.0]]"}, "plant.F must have finite entries"),
    ({"F": "[[1e200, 0.1], [0.0, 1.0]]"}, "plant.F must have finite entries of at most"),
    ({"G": "[[1.0], [1.0], [0.0]]"}, "plant.G must be a 2xm list of lists of numbers for"),
    ({"noise": "[[1.0, 0.0], [0.0, -1.0]]"}, "plant.noise_cov must be positive semi-definite"),
    ({"noise": "[[1.0, 0.5], [0.0, 1.0]]"}, "plant.noise_cov must be symmetric"),
    ({"noise": "[[1.0]]"}, "plant.noise_cov must be a 2x2"),
    ({"G": "[]"}, "plant.type 'linear' needs plant.F"),
])
def test_a_bad_linear_plant_is_an_error_naming_the_key(tmp_path, matrices, match):
    with pytest.raises(ConfigError, match=match):
        load_config(_write(tmp_path, **matrices))


@pytest.mark.parametrize("override, match", [
    ("cost.Q=[[1.0]]", "cost.Q must be a 2x2"),
    ("task.x0=[1.0]", "task.x0 must be a list of 2 finite numbers"),
    ('task.start="sphere"', "task.x0 is used only with"),
    ("posterior.prior_mean=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
     "posterior.prior_mean must be a number, a list of 6 numbers or the 2x3 matrix"),
])
def test_bad_task_and_prior_values_name_the_key(tmp_path, override, match):
    with pytest.raises(InputError, match=match):  # ConfigError is an InputError
        cfg = load_config(_write(tmp_path), [override])
        from bcr_torch.controllers import build_controller
        from bcr_torch.running.simulate import simulate

        simulate(build_task(cfg), build_controller("ce", cfg), 1, 0)


def test_a_nominal_matrix_prior_is_read_row_major_as_f_then_g(tmp_path):
    from bcr_torch.controllers import build_controller

    nominal = [[0.9, 0.1, 0.0], [0.0, 1.0, 1.0]]  # [F0 G0], (n, n + m)
    cfg = load_config(_write(tmp_path), [f"posterior.prior_mean={json.dumps(nominal)}"])
    ce = build_controller("ce", cfg)
    ce.start(build_task(cfg), torch.Generator().manual_seed(0))
    from bcr_torch.systems.observation_models import unpack_dynamics

    F, G = unpack_dynamics(ce.filter.mean, 2, 1)
    assert torch.equal(F[0], torch.tensor([[0.9, 0.1], [0.0, 1.0]], dtype=torch.float64))
    assert torch.equal(G[0], torch.tensor([[0.0], [1.0]], dtype=torch.float64))


def test_bcr_run_on_a_users_linear_system_and_bcr_list(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", _write(tmp_path), "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    for key in ("regret", "regret_vs_oracle", "expected_regret", "regret_slope",
                "max_state_norm", "gain_error"):
        assert {"mean", "sem", "median", "ci95"} <= set(res["controllers"]["bcr"][key]), key
    assert (out / "regret.png").exists()
    assert main(["list"]) == 0
    listing = capsys.readouterr().out
    assert "laplacian" in listing and "linear " in listing and "ce-explore" in listing


def test_nonlinear_plants_need_process_noise():
    with pytest.raises(ConfigError, match="plant.noise_std must be > 0 for nonlinear"):
        load_config("pendulum", ["plant.noise_std=0"])


def test_readme_linear_plant_example_runs(tmp_path):
    import re
    from pathlib import Path

    text = Path(__file__).resolve().parents[3].joinpath("docs", "library.md").read_text()
    block = re.search(r"<!-- linear-plant-example -->\n```toml\n(.*?)```", text, re.S)
    assert block, "docs/library.md lost its linear-plant example"
    path = tmp_path / "mine.toml"
    path.write_text(block.group(1))
    out = tmp_path / "out"
    assert main(["run", str(path), "--runs", "2", "--steps", "15", "--out", str(out),
                 "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["controllers"]) == {"oracle", "ce", "ts", "bcr"}


def test_the_task_defaults_are_one_long_episode(tmp_path):
    """A config without a [task] table: start at zero, no trial resets, no reset bound, so a
    state beyond 10 is not sent back to the start."""
    path = tmp_path / "bare.toml"
    path.write_text('kind = "indirect"\nruns = 2\nsteps = 40\ncontrollers = ["oracle"]\n'
                    '[plant]\ntype = "linear"\nF = [[1.0]]\nG = [[1.0]]\n'
                    'noise_cov = [[1.0]]\n[cost]\nQ = 1.0\nR = 1.0\n')
    cfg = load_config(str(path))
    task = build_task(cfg)
    assert task.start == "zero" and task.trial_length >= cfg.steps
    assert task.reset_bound == float("inf")
    from bcr_torch.controllers import Controller, feedback
    from bcr_torch.running.simulate import simulate

    class Push(Controller):  # drives the state away: +3 per step
        def act(self, x):
            return feedback(self.gain, x) + 3.0, self.gain

    trace = simulate(task, Push(), cfg.steps, cfg.seed)
    states = trace.states[:, 0, 0]
    assert float(states[-1]) > 60  # kept growing: never reset


@pytest.mark.parametrize("name", ["laplacian", "pointmass", "random-plants", "pendulum",
                                  "cartpole", "direct-massless"])
def test_dimensions_from_the_config_match_the_built_plant(name):
    """The memory check reads (n, m) from the config without building the plant; they are
    the built plant's."""
    import torch

    from bcr_torch.running.config import load_config
    from bcr_torch.systems.plant_types import get_plant_type

    cfg = load_config(name)
    plant_type = get_plant_type(cfg.plant.type)
    plant = plant_type.build(cfg.plant, 2, torch.Generator().manual_seed(0))
    assert plant_type.dimensions(cfg.plant) == (plant.state_dim, plant.control_dim)
