"""Random streams (issue 31): every controller and every stochastic filter has its own stream,
derived from the experiment seed and the controller's label; the plant's common random numbers
stay as they were; config.json records the derivation; a resume continues every stream.

The references are computed here without the library's helpers: the SHA-256 of the literal
JSON text, and torch's own draw from a generator seeded with it.
"""

from __future__ import annotations

import hashlib
import json

import pytest
import torch

from bcr_torch.controllers import PosteriorSpec
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import (
    build_controller,
    build_experiment,
    build_task,
    run_experiment,
)
from bcr_torch.running.simulate import controller_generator, simulate
from bcr_torch.running.streams import random_streams, stream_seed
from bcr_torch.systems.observation_models import indirect_observation_model

F64 = torch.float64
PF = ["posterior.backend=pf", "posterior.options.pf.num_particles=32", "task.prime_steps=5"]


def _sha_seed(text: bytes) -> int:
    """The reference: first 8 bytes of SHA-256 of ``text``, big-endian, shifted right by 1."""
    return int.from_bytes(hashlib.sha256(text).digest()[:8], "big") >> 1


def _first_draw(seed: int) -> int:
    """A filter's seed drawn from a controller stream seeded with ``seed``."""
    return int(torch.randint(0, 2**63 - 1, (), generator=torch.Generator().manual_seed(seed)))


def _laplacian(*over):
    cfg = load_config("laplacian", ["runs=2", "steps=6", *PF, *over])
    return cfg, build_task(cfg)


def _cloud(cfg, task, seed, label="ce", steps=3):
    """The pf particles of controller ``ce`` started on stream (seed, label), after the same
    ``steps`` transitions (data from a fixed generator, whatever the seed)."""
    controller = build_controller("ce", cfg)
    controller.start(task, controller_generator(seed, controller, label))
    data = torch.Generator().manual_seed(123)
    B, n, m = task.num_runs, task.state_dim, task.control_dim
    alive = torch.ones(B, dtype=torch.bool)
    for _ in range(steps):
        x, u = (
            torch.randn(B, n, generator=data, dtype=F64),
            torch.randn(B, m, generator=data, dtype=F64),
        )
        x_next = x @ task.plant.F.mT + u @ task.plant.G.mT
        controller.observe(x, u, x_next, torch.zeros(B, dtype=F64), alive)
    return controller.filter.state_dict()["state"]["particles"], controller


def _results(folder):
    """results.json without its wall times (the only numbers a rerun may change)."""
    results = json.loads((folder / "results.json").read_text())
    results.pop("wall_seconds")
    results.pop("wall_seconds_by_controller")
    return results


def test_stream_seed_is_the_sha256_of_the_json_list():
    assert stream_seed(0, "bcr", "controller") == _sha_seed(b'[0,"bcr","controller"]')
    assert stream_seed(17, "ce-explore(sigma0=0.3)", "controller") == _sha_seed(
        b'[17,"ce-explore(sigma0=0.3)","controller"]'
    )
    assert stream_seed(-3) == _sha_seed(b"[-3]")
    assert 0 <= stream_seed(0, "bcr") < 2**63
    # The JSON list keeps the parts apart; the seed and every name matter.
    assert stream_seed(0, "ab", "c") != stream_seed(0, "a", "bc")
    assert len({stream_seed(s, k, "controller") for s in range(5) for k in ("ce", "bcr")}) == 10
    for bad in (True, 1.0, "0"):
        with pytest.raises(TypeError, match="seed must be an int"):
            stream_seed(bad, "bcr")
    with pytest.raises(TypeError, match="stream names must be strings"):
        stream_seed(0, 3)


