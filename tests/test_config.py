"""optocool.config, the schema: every choice list it validates is its owner's declaration (the same
object, so a choice added by the owner is a valid value and named in the message)."""

from __future__ import annotations

from dataclasses import fields

import pytest

from optocool import algorithms, observations, policy_spec, returns
from optocool.config import SECTIONS, ConfigError
from optocool.loading import load_config

#: config key -> the owner's declaration it must validate against
OWNERS = {
    "policy.observation": observations.OBSERVATIONS,
    "policy.kind": policy_spec.KINDS,
    "policy.normalize": policy_spec.NORMALIZE,
    "policy.head": policy_spec.HEADS,
    "train.algorithm": algorithms.ALGORITHMS,
    "train.reward": returns.REWARDS,
    "train.return_baseline": returns.RETURN_BASELINES,
    "eval.readout": policy_spec.DETERMINISTIC_READOUTS,
}


def choice_fields() -> dict[str, object]:
    return {
        f"{sec}.{f.name}": f.metadata["choices"]
        for sec, cls in SECTIONS.items()
        for f in fields(cls)
        if "choices" in f.metadata
    }


def test_every_choice_list_the_config_validates_is_the_owners_object():
    found = choice_fields()
    assert sorted(found) == sorted(OWNERS)
    assert [k for k, names in found.items() if names is not OWNERS[k]] == []


@pytest.mark.parametrize("key", sorted(OWNERS))
def test_a_value_outside_the_owners_list_is_refused_naming_every_choice(key):
    with pytest.raises(ConfigError) as e:
        load_config("four_mode_linear", [f"{key}='no_such_choice'"])
    msg = str(e.value)
    assert msg.startswith(f"{key} = 'no_such_choice': must be ")
    assert all(repr(name) in msg for name in OWNERS[key])


def test_the_deterministic_readouts_are_the_readouts_but_sample():
    assert set(policy_spec.DETERMINISTIC_READOUTS) == set(policy_spec.READOUTS) - {"sample"}
