"""Backend options as typed data: every backend declares its own :class:`BackendOptions`.

A backend's options are a frozen dataclass whose fields are the option names, with their
defaults and checks (``__post_init__``, raising
:class:`~bcr_torch.errors.InferenceInputError` naming the option). A filter takes them as an
object (``options=ParticleOptions(num_particles=500)``) or as keywords
(``num_particles=500``); a keyword the backend does not declare is an error naming the option
and the backend, never silently another backend's setting.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from .errors import InferenceInputError

__all__ = ["DEFAULT_SEED", "BackendOptions", "own_generator", "resolve_options"]

#: The seed of a stochastic filter (pf, svi, ngvi) given neither ``seed`` nor ``generator``.
DEFAULT_SEED = 0


@dataclass(frozen=True)
class BackendOptions:
    """The options of a backend without options (the Kalman filter)."""

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        """Check (and canonicalise, through :meth:`_set`) every field; raise naming it."""

    def _set(self, name: str, value) -> None:
        object.__setattr__(self, name, value)  # a frozen dataclass canonicalising itself

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The option names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))


def resolve_options(backend: str, kind: type[BackendOptions], options, values: dict):
    """The options of ``backend`` from an ``options`` object of type ``kind`` or keyword
    ``values`` (not both); a keyword that ``kind`` does not declare raises naming it."""
    if options is not None:
        if not isinstance(options, kind):
            raise InferenceInputError(f"options: expected a {kind.__name__} for backend "
                                      f"{backend!r}, got {type(options).__name__}")
        if values:
            raise InferenceInputError(f"options: give a {kind.__name__} or keyword options "
                                      f"({', '.join(values)}), not both")
        return options
    names = kind.names()
    for name in values:
        if name not in names:
            raise InferenceInputError(
                f"{name}: backend {backend!r} has no such option; its options: "
                f"{', '.join(names) or 'none'}")
    return kind(**values)


def own_generator(generator: torch.Generator | None, seed: int | None) -> torch.Generator:
    """A stochastic filter's own stream: ``generator`` itself if given, else a new CPU
    generator seeded with ``seed``, else (both None) with :data:`DEFAULT_SEED`.

    ``seed=None`` means "not set": a filter made directly is as repeatable as with seed 0,
    and never touches torch's global generator; a caller that owns a stream of its own
    (:meth:`bcr_torch.controllers.posterior.PosteriorSpec.build`, in an experiment) replaces
    an unset seed with one drawn from that stream."""
    if generator is not None:
        return generator
    return torch.Generator().manual_seed(DEFAULT_SEED if seed is None else seed)