def test_the_same_data_under_seeds_0_and_1_give_different_particle_clouds():
    cfg, task = _laplacian()
    zero, ctrl_zero = _cloud(cfg, task, 0)
    again, _ = _cloud(cfg, task, 0)
    one, ctrl_one = _cloud(cfg, task, 1)
    assert torch.equal(zero, again)  # the same seed: bit for bit
    assert not torch.isclose(zero, one).any()  # no particle in common
    # Each filter's seed is the first draw of its controller's stream, as config.json says.
    for seed, controller in ((0, ctrl_zero), (1, ctrl_one)):
        reference = _first_draw(_sha_seed(f'[{seed},"ce","controller"]'.encode()))
        assert controller.generator.initial_seed() == _sha_seed(
            f'[{seed},"ce","controller"]'.encode()
        )
        assert controller.filter.generator.initial_seed() == reference
        recorded = random_streams(seed, {"ce": controller})["controllers"]["ce"]
        assert recorded["filter"] == {
            "backend": "pf",
            "seed": reference,
            "from": "controller stream",
        }


def test_an_explicit_filter_seed_wins_and_the_deterministic_backends_draw_nothing():
    cfg, task = _laplacian("posterior.options.pf.seed=5")
    zero, ctrl = _cloud(cfg, task, 0)
    one, _ = _cloud(cfg, task, 1)
    assert torch.equal(zero, one) and ctrl.filter.generator.initial_seed() == 5
    assert random_streams(0, {"ce": ctrl})["controllers"]["ce"]["filter"] == {
        "backend": "pf",
        "seed": 5,
        "from": "posterior.options.pf.seed",
    }
    model = indirect_observation_model(1, 1, torch.eye(1, dtype=F64))
    for backend in ("ngvi", "svi"):
        gen = torch.Generator().manual_seed(11)
        built = PosteriorSpec(backend=backend).build(model, 2, F64, gen)
        assert built.generator.initial_seed() == _first_draw(11)
        explicit = PosteriorSpec(backend=backend, options={"seed": 4}).build(model, 2, F64, gen)
        assert explicit.generator.initial_seed() == 4
        # Made without a stream, an unset seed is the backend's default, not the global RNG.
        assert PosteriorSpec(backend=backend).build(model, 2, F64).generator.initial_seed() == 0
    for backend in ("kalman", "ukf"):
        gen = torch.Generator().manual_seed(11)
        state = gen.get_state()
        PosteriorSpec(backend=backend).build(model, 2, F64, gen)
        assert torch.equal(gen.get_state(), state)


def test_two_controllers_of_one_run_draw_from_independent_streams():
    cfg, task = _laplacian('controllers=["ce", "bcr", "ce-explore"]')
    built = build_experiment(cfg)
    streams = random_streams(cfg.seed, built.controllers)["controllers"]
    seeds = {label: streams[label]["seed"] for label in cfg.controllers}
    filters = {label: streams[label]["filter"]["seed"] for label in cfg.controllers}
    assert len(set(seeds.values())) == 3 and len(set(filters.values())) == 3
    clouds = {}
    for label, controller in built.controllers.items():
        controller.start(task, controller_generator(cfg.seed, controller, label))
        assert controller.generator.initial_seed() == _sha_seed(
            f'[{cfg.seed},"{label}","controller"]'.encode()
        )
        assert controller.filter.generator.initial_seed() == filters[label]
        clouds[label] = controller.filter.state_dict()["state"]["particles"]
    # The old scheme gave every controller the same filter stream: the same starting cloud.
    assert not torch.isclose(clouds["ce"], clouds["bcr"]).any()
    assert not torch.isclose(clouds["ce"], clouds["ce-explore"]).any()
    # Draws of two controller streams are uncorrelated (4000 normals: sd of r is 0.016).
    a, b = (controller_generator(cfg.seed, built.controllers[k], k) for k in ("ce", "bcr"))
    za, zb = torch.randn(4000, generator=a, dtype=F64), torch.randn(4000, generator=b, dtype=F64)
    assert abs(float(torch.corrcoef(torch.stack([za, zb]))[0, 1])) < 0.08


