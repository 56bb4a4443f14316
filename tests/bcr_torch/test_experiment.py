"""Summaries: runs that diverged anywhere are excluded, whatever step they diverged at."""

import torch

from bcr_torch.experiment import inverse_wishart, summarise
from bcr_torch.simulate import Trace


def test_a_run_that_diverges_inside_the_window_is_excluded():
    steps, runs = 10, 3
    zeros = torch.zeros(steps, runs, dtype=torch.float64)
    trace = Trace(gain_error=torch.ones(steps, runs, dtype=torch.float64), cost=zeros.clone(),
                  gain_first=zeros.clone(), gain_mean=torch.zeros(steps, 1, 1),
                  gain_var=torch.zeros(steps, 1, 1), states=torch.zeros(steps, 1, 1),
                  param_mean=zeros.clone(), param_std=zeros.clone(),
                  failed_solves=torch.zeros(steps, dtype=torch.int64),
                  diverged=torch.tensor([False, False, True]), expected_cost=zeros.clone(),
                  max_state_norm=torch.zeros(runs, dtype=torch.float64),
                  new_models=torch.zeros(runs, dtype=torch.int64), ess=zeros.clone(),
                  resamples=torch.zeros(runs, dtype=torch.int64))
    trace.gain_error[:, 2] = 100.0
    trace.gain_error[8:, 2] = float("nan")  # run 2 diverged at step 8, inside the window
    summary = summarise(trace, window=5)
    assert summary["gain_error"]["mean"] == 1.0 and summary["diverged_runs"] == 1


def test_inverse_wishart_draws_are_symmetric_positive_definite():
    draws = inverse_wishart((200,), 2, 2, torch.Generator().manual_seed(0))
    assert torch.allclose(draws, draws.mT)
    assert bool((torch.linalg.eigvalsh(draws) > 0).all())
