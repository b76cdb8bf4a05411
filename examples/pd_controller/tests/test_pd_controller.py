"""The example plugin's own tests (``pip install ./examples/pd_controller`` first)."""

from __future__ import annotations

import math

import pytest

from pd_controller import PLUGIN, PdFeedForward, PdParams
from pd_controller.compiled import PLUGIN as COMPILED
from rollservo_controller.plugins import Sample, packaged_params
from rollservo_core.errors import ParameterError
from rollservo_core.params import build

T = 1e-3


def _law(**params) -> PdFeedForward:
    law = PdFeedForward(PdParams(**params), T, plant=None)
    law.reset(0.0)
    return law


def test_the_proportional_term_is_the_bandwidth_over_the_velocity_gain():
    law = _law(feedforward=False)
    assert law.step(Sample(0.0, 1e-5, math.nan, T)) == pytest.approx(200.0 / 0.02567 * 1e-5)


def test_the_command_is_saturated_to_one():
    assert _law().step(Sample(0.0, 1.0, math.nan, T)) == 1.0
    assert _law().step(Sample(0.0, -1.0, math.nan, T)) == -1.0


def test_the_feed_forward_is_the_aim_rate_over_the_velocity_gain():
    law = _law(bandwidth_rad_s=1e-9)  # no feedback to speak of
    law.step(Sample(0.0, 0.0, math.nan, T))
    u = law.step(Sample(0.0, 1e-5, math.nan, T))  # aim moving at 10 mm/s
    assert u == pytest.approx(1e-5 / T / 0.02567, rel=1e-6)


def test_a_coasted_sample_keeps_the_aim_rate_continuous():
    law = _law(bandwidth_rad_s=1e-9)
    law.step(Sample(0.0, 0.0, math.nan, T))
    law.coast(Sample(math.nan, 1e-5, 0.0, T))
    u = law.step(Sample(0.0, 2e-5, math.nan, T))
    assert u == pytest.approx(1e-5 / T / 0.02567, rel=1e-6)


def test_a_bad_gain_is_refused_naming_it():
    with pytest.raises(ParameterError, match="bandwidth_rad_s"):
        build(PdParams, {"bandwidth_rad_s": -1.0}, source="my.yaml")


def test_it_is_registered_as_the_controller_pd():
    from rollservo_controller.controllers import available_controllers

    assert PLUGIN.name == "pd"
    assert "pd" in available_controllers()


@pytest.mark.parametrize("plugin", [PLUGIN, COMPILED], ids=lambda p: p.name)
def test_the_packaged_params_file_gives_each_plugin_the_dataclass_defaults(plugin):
    # pd.yaml is what users read and copy: it must not drift from the code
    assert packaged_params(plugin) == PdParams()
