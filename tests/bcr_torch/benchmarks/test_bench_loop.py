"""``bcr bench loop``: what it prints, and that its compute floor is a part of the loop."""

import re

from bcr_torch.benchmarks import loop


def test_quick_bench_prints_every_side_the_targets_and_a_floor_below_the_loop(capsys):
    loop.main(quick=True)
    out = capsys.readouterr().out
    assert "torch threads=1, numpy/scipy BLAS threads=1" in out
    row = r"\s+\d+\s+([\d.]+)\s+([\d.]+)x"
    compiled = re.search(r"compiled closed-loop step, 100 runs" + row, out)
    python = re.search(r"Python path \(kernel='torch'\), 100 runs" + row, out)
    assert compiled and python and re.search(r"numpy/scipy loop, one run at a time" + row, out)
    speed = re.search(r"compiled step vs the numpy loop: ([\d.]+)x \(>= 100x\): (met|NOT met) "
                      r"\(a step at its floor would give (\d+)x\)", out)
    over = re.search(r"compiled step over its floor: ([\d.]+)x \(<= 2x\): (met|NOT met)", out)
    assert speed and over
    # The bound printed is the speed-up times the step's excess over its floor.
    bound = float(speed.group(1)) * float(over.group(1))
    assert abs(int(speed.group(3)) - bound) <= 0.02 * bound + 1
    floor = re.search(r"compiled work alone \(each part timed by itself\), ms per step: "
                      r"([\d.]+) \(posterior draw [\d.]+, Riccati [\d.]+, Kalman [\d.]+, "
                      r"random numbers [\d.]+\)", out)
    # The floor times a subset of the Python path's own work on the same sizes, each part
    # through the same compiled kernels: it must come out below that whole step (a floor
    # above it would mean it timed something else). The compiled step fuses those parts and
    # may come close to it.
    assert floor and 0 < float(floor.group(1)) < float(python.group(1))
