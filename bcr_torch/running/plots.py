"""Figure 1 of the paper, panels a-h, as PNGs from a saved run folder (``bcr plot DIR``)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from bcr_torch.analysis.run_table import check_run_folder
from bcr_torch.errors import InputError
from bcr_torch.running.config import ExperimentConfig, config_from_json, from_dict
from bcr_torch.storage.manifest import MANIFEST_NAME
from bcr_torch.storage.output import atomic_path
from bcr_torch.storage.trace import TraceBroken, load_trace
from bcr_torch.systems.plant_types import get_plant_type


def color_of(label: str) -> str | None:
    """The colour of a controller label's key (``ce-explore(sigma0=0.3)``: ce-explore's), from
    its registration (:func:`~bcr_torch.controllers.registry.register_controller`)."""
    from bcr_torch.controllers.registry import controller_style

    return controller_style(label.split("(")[0])[1]


def name_of(label: str) -> str:
    """A legend name: the key's registered name, with the label's parameters after it."""
    from bcr_torch.controllers.registry import controller_style

    key, _, params = label.partition("(")
    name = controller_style(key)[0]
    return f"{name} ({params}" if params else name


FIGURE_SETS = ("all", "summary", "none")


def plot_folder(folder: str | Path, figures: str = "all") -> list[Path]:
    """Write the figures that the traces in ``folder`` support; return their paths.

    ``figures``: ``"all"`` (every figure: the paper's panels, trajectories, learning curves,
    regret), ``"summary"`` (the learning curves and the regret figure; a swing-up's angle
    figure) or ``"none"`` (nothing; ``bcr plot`` draws them later from the same folder)."""
    if figures not in FIGURE_SETS:
        raise InputError(f"figures: expected one of {', '.join(FIGURE_SETS)}, got {figures!r}")
    if figures == "none":
        return []
    folder = Path(folder)
    config_file = folder / "config.json"
    if not config_file.exists():
        raise FileNotFoundError(f"{folder} has no config.json; is it a `bcr run --out` folder?")
    try:
        cfg = from_dict(ExperimentConfig,
                        config_from_json(json.loads(config_file.read_text())["config"]))
    except (ValueError, KeyError, TypeError) as error:
        raise InputError(f"{config_file} is not a bcr config.json ({error})") from None
    if (folder / "results.json").exists() or (folder / MANIFEST_NAME).exists():
        # A finished run: its files must be the ones it wrote (an unfinished one plots the
        # traces it has so far, claiming nothing).
        check_run_folder(folder, "results.json")
    if cfg.kind == "swingup":
        return [_swingup_figure(folder, cfg)]
    traces = {}
    for path in sorted(folder.glob("trace_*.npz")):
        try:
            trace = load_trace(path)
        except TraceBroken as error:
            raise InputError(f"{path} is not a readable trace ({error}); rerun the "
                             "same `bcr run` to recompute it") from None
        traces[path.stem.removeprefix("trace_")] = {k: v.numpy()
                                                    for k, v in trace.as_dict().items()}
    if not traces:
        raise FileNotFoundError(f"{folder} has no trace_*.npz files yet")
    from bcr_torch.running.experiment import build_task

    task = build_task(cfg)
    optimal = task.optimal.K.numpy()
    written = []
    if figures == "summary":
        pass  # the panels of the paper's figures and the trajectories are left out
    elif cfg.kind == "indirect":
        written += _indirect_panels(folder, cfg, traces, optimal, task)
    elif cfg.kind == "direct":
        written += _direct_panels(folder, cfg, traces)
    else:
        for key in ("ce", "bcr"):
            if key in traces:
                written.append(_trajectory_panels(folder, cfg, traces[key], key,
                                                  f"{key}_trajectories.png", cfg.name))
    written.append(_learning_curves(folder, cfg, traces))
    optimal_cost = None
    if task.is_linear:  # (T, B) J* per step: the plant may change mid-run
        optimal_cost = task.optimal_cost_per_step(cfg.steps).numpy()
    regret = _regret_figure(folder, cfg, traces, optimal_cost)
    if regret is not None:
        written.append(regret)
    return written


def save_figure(fig, path: Path) -> Path:
    fig.tight_layout()
    with atomic_path(path) as tmp:  # a figure is whole or absent, never half-written
        fig.savefig(tmp, dpi=110, format=path.suffix.lstrip("."))
    return path


def figure_grid(*grid, figsize, **kwargs):
    """``(fig, axes)`` like ``pyplot.subplots``, from a bare Figure: no pyplot state and no
    backend switch, so importing or plotting never changes the caller's matplotlib setup."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **kwargs)


