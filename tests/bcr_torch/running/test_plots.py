"""Figures: every controller's own name and colour from its one registration, figures that
fit the plant, and a regret axis that keeps negative medians."""

from __future__ import annotations

import numpy as np
import pytest

from bcr_torch.controllers.registry import CONTROLLERS, build_controller, controller_style
from bcr_torch.errors import ConfigError
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import run_experiment
from bcr_torch.running.plots import color_of, name_of


def test_every_registered_controller_has_its_own_name_and_colour():
    keys = {key for registry in CONTROLLERS.values() for key in registry}
    styles = {key: controller_style(key) for key in keys}
    assert all(name and color for name, color in styles.values())
    colors = [color for _, color in styles.values()]
    assert len(set(colors)) == len(colors)  # bayes-lqr is not ce's blue, ofu-anneal not ofu's
    assert color_of("ce-explore(sigma0=0.3)") == controller_style("ce-explore")[1]
    assert name_of("ce-explore(sigma0=0.3)") == "CE + exploration (sigma0=0.3)"
    for registry in CONTROLLERS.values():
        for key, entry in registry.items():
            assert (entry.name, entry.color) == controller_style(key)


def test_a_second_registration_cannot_restyle_a_key_nor_reuse_a_colour():
    from bcr_torch.controllers.registry import register_controller

    with pytest.raises(ConfigError, match="already styled"):
        register_controller("nonlinear", "ts", "x", lambda cfg: None, name="other", color="red")
    with pytest.raises(ConfigError, match="color 'tab:red' is 'bcr'"):
        register_controller("nonlinear", "new-one", "x", lambda cfg: None, name="n",
                            color="tab:red")
    assert "new-one" not in CONTROLLERS["nonlinear"]


@pytest.mark.parametrize("key", ["ofu-anneal", "ofu", "ce-explore"])
def test_a_built_controllers_key_is_its_registry_key(key):
    cfg = load_config("laplacian", ["runs=2", "steps=5"])
    assert build_controller(key, cfg).key == key


def test_figures_fit_the_plant(tmp_path):
    """The Laplacian is not planar: no point-mass trajectory figure; the parameter estimate
    is drawn against run 0's true F[0, 0]; the regret figure is drawn even where the
    medians are negative (the oracle against J*), on a symlog axis."""
    cfg = load_config("laplacian", ["runs=3", "steps=60", 'controllers=["oracle", "ce", "bcr"]',
                                    "task.prime_steps=10", "window=20"])
    run_experiment(cfg, tmp_path, quiet=True)
    from bcr_torch.running import plots

    drawn = {}
    original = plots.save_figure

    def keep(fig, path):
        drawn[path.name] = fig
        return original(fig, path)

    plots.save_figure = keep
    try:
        names = {path.name for path in plots.plot_folder(tmp_path)}
    finally:
        plots.save_figure = original
    assert "fig1cd_trajectories.png" not in names
    assert {"fig1a_parameter_estimate.png", "regret.png"} <= names
    (estimate,) = drawn["fig1a_parameter_estimate.png"].axes
    true_lines = [line for line in estimate.lines if line.get_label() == "true value"]
    assert len(true_lines) == 1
    assert np.isclose(true_lines[0].get_ydata()[0], 1.01)  # the Laplacian's F[0, 0]
    regret_axes = drawn["regret.png"].axes
    assert all(ax.get_yscale() == "symlog" for ax in regret_axes)
    labels = [text.get_text() for text in regret_axes[0].get_legend().get_texts()]
    assert sorted(labels) == ["Bayesian control rule", "certainty equivalent", "oracle"]
