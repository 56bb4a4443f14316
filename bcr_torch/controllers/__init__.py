"""Controllers: certainty equivalence, the Bayesian control rule (indirect and direct),
Bradtke's policy iteration, and an oracle. All share :class:`Controller`."""

from bcr_torch.controllers.base import Controller, feedback
from bcr_torch.controllers.direct import DirectBayesianControlRule, Oracle, PolicyIteration
from bcr_torch.controllers.indirect import BayesianControlRule, CertaintyEquivalent
from bcr_torch.controllers.posterior import PosteriorSpec

__all__ = [
    "BayesianControlRule",
    "CertaintyEquivalent",
    "Controller",
    "DirectBayesianControlRule",
    "Oracle",
    "PolicyIteration",
    "PosteriorSpec",
    "feedback",
]