def test_the_label_names_the_stream_and_the_plant_noise_stays_common():
    cfg, task = _laplacian("posterior.backend=kalman", "steps=8")
    explore = build_controller("ce-explore", cfg)
    first = simulate(task, explore, cfg.steps, cfg.seed, stream="ce-explore(sigma0=0.3)")
    second = simulate(task, explore, cfg.steps, cfg.seed, stream="ce-explore(sigma0=1)")
    again = simulate(task, explore, cfg.steps, cfg.seed, stream="ce-explore(sigma0=0.3)")
    assert torch.equal(first.cost, again.cost)
    assert not torch.equal(first.cost, second.cost)  # other labels, other exploration noise
    # CE on the Kalman filter draws nothing of its own: any label, the same numbers, since
    # the plant noise and starts are the seed's common random numbers.
    ce = build_controller("ce", cfg)
    a = simulate(task, ce, cfg.steps, cfg.seed, stream="one")
    b = simulate(task, ce, cfg.steps, cfg.seed, stream="another")
    assert torch.equal(a.cost, b.cost) and torch.equal(a.states, b.states)
    assert torch.equal(first.states[0], a.states[0])  # the same starts for every controller


def test_a_resume_with_the_particle_filter_is_exact(tmp_path):
    cfg, task = _laplacian("steps=20")
    whole = build_controller("bcr", cfg)
    reference = simulate(task, whole, cfg.steps, cfg.seed, stream="bcr")
    path = str(tmp_path / "checkpoint")
    simulate(
        task,
        build_controller("bcr", cfg),
        cfg.steps,
        cfg.seed,
        path,
        checkpoint_every=8,
        stream="bcr",
    )
    calls = []
    resumed_controller = build_controller("bcr", cfg)
    resumed = simulate(
        task, resumed_controller, cfg.steps, cfg.seed, path, progress=calls.append, stream="bcr"
    )
    assert calls[0] == 16  # it resumed from the step-16 checkpoint
    assert torch.equal(resumed.cost, reference.cost)
    assert torch.equal(resumed.gain_first, reference.gain_first)
    particles = [c.filter.state_dict()["state"]["particles"] for c in (whole, resumed_controller)]
    assert torch.equal(*particles)
    assert torch.equal(whole.generator.get_state(), resumed_controller.generator.get_state())


def test_config_json_records_the_streams_and_a_folder_without_them_resumes(tmp_path):
    cfg, _ = _laplacian('controllers=["oracle", "ce", "bcr"]')
    run_experiment(cfg, tmp_path, quiet=True)
    first = _results(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    streams = saved["random_streams"]
    assert (
        streams["seed"],
        streams["plant_seed"],
        streams["task_seed"],
        streams["priming_seed"],
    ) == (cfg.seed, cfg.seed, cfg.seed + 104729, cfg.seed + 15485863)
    assert list(streams["controllers"]) == ["oracle", "ce", "bcr"]
    assert "filter" not in streams["controllers"]["oracle"]
    for label in ("ce", "bcr"):
        own = _sha_seed(f'[{cfg.seed},"{label}","controller"]'.encode())
        assert streams["controllers"][label]["seed"] == own
        assert streams["controllers"][label]["filter"]["seed"] == _first_draw(own)
    # A folder written before streams were recorded: it resumes (bcr is recomputed) to the
    # same numbers, and its config.json gains the record.
    del saved["random_streams"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    (tmp_path / "trace_bcr.npz").unlink()
    run_experiment(cfg, tmp_path, quiet=True)
    assert _results(tmp_path) == first
    assert json.loads((tmp_path / "config.json").read_text())["random_streams"] == streams


def test_a_five_seed_sweep_gives_five_different_particle_filter_streams(tmp_path):
    from bcr_torch.sweep import LocalEngine, plan_sweep, run_sweep

    fixed = ["runs=2", "steps=4", *PF, 'controllers=["ce"]']
    plan = plan_sweep("laplacian", [], list(range(5)), fixed)
    run_sweep(plan, tmp_path, LocalEngine(workers=1), quiet=True)
    filters = {}
    for cell in plan.cells:
        saved = json.loads((tmp_path / "cells" / cell.id / "config.json").read_text())
        recorded = saved["random_streams"]["controllers"]["ce"]["filter"]
        own = _sha_seed(f'[{cell.seed},"ce","controller"]'.encode())
        assert recorded == {"backend": "pf", "seed": _first_draw(own), "from": "controller stream"}
        filters[cell.seed] = recorded["seed"]
    assert sorted(filters) == [0, 1, 2, 3, 4] and len(set(filters.values())) == 5
