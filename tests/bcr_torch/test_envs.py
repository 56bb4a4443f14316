"""``LQEnv``: Gymnasium's checker, and the library's oracle replayed through the environment
gives the simulator's costs on the same seed (common random numbers)."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from bcr_torch.controllers import build_controller  # noqa: E402
from bcr_torch.envs import LQEnv  # noqa: E402
from bcr_torch.errors import InputError  # noqa: E402
from bcr_torch.running.config import load_config  # noqa: E402
from bcr_torch.running.experiment import build_task  # noqa: E402
from bcr_torch.running.simulate import simulate  # noqa: E402

OVER = ["runs=4", "steps=150", "task.prime_steps=0"]


def test_gymnasium_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    env = LQEnv.from_config("laplacian", OVER, run=1)
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize("name, over", [
    ("laplacian", OVER),
    # Trials of 30 steps from the unit sphere and restarts beyond |x| = 10 (the paper's).
    ("random-plants", ["runs=4", "steps=150"]),
])
def test_the_oracle_through_the_env_has_the_simulators_costs(name, over):
    cfg = load_config(name, over)
    task = build_task(cfg)
    trace = simulate(task, build_controller("oracle", cfg), cfg.steps, seed=3, progress=False,
                     expected_cost=False)
    K = task.optimal.K
    for run in (0, 2):
        env = LQEnv(task, cfg.steps, run)
        gain = (K if K.dim() == 2 else K[run]).numpy()
        np.testing.assert_array_equal(env.optimal_gain, gain)
        obs, info = env.reset(seed=3)
        costs, done = [], False
        while not done:
            obs, reward, terminated, truncated, info = env.step(-gain @ obs)
            costs.append(-reward)
            done = terminated or truncated
        np.testing.assert_allclose(costs, trace.cost[:, run].numpy(), rtol=1e-10, atol=1e-12)
        assert len(costs) == cfg.steps and info["t"] == cfg.steps


def test_regret_of_a_linear_policy_is_scored_against_j_star():
    env = LQEnv.from_config("laplacian", OVER)
    obs, info = env.reset(seed=0)
    total = 0.0
    for _ in range(env.max_steps):
        obs, reward, terminated, truncated, info = env.step(np.zeros(3))  # u = 0
        total -= reward
    assert info["J_star"] > 0 and truncated
    assert total - env.max_steps * info["J_star"] > 0  # doing nothing costs more than J*


def test_bad_arguments_name_themselves():
    task = build_task(load_config("laplacian", ["runs=2"]))
    with pytest.raises(InputError, match="prime_steps = 0"):
        LQEnv(task, 10)
    task = build_task(load_config("laplacian", OVER))
    with pytest.raises(InputError, match=r"run must be an integer in \[0, 4\)"):
        LQEnv(task, 10, run=4)
    env = LQEnv(task, 10)
    with pytest.raises(InputError, match="call reset"):
        env.step(np.zeros(3))
    env.reset(seed=0)
    with pytest.raises(InputError, match="action must be 3 finite numbers"):
        env.step(np.zeros(2))


def test_the_docs_example_runs(capsys):
    import re
    from pathlib import Path

    text = Path(__file__).resolve().parents[2].joinpath("docs", "benchmarks.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1).replace("steps=1000",
                                                                           "steps=50")
    exec(compile(code, "docs/benchmarks.md", "exec"), {})
    assert "over 50 steps" in capsys.readouterr().out


def test_seeds_and_actions_outside_what_the_env_takes_are_named():
    env = LQEnv.from_config("laplacian", OVER)
    for seed in (2**64, -1, 1.5, True):
        with pytest.raises(InputError, match=r"seed: expected None or an int in \[0, "):
            env.reset(seed=seed)
    env.reset(seed=0)
    for action in ("go", "1.5", [[0.0, 1.0], [2.0]], None):
        with pytest.raises(InputError, match="action must be 3 finite numbers"):
            env.step(action)


def test_a_step_after_the_episode_ended_asks_for_a_reset():
    """As Gymnasium's order enforcing does; the env used to step on past ``truncated``."""
    env = LQEnv.from_config("laplacian", OVER)
    env.reset(seed=0)
    truncated = False
    for _ in range(env.max_steps):
        *_, terminated, truncated, _ = env.step(np.zeros(3))
    assert truncated and not terminated
    with pytest.raises(InputError, match=r"episode has ended .* call reset\(\)"):
        env.step(np.zeros(3))
    env.reset(seed=0)
    env.step(np.zeros(3))  # a fresh episode steps again


def test_a_swingup_experiment_is_named_as_not_an_lq_env():
    """Not the shipped config's cost.Q (it has none: swing-up scores success)."""
    from bcr_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="'pendulum-swingup' is an experiment of kind "
                                          "'swingup'.*not an LQEnv"):
        LQEnv.from_config("pendulum-swingup")
    with pytest.raises(ConfigError, match='overrides must be a list of "key=value" strings'):
        LQEnv.from_config("laplacian", overrides="t")


@pytest.mark.parametrize("env_id", sorted(__import__("bcr_torch.envs").envs.ENV_IDS))
def test_every_named_system_is_registered_with_gymnasium(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(env_id, max_steps=30)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    steps = 0
    while True:
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape))
        steps += 1
        if terminated or truncated:
            break
    assert steps == 30
    with pytest.raises(InputError, match="the episode has ended"):
        env.unwrapped.step(np.zeros(env.action_space.shape))


def test_a_bounded_action_space_clips_the_input():
    """With action_bound b the action space is the box [-b, b]^m and an action outside acts
    as its clipped value: the same next state as the clipped action on the same seed."""
    env = gymnasium.make("bcr/Laplacian-v0", max_steps=5, action_bound=0.5).unwrapped
    assert env.action_space.low.tolist() == [-0.5] * 3
    assert env.action_space.high.tolist() == [0.5] * 3
    env.reset(seed=3)
    wide = env.step(np.array([4.0, -4.0, 0.1]))
    env.reset(seed=3)
    clipped = env.step(np.array([0.5, -0.5, 0.1]))
    np.testing.assert_array_equal(wide[0], clipped[0])
    assert wide[1] == clipped[1]
    with pytest.raises(InputError, match="action_bound: expected None or a positive number"):
        gymnasium.make("bcr/Laplacian-v0", action_bound=-1.0)


def test_make_by_module_path_and_the_registered_env_is_the_suites_system():
    env = gymnasium.make("bcr_torch.envs:bcr/UAV-v0", max_steps=10).unwrapped
    from bcr_torch.systems.catalogue import SYSTEMS

    uav = SYSTEMS["uav"].matrices
    np.testing.assert_array_equal(env.task.plant.F.numpy(), np.array(uav.F))
    np.testing.assert_array_equal(env.task.plant.G.numpy(), np.array(uav.G))


def test_the_step_that_ends_the_episode_returns_the_state_it_reached():
    """The registered Laplacian's trial is the episode: its last step must not restart."""
    env = gymnasium.make("bcr/Laplacian-v0", max_steps=5).unwrapped
    env.reset(seed=0)
    for _ in range(5):
        obs, _, terminated, truncated, _ = env.step(np.full(3, 0.5))
    assert truncated and not terminated
    assert np.abs(obs).max() > 0  # the start is x = 0: a restart would show it
    with pytest.raises(InputError, match="render_mode"):
        gymnasium.make("bcr/Laplacian-v0", render_mode="human")
