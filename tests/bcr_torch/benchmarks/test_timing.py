"""The line every pinned benchmark prints: thread counts and the CPU they ran on."""

import os
import pathlib
import re

import pytest

from bcr_torch.benchmarks.timing import cpu_description, pinned_threads


def test_the_pinned_line_names_the_threads_and_the_cpu():
    with pinned_threads() as line:
        pass
    assert re.match(r"torch threads=\d+, numpy/scipy BLAS threads=[\d,]+, CPU: .+, \d+ cores$",
                    line), line


@pytest.mark.skipif(not pathlib.Path("/proc/cpuinfo").exists(), reason="Linux only")
def test_the_cpu_is_the_first_model_name_of_proc_cpuinfo_and_the_cores_the_process_sees():
    names = [line.split(":", 1)[1].strip() for line in
             pathlib.Path("/proc/cpuinfo").read_text(errors="replace").splitlines()
             if line.startswith("model name")]
    cores = len(os.sched_getaffinity(0))
    expected = f"{names[0] if names else ''}"
    described = cpu_description()
    assert described.endswith(f", {cores} cores")
    if expected:
        assert described.startswith(expected)
