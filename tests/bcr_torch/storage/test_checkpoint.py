"""Checkpoints: constant size per save, broken files fall back, nothing in them can run code."""

from __future__ import annotations

import pickle

import pytest
import torch

from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import simulate
from bcr_torch.storage.checkpoint import CheckpointStore
from bcr_torch.storage.trace import Trace

STEPS = 60


@pytest.fixture(scope="module")
def setup():
    cfg = load_config("random-plants", ["runs=3", f"steps={STEPS}", 'controllers=["bcr"]'])
    task = build_task(cfg)
    reference = simulate(task, build_controller("bcr", cfg), STEPS, cfg.seed)
    return cfg, task, reference


def _crash_after(n):
    done = [0]

    def progress(k):
        done[0] += k
        if done[0] >= n:
            raise KeyboardInterrupt  # a crash between steps, after the checkpoints so far

    return progress


def _interrupted(setup, folder, crash_at=35, every=10):
    cfg, task, _ = setup
    with pytest.raises(KeyboardInterrupt):
        simulate(task, build_controller("bcr", cfg), STEPS, cfg.seed, str(folder), every,
                 _crash_after(crash_at))


def _resume(setup, folder):
    cfg, task, _ = setup
    calls = []
    trace = simulate(task, build_controller("bcr", cfg), STEPS, cfg.seed, str(folder), 10,
                     calls.append)
    return trace, calls[0]


def _same(a: Trace, b: Trace) -> bool:
    return all(torch.equal(x.nan_to_num(-7.0), y.nan_to_num(-7.0))
               for x, y in zip(a.as_dict().values(), b.as_dict().values(), strict=True))


def test_saves_add_only_the_new_steps(setup, tmp_path):
    _interrupted(setup, tmp_path / "ck", crash_at=35)
    names = sorted(p.name for p in (tmp_path / "ck").iterdir())
    assert names == ["chunk_000000000_000000010.pt", "chunk_000000010_000000020.pt",
                     "chunk_000000020_000000030.pt", "state_000000020.pt",
                     "state_000000030.pt"]
    sizes = {p.name: p.stat().st_size for p in (tmp_path / "ck").iterdir()}
    # The state does not hold the trace: a later save is no bigger than an earlier one.
    assert sizes["state_000000030.pt"] == sizes["state_000000020.pt"]
    chunk = torch.load(tmp_path / "ck" / "chunk_000000010_000000020.pt", weights_only=True)
    assert chunk["cost"].shape == (10, 3)


def test_resume_is_exact(setup, tmp_path):
    _interrupted(setup, tmp_path / "ck")
    trace, resumed_at = _resume(setup, tmp_path / "ck")
    assert resumed_at == 30 and _same(trace, setup[2])


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_a_broken_newest_state_falls_back_to_the_previous_one(setup, tmp_path, damage):
    _interrupted(setup, tmp_path / "ck")
    newest = tmp_path / "ck" / "state_000000030.pt"
    data = newest.read_bytes()
    newest.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"\x00garbage" * 50,
                        "empty": b""}[damage])
    with pytest.warns(UserWarning, match="state_000000030.pt is broken"):
        trace, resumed_at = _resume(setup, tmp_path / "ck")
    assert resumed_at == 20 and _same(trace, setup[2])


