"""Controllers: certainty equivalence, the Bayesian control rule (indirect, direct and on
linearised nonlinear plants), Bradtke's policy iteration, and an oracle. All share
:class:`Controller`."""

from bcr_torch.controllers.base import Controller, PosteriorController, feedback
from bcr_torch.controllers.direct import DirectBayesianControlRule, Oracle, PolicyIteration
from bcr_torch.controllers.indirect import BayesianControlRule, CertaintyEquivalent
from bcr_torch.controllers.nonlinear import LinearizedLQR
from bcr_torch.controllers.posterior import PosteriorSpec

__all__ = [
    "BayesianControlRule",
    "CertaintyEquivalent",
    "Controller",
    "DirectBayesianControlRule",
    "LinearizedLQR",
    "Oracle",
    "PolicyIteration",
    "PosteriorController",
    "PosteriorSpec",
    "feedback",
]
