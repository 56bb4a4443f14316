"""Output folders: one writer, whole files, broken files recomputed to identical numbers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from bcr_torch.cli import main
from bcr_torch.errors import OutputError
from bcr_torch.storage.output import FolderBusy, FolderLock, atomic_path, write_json

TINY = ["run", "random-plants", "--runs", "3", "--steps", "40", "--controllers", "ce,bcr",
        "--quiet", "--set", "checkpoint_every=10"]


def _results(folder):
    return json.loads((folder / "results.json").read_text())["controllers"]


def _bcr(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "bcr_torch.cli", *args], capture_output=True,
                          text=True, **kwargs)


def test_lock_refuses_a_second_process_and_names_the_holder(tmp_path):
    code = ("from bcr_torch.storage.output import FolderLock\n"
            f"FolderLock({str(tmp_path)!r}).__enter__()")
    with FolderLock(tmp_path):
        other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert other.returncode != 0
        assert "FolderBusy" in other.stderr and f"pid {os.getpid()}" in other.stderr
        with FolderLock(tmp_path):  # re-entrant in the holding process
            pass
        again = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert again.returncode != 0  # still held after the inner block
    free = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert free.returncode == 0, free.stderr  # released on exit


@pytest.mark.parametrize("content", ["dead", "empty", "garbage"])
def test_a_lock_file_left_behind_is_no_obstacle(tmp_path, content):
    import socket

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    text = {"dead": f"{dead.pid} {socket.gethostname()}\n", "empty": "",
            "garbage": "\x00\x01 not a lock"}[content]
    (tmp_path / ".bcr.lock").write_text(text)
    with FolderLock(tmp_path):
        assert (tmp_path / ".bcr.lock").read_text().split()[0] == str(os.getpid())


def test_the_lock_of_a_killed_holder_is_released(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time\nfrom bcr_torch.storage.output import FolderLock\n"
        f"FolderLock({str(tmp_path)!r}).__enter__()\nprint('held', flush=True)\n"
        "time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(FolderBusy, match=f"pid {holder.pid}"):
        FolderLock(tmp_path).__enter__()
    holder.kill()
    holder.wait()
    with FolderLock(tmp_path):  # the kernel dropped the dead holder's lock
        pass


def test_two_runs_into_one_folder_the_second_is_refused(tmp_path):
    import signal

    ref, shared = tmp_path / "ref", tmp_path / "shared"
    run = ["run", "random-plants", "--runs", "3", "--steps", "300", "--controllers", "bcr",
           "--quiet"]
    assert main([*run, "--out", str(ref)]) == 0  # the undisturbed reference, in process
    first = subprocess.Popen([sys.executable, "-m", "bcr_torch.cli", *run, "--out",
                              str(shared)], stderr=subprocess.PIPE, text=True)
    try:
        lock, deadline = shared / ".bcr.lock", time.time() + 120
        # The holder writes its pid into the lock file once it holds the lock (before any
        # step runs); frozen then, it holds the lock however fast or slow the machine is.
        while time.time() < deadline and not (
                lock.exists() and lock.read_text().startswith(f"{first.pid} ")):
            time.sleep(0.01)
        first.send_signal(signal.SIGSTOP)
        assert first.poll() is None, "the first run ended before it could be held"
        second = _bcr(*run, "--seed", "1", "--out", str(shared))
    finally:
        first.send_signal(signal.SIGCONT)
    _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err
    assert second.returncode == 2
    err = second.stderr.strip()
    assert len(err.splitlines()) == 1 and f"pid {first.pid}" in err
    # The first run's numbers are those of an undisturbed run; the seed is the first's.
    assert _results(shared) == _results(ref)
    assert json.loads((shared / "config.json").read_text())["config"]["seed"] == 0


def test_a_folder_of_another_config_is_refused_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "r"
    out.mkdir()
    (out / ".bcr.lock").write_text("")  # a folder a bcr run wrote, for another config
    write_json(out / "config.json", {"config": {"seed": 99}})
    before = sorted(p.name for p in out.iterdir() if p.name != ".bcr.lock")
    assert main([*TINY, "--out", str(out)]) == 2
    assert "different (or unknown) config" in capsys.readouterr().err
    # Nothing but the (released, empty) lock file: no config, checkpoint or trace written.
    assert sorted(p.name for p in out.iterdir() if p.name != ".bcr.lock") == before


@pytest.mark.parametrize("kernel,variable", [("riccati", "BCR_RICCATI_BACKEND"),
                                             ("kalman", "BCR_KALMAN_BACKEND"),
                                             ("loop", "BCR_LOOP_BACKEND")])
def test_a_resume_under_another_kernel_is_refused_in_one_line(tmp_path, kernel, variable):
    """config.json records the kernel path of each compiled kernel; the same command under the
    other path (which agrees only to round-off) is refused, leaving the folder as it was."""
    from bcr_torch.running.kernels import kernels_in_use

    if kernels_in_use()[kernel] != "cpp":
        pytest.skip("the compiled kernel is not built here")
    out = tmp_path / "r"
    assert main([*TINY, "--out", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["kernels"][kernel] == "cpp"
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    other = _bcr(*TINY, "--out", str(out), env={**os.environ, variable: "torch"})
    assert other.returncode == 2, other.stderr
    errors = [line for line in other.stderr.splitlines() if line.startswith("bcr: error")]
    assert len(errors) == 1 and f"{variable}=cpp" in errors[0] and "torch one" in errors[0]
    assert "Traceback" not in other.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_a_folder_recorded_before_a_kernel_existed_resumes_only_without_it(tmp_path, capsys):
    """A kernel that config.json does not name did not exist when the folder was written: its
    numbers came from the torch path, so a resume under the compiled one is refused."""
    from bcr_torch.running.kernels import kernels_in_use

    if kernels_in_use()["loop"] != "cpp":
        pytest.skip("the compiled closed-loop kernel is not built here")
    out = tmp_path / "r"
    assert main([*TINY, "--out", str(out)]) == 0
    saved = json.loads((out / "config.json").read_text())
    del saved["kernels"]["loop"]
    (out / "config.json").write_text(json.dumps(saved))
    capsys.readouterr()
    assert main([*TINY, "--out", str(out)]) == 2
    assert "BCR_LOOP_BACKEND=torch" in capsys.readouterr().err


def test_a_run_no_controller_of_which_takes_the_loop_kernel_resumes_without_its_record(
        tmp_path, capsys):
    """An experiment whose controllers all take the Python path (here the UKF posterior)
    records the closed-loop kernel as unused, and a folder written before that kernel existed
    resumes under it: its path cannot change the numbers."""
    from bcr_torch.running.kernels import kernels_in_use

    if kernels_in_use()["loop"] != "cpp":
        pytest.skip("the compiled closed-loop kernel is not built here")
    out = tmp_path / "r"
    command = [*TINY, "--backend", "ukf", "--out", str(out)]
    assert main(command) == 0
    saved = json.loads((out / "config.json").read_text())
    assert saved["kernels"]["loop"] == "unused"
    first = _results(out)
    del saved["kernels"]["loop"]
    (out / "config.json").write_text(json.dumps(saved))
    (out / "trace_bcr.npz").unlink()  # recomputed on the resume
    capsys.readouterr()
    assert main(command) == 0, capsys.readouterr().err
    assert _results(out) == first


def test_atomic_path_leaves_the_old_file_when_the_write_fails(tmp_path):
    target = tmp_path / "results.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == [
        "results.json"]


def test_a_write_failure_exits_2_with_one_line(tmp_path, monkeypatch, capsys):
    import errno

    def full_disk(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    assert main([*TINY, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "No space left on device" in err
    with pytest.raises(OutputError):
        write_json(tmp_path / "x.json", {})


@pytest.mark.parametrize("where", ["file", "under_file"])
def test_bad_out_paths_exit_2_with_one_line(tmp_path, capsys, where):
    blocker = tmp_path / "afile"
    blocker.write_text("")
    out = blocker if where == "file" else blocker / "sub"
    assert main([*TINY, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "afile" in err


def test_a_truncated_trace_is_reported_and_recomputed_to_the_same_numbers(tmp_path, capsys):
    out = tmp_path / "r"
    assert main([*TINY, "--out", str(out)]) == 0
    expected = _results(out)
    # Without the manifest (a folder whose run was killed before it ended, or written by an
    # earlier version) the trace's own checks catch the damage; with it, the manifest does
    # (storage/test_manifest.py).
    (out / "bcr-manifest.json").unlink()
    trace = out / "trace_bcr.npz"
    trace.write_bytes(trace.read_bytes()[: trace.stat().st_size // 2])
    capsys.readouterr()
    assert main([*TINY, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "trace_bcr.npz is broken" in err and "recomputing bcr" in err
    assert _results(out) == expected


def test_an_empty_trace_is_recomputed(tmp_path, capsys):
    out = tmp_path / "r"
    assert main([*TINY, "--out", str(out)]) == 0
    expected = _results(out)
    (out / "trace_ce.npz").write_bytes(b"")
    assert main([*TINY, "--out", str(out)]) == 0
    assert _results(out) == expected


_KILL_IN_FINAL_WRITE = """
import os, signal, sys
import numpy as np
import bcr_torch.storage.trace as trace