@pytest.mark.parametrize("name", ["state_000000030.pt", "chunk_000000020_000000030.pt"])
def test_a_flipped_bit_in_a_tensor_is_damage_not_data(setup, tmp_path, name):
    """One bit flipped inside a stored tensor leaves a file torch.load reads without a word;
    the zip member's CRC-32 catches it: one warning, the previous state, the numbers of an
    uninterrupted run."""
    import zipfile

    _interrupted(setup, tmp_path / "ck")
    path = tmp_path / "ck" / name
    with zipfile.ZipFile(path) as archive:  # the largest member: a tensor's bytes
        member = max(archive.infolist(), key=lambda info: info.file_size)
    data = bytearray(path.read_bytes())
    start = member.header_offset + 30 + len(member.filename.encode()) + len(member.extra)
    data[start + member.file_size // 2] ^= 0x10
    path.write_bytes(bytes(data))
    torch.load(path, weights_only=True)  # loads: the damage is silent without the check
    with pytest.warns(UserWarning, match=f"is broken .ValueError: checksum mismatch in {name}"):
        trace, resumed_at = _resume(setup, tmp_path / "ck")
    assert resumed_at == 20 and _same(trace, setup[2])


def test_a_broken_chunk_falls_back_to_a_state_before_it(setup, tmp_path):
    _interrupted(setup, tmp_path / "ck")
    (tmp_path / "ck" / "chunk_000000020_000000030.pt").write_bytes(b"broken")
    with pytest.warns(UserWarning, match="broken"):
        trace, resumed_at = _resume(setup, tmp_path / "ck")
    assert resumed_at == 20 and _same(trace, setup[2])


def test_nothing_readable_starts_over_with_the_same_numbers(setup, tmp_path):
    _interrupted(setup, tmp_path / "ck")
    for path in (tmp_path / "ck").glob("state_*.pt"):
        path.write_bytes(b"")
    with pytest.warns(UserWarning, match="starting over"):
        trace, resumed_at = _resume(setup, tmp_path / "ck")
    assert resumed_at == 1 and _same(trace, setup[2])  # progress counted from step one


class _RunsCode:
    def __reduce__(self):
        return (exec, ("open(__import__('os').environ['BCR_PWNED'], 'w').write('ran')",))


def test_a_pickle_placed_in_the_folder_is_never_executed(setup, tmp_path, monkeypatch):
    _interrupted(setup, tmp_path / "ck")
    marker = tmp_path / "pwned"
    monkeypatch.setenv("BCR_PWNED", str(marker))
    with open(tmp_path / "ck" / "state_000000030.pt", "wb") as handle:
        pickle.dump({"t": 30, "payload": _RunsCode()}, handle)
    with pytest.warns(UserWarning, match="broken"):
        trace, _ = _resume(setup, tmp_path / "ck")
    assert not marker.exists() and _same(trace, setup[2])


def test_store_round_trip_and_clear(tmp_path):
    store = CheckpointStore(tmp_path / "ck", ("a",))
    records = {"a": torch.arange(10.0)}
    store.save(4, {"x": torch.ones(2)}, records)
    store.save(7, {"x": torch.zeros(2)}, records)
    loaded = {"a": torch.full((10,), -1.0)}
    state = CheckpointStore(tmp_path / "ck", ("a",)).load(loaded)
    assert state["t"] == 7 and torch.equal(state["x"], torch.zeros(2))
    assert torch.equal(loaded["a"][:7], torch.arange(7.0)) and bool((loaded["a"][7:] == -1).all())
    store.clear()
    assert not (tmp_path / "ck").exists()


def test_clear_removes_only_its_own_files(tmp_path):
    store = CheckpointStore(tmp_path / "ck", ("a",))
    store.save(2, {"x": torch.ones(1)}, {"a": torch.arange(4.0)})
    (tmp_path / "ck" / "notes.txt").write_text("mine")
    store.clear()
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == ["notes.txt"]


def test_memory_estimate_counts_every_controllers_trace():
    from bcr_torch.running.resources import estimate_memory

    one = load_config("pointmass", ["runs=100", "steps=10000", 'controllers=["ce"]'])
    four = load_config("pointmass", ["runs=100", "steps=10000"])
    assert len(four.controllers) == 4
    grow = estimate_memory(four) - estimate_memory(one)
    assert grow == 8 * 100 * 7 * 10000 * 3  # three more traces of 7 numbers per run-step


@pytest.mark.parametrize("overrides, names", [
    (['posterior.backend="pf"'], "1000 particles"),
    (['controllers=["ofu"]', "ofu.num_samples=50000000"], "ofu.num_samples = 50000000"),
    (['controllers=["bayes-lqr"]', "bayes_lqr.num_samples=50000000"],
     "bayes_lqr.num_samples = 50000000"),
    (['posterior.backend="svi"', "posterior.options.svi.elbo_draws=20000000"],
     "posterior.options.svi.elbo_draws = 20000000"),
])
def test_the_memory_check_counts_every_size_option(overrides, names):
    """A size option of millions is refused before anything is allocated, naming the option
    (the particle filter's default count is read from its options dataclass)."""
    from bcr_torch.running.resources import MemoryRefused, _sizes, check_memory, estimate_memory

    cfg = load_config("pointmass", ["runs=100", *overrides])
    assert names in _sizes(cfg)
    if "1000 particles" in names:
        assert estimate_memory(cfg) > estimate_memory(load_config("pointmass", ["runs=100"]))
        return
    with pytest.raises(MemoryRefused, match=names.replace(".", r"\.")):
        check_memory(cfg)
