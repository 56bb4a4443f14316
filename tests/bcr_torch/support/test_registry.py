"""The one registry type behind backends, moves, plant types and controllers."""

from __future__ import annotations

import pytest
from bcr_torch.inference import BACKENDS, MOVES, InferenceInputError

from bcr_torch.controllers import CONTROLLERS
from bcr_torch.errors import ConfigError
from bcr_torch.support.registry import Registry
from bcr_torch.systems.plant_types import PLANT_TYPES


def test_register_lookup_and_list():
    reg = Registry("thing", ValueError, {"a": 1})
    assert reg.register("b", 2) == 2 and reg.names() == ("a", "b")
    assert reg.lookup("b") == 2 and reg["a"] == 1 and "a" in reg  # still a mapping
    with pytest.raises(ValueError, match="thing 'a' is already registered"):
        reg.register("a", 3)
    with pytest.raises(ValueError, match="thing must be one of a, b; got 'c'"):
        reg.lookup("c")


def test_every_family_is_one():
    for registry, error in ((BACKENDS, InferenceInputError), (MOVES, InferenceInputError),
                            (PLANT_TYPES, ConfigError), (CONTROLLERS["indirect"], ConfigError)):
        assert isinstance(registry, Registry)
        with pytest.raises(error, match="must be one of"):
            registry.lookup("no-such-name")


def test_a_misspelt_name_gets_the_closest_valid_one():
    """difflib's closest match for a misspelling, in every registry's and config's error."""
    from bcr_torch.controllers.posterior import PosteriorSpec
    from bcr_torch.running.config import load_config

    with pytest.raises(InferenceInputError, match=r"got 'nvgi' \(did you mean 'ngvi'\?\)"):
        BACKENDS.lookup("nvgi")
    with pytest.raises(ValueError, match=r"'robbins-monro' \(did you mean 'robbins_monro'\?\)"):
        PosteriorSpec(drift="robbins-monro")
    with pytest.raises(ConfigError, match=r"'direct-pointmas' \(did you mean 'direct-pointmass'"):
        load_config("direct-pointmas")
    with pytest.raises(ConfigError, match=r"posterior.bakend \(did you mean 'backend'\?\)"):
        load_config("pointmass", ['posterior.bakend="kalman"'])
    with pytest.raises(ConfigError, match=r"got 'bcrr' \(did you mean 'bcr'\?\)"):
        load_config("pointmass", ['controllers=["bcrr"]'])
    # Nothing close: no suggestion.
    with pytest.raises(InferenceInputError) as error:
        BACKENDS.lookup("zzzzzz")
    assert "did you mean" not in str(error.value)
