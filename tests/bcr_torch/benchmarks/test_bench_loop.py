"""``bcr bench loop``: what it prints, and that its compute floor is a part of the loop."""

import re

from bcr_torch.benchmarks import loop


def test_quick_bench_prints_both_sides_the_target_and_a_floor_below_the_loop(capsys):
    loop.main(quick=True)
    out = capsys.readouterr().out
    assert "torch threads=1, numpy/scipy BLAS threads=1" in out
    ours = float(re.search(r"100 runs in one batch\s+\d+\s+([\d.]+)", out).group(1))
    assert re.search(r"speed-up: [\d.]+x   target: >= 100x   met: (yes|NO)", out)
    floor = re.search(r"compiled work alone, ms per step: ([\d.]+) \(posterior draw [\d.]+, "
                      r"Riccati [\d.]+, Kalman [\d.]+, random numbers [\d.]+\)", out)
    # The floor times a subset of the loop's own work on the same sizes: it must come out
    # below the whole step (a floor above it would mean it timed something else).
    assert floor and 0 < float(floor.group(1)) < ours
