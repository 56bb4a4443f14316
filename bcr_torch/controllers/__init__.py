"""Controllers: certainty equivalence (with and without exploration), the Bayesian control rule
(indirect, direct and on linearised nonlinear plants), lazy Thompson sampling, optimism by
sampling (at a fixed, an information-annealed or a risk temperature), Bradtke's policy
iteration, and an oracle. All share :class:`Controller`; configs name them through one
registry (:data:`CONTROLLERS`)."""

from bcr_torch.controllers.base import Controller, PosteriorController, feedback
from bcr_torch.controllers.bayes_lqr import BayesLQR
from bcr_torch.controllers.direct import DirectBayesianControlRule, Oracle, PolicyIteration
from bcr_torch.controllers.indirect import (
    BayesianControlRule,
    CertaintyEquivalent,
    ExploringCertaintyEquivalent,
    LazySchedule,
    OptimisticSampling,
    ThompsonSampling,
)
from bcr_torch.controllers.nonlinear import LinearizedLQR
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.controllers.registry import CONTROLLERS, build_controller, register_controller
from bcr_torch.controllers.risk_optimism import RiskTemperedOptimism

__all__ = [
    "CONTROLLERS",
    "BayesLQR",
    "BayesianControlRule",
    "CertaintyEquivalent",
    "Controller",
    "DirectBayesianControlRule",
    "ExploringCertaintyEquivalent",
    "LazySchedule",
    "LinearizedLQR",
    "OptimisticSampling",
    "Oracle",
    "PolicyIteration",
    "PosteriorController",
    "PosteriorSpec",
    "RiskTemperedOptimism",
    "ThompsonSampling",
    "build_controller",
    "feedback",
    "register_controller",
]