def killed_mid_write(handle, arrays):
    handle.write(b"PK\\x03\\x04 partial")
    handle.flush()
    os.kill(os.getpid(), signal.SIGKILL)

trace.write_npz = killed_mid_write
from bcr_torch.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_kill_9_during_the_final_trace_write_resumes_to_identical_results(tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    args = ["run", "random-plants", "--runs", "3", "--steps", "45", "--controllers", "bcr",
            "--quiet", "--set", "checkpoint_every=10"]
    assert _bcr(*args, "--out", str(ref)).returncode == 0
    killed = subprocess.run([sys.executable, "-c", _KILL_IN_FINAL_WRITE, *args, "--out",
                             str(run)], capture_output=True, text=True)
    assert killed.returncode == -9
    assert not (run / "trace_bcr.npz").exists()  # only a temporary file was being written
    assert (run / "checkpoint_bcr").is_dir()
    again = _bcr(*args, "--out", str(run))  # the dead process's lock is stale: taken over
    assert again.returncode == 0, again.stderr
    assert _results(run) == _results(ref)
    assert not any(p.name.startswith(".tmp-") for p in run.iterdir())
    assert not (run / "checkpoint_bcr").exists()


def test_write_npz_reads_back_exactly_and_deflates_only_what_shrinks(tmp_path):
    import zipfile

    import numpy as np

    from bcr_torch.storage.trace import write_npz

    g = np.random.default_rng(0)
    noisy = g.normal(size=(5000, 100))
    late = noisy.copy()
    late[:400] = np.nan  # NaN at the start, noise after: judged by samples over the member
    arrays = {"noisy": noisy, "late": late, "nan": np.full((5000, 100), np.nan),
              "steps": np.repeat(g.normal(size=50), 10_000), "small": g.normal(size=(7, 3)),
              "flags": g.random(100) < 0.5, "counts": np.arange(5000)}
    path = tmp_path / "t.npz"
    with open(path, "wb") as handle:
        write_npz(handle, arrays)
    with np.load(path) as data:
        assert sorted(data.files) == sorted(arrays)
        for name, array in arrays.items():
            assert data[name].dtype == array.dtype
            np.testing.assert_array_equal(data[name], array)
    with zipfile.ZipFile(path) as archive:
        kinds = {info.filename: info.compress_type for info in archive.infolist()}
    stored, deflated = zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED
    assert kinds == {"noisy.npy": stored, "late.npy": stored, "nan.npy": deflated,
                     "steps.npy": deflated, "small.npy": deflated, "flags.npy": deflated,
                     "counts.npy": deflated}


def test_a_flipped_byte_in_a_stored_trace_member_is_reported(tmp_path, capsys):
    """A stored (not deflated) member has no deflate stream to break: its CRC catches it."""
    import zipfile

    from bcr_torch.storage.trace import TraceBroken, load_trace

    out = tmp_path / "r"
    argv = ["run", "random-plants", "--runs", "3", "--steps", "3000", "--controllers", "bcr",
            "--quiet", "--out", str(out)]  # 72 kB per (steps, runs) record: large enough
    assert main(argv) == 0
    expected = _results(out)
    (out / "bcr-manifest.json").unlink()  # the trace's own CRCs, as in the test above
    trace = out / "trace_bcr.npz"
    with zipfile.ZipFile(trace) as archive:
        info = next(i for i in archive.infolist() if i.compress_type == zipfile.ZIP_STORED
                    and i.file_size > 1000)
    data = bytearray(trace.read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    data[start + info.file_size // 2] ^= 0x40  # inside the member's array data
    trace.write_bytes(bytes(data))
    with pytest.raises(TraceBroken):
        load_trace(trace)
    capsys.readouterr()
    assert main(argv) == 0
    assert "trace_bcr.npz is broken" in capsys.readouterr().err
    assert _results(out) == expected


def test_a_lock_file_that_is_a_symlink_is_refused_not_followed(tmp_path):
    """A ``.bcr.lock`` linking to a file elsewhere must not get that file emptied."""
    from bcr_torch.storage.output import LOCK_NAME

    elsewhere = tmp_path / "precious.txt"
    elsewhere.write_text("keep me\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).symlink_to(elsewhere)
    with pytest.raises(OutputError, match="is a symbolic link"), FolderLock(out):
        pass
    assert elsewhere.read_text() == "keep me\n"


def test_a_temporary_name_that_is_a_symlink_is_not_written_through(tmp_path):
    from bcr_torch.storage.output import write_text

    elsewhere = tmp_path / "precious.txt"
    elsewhere.write_text("keep me\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / f".tmp-{os.getpid()}-results.json").symlink_to(elsewhere)
    write_text(out / "results.json", "{}")
    assert elsewhere.read_text() == "keep me\n" and (out / "results.json").read_text() == "{}"


def test_a_checkpoint_write_that_torch_fails_is_one_output_error(tmp_path, monkeypatch):
    """torch.save reports a full disk as RuntimeError (its stream writer), not OSError."""
    import torch

    from bcr_torch.storage import checkpoint

    def full_disk(*args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 64")

    monkeypatch.setattr(checkpoint.torch, "save", full_disk)
    store = checkpoint.CheckpointStore(tmp_path / "ck", ("cost",))
    with pytest.raises(OutputError, match=r"^cannot write checkpoint "
                                          r"\S*chunk_000000000_000000001.pt: \[enforce"):
        store.save(1, {"x": 1}, {"cost": torch.zeros(1)})
    assert not any(p.name.startswith(".tmp-") for p in (tmp_path / "ck").iterdir())