def _indirect_panels(folder, cfg, traces, optimal, task):
    out = []
    plant_type = get_plant_type(cfg.plant.type)
    dt = plant_type.time_step(cfg.plant)
    unit = "time [s]" if dt else "time step"
    dt = dt or 1.0
    bcr = traces.get("bcr")
    if bcr is not None:
        early = min(len(bcr["param_mean"]), 1500)  # learning happens early: show it
        t = np.arange(early) * dt
        mean, std = bcr["param_mean"][:early, 0], bcr["param_std"][:early, 0]
        fig, ax = figure_grid(figsize=(6, 3.5))
        ax.plot(t, mean, color="tab:red", label="posterior mean")
        ax.fill_between(t, mean - 2 * std, mean + 2 * std, color="tab:red", alpha=0.25,
                        label="+- 2 std")
        true_f = task.plant.F.reshape(-1, *task.plant.F.shape[-2:])[0, 0, 0]  # run 0's
        ax.axhline(float(true_f), color="black", lw=0.8, ls="--", label="true value")
        ax.set(xlabel=unit, ylabel="estimate of F[0, 0]",
               title=f"(a) estimate of F[0, 0], run 0, first {early} steps")
        ax.set_ylim(np.nanmin(mean[len(mean) // 20:]) - 0.5, np.nanmax(mean) + 0.5)
        ax.legend(fontsize=8)
        out.append(save_figure(fig, folder / "fig1a_parameter_estimate.png"))

        fig, ax = figure_grid(figsize=(6, 3.5))
        sampled = bcr["gain_first"][:early, 0]
        ax.plot(t, sampled, color="tab:red", lw=0.6, label="sampled L[0, 0]")
        ax.axhline(optimal[0, 0, 0], color="black", lw=1, label="optimal L*[0, 0]")
        lo, hi = np.percentile(sampled, [2, 98])
        ax.set_ylim(min(lo, optimal[0, 0, 0]) - 5, max(hi, optimal[0, 0, 0]) + 5)
        ax.set(xlabel=unit, ylabel="gain",
               title=f"(b) sampled feedback gain, run 0, first {early} steps")
        ax.legend(fontsize=8)
        out.append(save_figure(fig, folder / "fig1b_sampled_gain.png"))

        if plant_type.planar:  # positions in a plane and speed profiles: the point mass's
            out.append(_trajectory_panels(folder, cfg, bcr, "bcr", "fig1cd_trajectories.png",
                                          "(c, d)"))

    fig, axes = figure_grid(1, 2, figsize=(10, 3.5))
    for key, tr in traces.items():
        t = np.arange(len(tr["gain_mean"])) * dt
        axes[0].plot(t, tr["gain_mean"][:, 0, 0], color=color_of(key), label=name_of(key))
        axes[1].semilogy(t, tr["gain_var"][:, 0, 0] + 1e-12, color=color_of(key),
                         label=name_of(key))
    axes[0].axhline(optimal[:, 0, 0].mean(), color="black", lw=0.8, ls="--",
                    label="optimal (mean over runs)")
    axes[0].set(xlabel=unit, ylabel="L[0, 0]", title="(e) mean executed gain over runs")
    axes[1].set(xlabel=unit, ylabel="variance", title="(f) variance of executed gain over runs")
    for ax in axes:
        ax.legend(fontsize=8)
    out.append(save_figure(fig, folder / "fig1ef_gain_over_runs.png"))
    return out


def _trial_slices(T: int, trial: int, count: int, last: bool):
    trials = T // trial
    chosen = range(max(trials - count, 0), trials) if last else range(min(count, trials))
    return [slice(k * trial, (k + 1) * trial) for k in chosen]


def _trajectory_panels(folder, cfg, tr, key, name, tag):
    states = tr["states"][:, 0]  # run 0, (T, n)
    trial = min(cfg.task.trial_length, len(states))
    plant_type = get_plant_type(cfg.plant.type)
    planar = plant_type.planar
    (xi, xlabel), (yi, ylabel) = plant_type.plot_axes
    if max(xi, yi) >= states.shape[-1]:  # a one-state plant: the state against time
        (xi, xlabel), (yi, ylabel) = (0, "x"), (0, "x")
    fig, axes = figure_grid(1, 2, figsize=(10, 4))
    for last, color, label in ((False, "tab:blue", "first 5 trials"),
                               (True, "black", "last 5 trials")):
        for i, sl in enumerate(_trial_slices(len(states), trial, 5, last)):
            seg = states[sl]
            axes[0].plot(seg[:, xi], seg[:, yi], color=color, lw=1,
                         label=label if i == 0 else None)
            if planar:
                speed = np.hypot(seg[:, 1], seg[:, 3])
            else:
                speed = np.linalg.norm(np.diff(seg, axis=0), axis=-1)
            axes[1].plot(np.arange(len(speed)), speed, color=color, lw=1,
                         label=label if i == 0 else None)
    axes[0].plot(0, 0, "k+", ms=12)
    axes[0].set(xlabel=xlabel, ylabel=ylabel,
                title=f"{tag} trajectories, {name_of(key)}, run 0")
    axes[0].set_aspect("equal", adjustable="datalim")
    axes[1].set(xlabel="step within trial", ylabel="speed", title="speed profiles")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:  # a run shorter than one trial has no lines
            ax.legend(fontsize=8)
    return save_figure(fig, folder / name)


def _direct_panels(folder, cfg, traces):
    out = []
    for key, tag in (("bcr", "(g)"), ("pi", "(h)")):
        if key in traces:
            out.append(_trajectory_panels(folder, cfg, traces[key], key,
                                          f"fig1{tag[1]}_{key}_trajectories.png", tag))
    return out


def _learning_curves(folder, cfg, traces):
    with warnings.catch_warnings():  # steps where every run diverged are all-NaN: left blank
        warnings.simplefilter("ignore", RuntimeWarning)
        return _draw_learning_curves(folder, cfg, traces)


def _draw_learning_curves(folder, cfg, traces):
    fig, axes = figure_grid(1, 2, figsize=(10, 3.5))
    for key, tr in traces.items():
        err = tr["gain_error"]
        mean = np.nanmean(err, axis=1)
        axes[0].semilogy(mean, color=color_of(key), label=name_of(key))
        steps = len(tr["cost"])
        # Trials, or blocks of a long episode (one trial longer than the run).
        trial = cfg.task.trial_length if cfg.task.trial_length < steps else max(1, steps // 50)
        T = (steps // trial) * trial
        per_trial = np.nanmean(tr["cost"][:T].reshape(-1, trial, tr["cost"].shape[1]),
                               axis=(1, 2))
        axes[1].semilogy(np.arange(len(per_trial)), per_trial, color=color_of(key),
                         label=name_of(key))
    axes[0].axvspan(len(mean) - cfg.window, len(mean), color="0.9", label="summary window")
    axes[0].set(xlabel="time step", ylabel="mean |L - L*|",
                title=f"{cfg.name}: gain error (mean over runs)")
    block = "trial" if cfg.task.trial_length < len(mean) else \
        f"block of {max(1, len(mean) // 50)} steps"
    axes[1].set(xlabel=block, ylabel="mean stage cost", title=f"cost per {block}")
    for ax in axes:
        ax.legend(fontsize=8)
    return save_figure(fig, folder / "learning_curves.png")


def _regret_figure(folder, cfg, traces, optimal_cost):
    """Cumulative regret against t, log-log: median and a 90% band over the runs that did not
    diverge, per controller; against J* on linear plants and, if the oracle ran, against the
    oracle's cost on the same noise (paired, so far less noisy). None when neither exists.
    The regret axis is symmetric-log (linear within ``linthresh`` of zero, log beyond):
    a negative median (a controller cheaper than the oracle on this noise, or the oracle's
    own regret against J*, which wanders around zero) is drawn, not dropped."""
    panels = []
    if optimal_cost is not None:
        panels.append((optimal_cost, None, "sum of (c_t - J*)"))
    if "oracle" in traces:
        panels.append((traces["oracle"]["cost"], traces["oracle"]["diverged"],
                       "sum of (c_t - c_t of the oracle), same noise"))
    if not panels:
        return None
    fig, axes = figure_grid(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (baseline, baseline_lost, what) in zip(axes[0], panels, strict=True):
        scale = []
        for key, tr in traces.items():
            keep = ~tr["diverged"] if baseline_lost is None else ~tr["diverged"] & ~baseline_lost
            keep = keep & np.isfinite(baseline).all(axis=0)  # no J*: the reference failed
            if (baseline_lost is not None and key == "oracle") or not keep.any():
                continue
            curves = np.cumsum(tr["cost"] - baseline, axis=0)[:, keep]  # (T, runs kept)
            t = np.arange(1, len(curves) + 1)
            lo, med, hi = np.percentile(curves, [5, 50, 95], axis=1)
            ax.plot(t, med, color=color_of(key), label=name_of(key))
            ax.fill_between(t, lo, hi, color=color_of(key), alpha=0.15)
            scale.append(np.abs(med[np.isfinite(med)]))
        ax.set(xlabel="time step after priming", ylabel="cumulative regret",
               title=f"{cfg.name}: {what}\nmedian and 5-95% band over runs")
        values = np.concatenate(scale) if scale else np.zeros(0)
        if values.size and values.max() > 0:
            ax.set_xscale("log")
            # linear within 1e-3 of the largest |median|: small values around zero stay visible
            ax.set_yscale("symlog", linthresh=1e-3 * float(values.max()))
            ax.axhline(0.0, color="0.6", lw=0.6)
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no regret to draw", ha="center", transform=ax.transAxes)
    return save_figure(fig, folder / "regret.png")


def _swingup_figure(folder: Path, cfg: ExperimentConfig) -> Path:
    """The pole's angle from upright (wrapped) over the episode, the first 10 runs of each
    controller, the upright tolerance shaded and each run's success marked."""
    from bcr_torch.running.swingup import _load_episodes, build_swingup_task
    from bcr_torch.systems.swingup import wrap_angle

    task = build_swingup_task(cfg)
    episodes = {}
    for key in cfg.controllers:
        path = folder / f"episodes_{key}.npz"
        if path.exists():
            loaded = _load_episodes(path, task)
            if loaded is None:
                raise InputError(f"{path} is not readable; rerun the same `bcr run` to "
                                 "recompute it")
            episodes[key] = loaded
    if not episodes:
        raise FileNotFoundError(f"{folder} has no episodes_*.npz files yet")
    fig = Figure(figsize=(3.2 * len(episodes), 3.0), layout="constrained")
    axes = fig.subplots(1, len(episodes), sharey=True, squeeze=False)[0]
    time_s = (np.arange(task.steps) + 1) * task.dt
    for ax, (key, result) in zip(axes, episodes.items(), strict=True):
        angle = wrap_angle(result.states[..., task.angle_index]).numpy()
        jumps = np.abs(np.diff(angle, axis=0, prepend=angle[:1])) > np.pi
        angle = np.where(jumps, np.nan, angle)  # no line across the wrap at +-pi
        for run in range(min(10, task.num_runs)):
            ax.plot(time_s, angle[:, run], lw=0.8, color=color_of(key) or "tab:gray",
                    alpha=0.7)
            step = int(result.success_step[run])
            if step >= 0:
                ax.plot(time_s[step], angle[step, run], "k.", ms=4)
        ax.axhspan(-task.angle_tol, task.angle_tol, color="0.85", zorder=0)
        ax.set_title(f"{key}: {float(result.success.double().mean()):.0%} up", fontsize=9)
        ax.set_xlabel("time [s]")
    axes[0].set_ylabel("angle from upright [rad]")
    fig.suptitle(f"{cfg.name}: first runs (dots: upright from here on)", fontsize=10)
    path = folder / "swingup_angles.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    return path
