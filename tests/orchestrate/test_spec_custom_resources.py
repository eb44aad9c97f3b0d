"""``resources.custom``: Ray custom resources a trial needs, validated before Ray starts, passed to Tune."""

from __future__ import annotations

import pytest

from orchestrate.spec import SweepError, load_sweep
from orchestrate.sweep import _ray_resources
from tests.orchestrate.conftest import write_tiny_sweep


def test_custom_resources_reach_the_trial_and_its_description(tmp_path):
    spec = load_sweep(write_tiny_sweep(tmp_path, resources={"cpu": 1, "custom": {"node2": 1, "bigmem": 0.5}}))
    assert spec.resources.custom == {"node2": 1.0, "bigmem": 0.5}
    assert _ray_resources(spec) == {"cpu": 1, "node2": 1.0, "bigmem": 0.5}
    assert spec.resources.describe() == "cpu=1 bigmem=0.5 node2=1"
    smoke = load_sweep(write_tiny_sweep(tmp_path, resources={"cpu": 2, "custom": {"node2": 1}},
                                        smoke={"resources": {"cpu": 1}}), smoke=True)
    assert smoke.resources.custom == {"node2": 1.0} and smoke.resources.cpu == 1  # the smoke section keeps it


@pytest.mark.parametrize(("custom", "message"), [
    ({"GPU": 1}, r"resources\.custom\.GPU .*not CPU, GPU, memory.*use cpu / gpu"),
    ({"memory": 1}, r"resources\.custom\.memory "),
    ({"1st": 1}, r"resources\.custom\.1st .*starting with a letter"),
    ({"node2": 0}, r"resources\.custom\.node2 .*> 0"),
    ({"node2": "one"}, r"resources\.custom\.node2 .*expected a number"),
    ([1], r"resources\.custom .*expected a mapping"),
])
def test_bad_custom_resources_name_the_key_and_the_fix(tmp_path, custom, message):
    with pytest.raises(SweepError, match=message):
        load_sweep(write_tiny_sweep(tmp_path, resources={"cpu": 1, "custom": custom}))
