"""Safety envelope of the user setpoint: window, rate limit, speed ramp (pure core)."""

from __future__ import annotations

import math

import pytest

from rollservo_controller.setpoint import SetpointEnvelope, SetpointParams
from rollservo_core.errors import ParameterError
from rollservo_sim.scenario import load_scenario


def _envelope(**kw) -> SetpointEnvelope:
    return SetpointEnvelope(SetpointParams(**kw))


def test_a_setpoint_outside_the_window_is_rejected_counted_and_not_applied():
    env = _envelope()
    assert env.offer(1.0, now_s=0.0) == "outside_limits"
    assert env.rejected["outside_limits"] == 1 and env.accepted == 0
    assert env.target is None
    assert env.step(0.25e-3, t_s=0.0) == 0.25e-3  # the scenario reference goes on


@pytest.mark.parametrize("value", [math.inf, -math.inf])
def test_an_infinite_setpoint_is_rejected_as_not_finite(value):
    env = _envelope()
    assert env.offer(value, now_s=0.0) == "not_finite"
    assert env.rejected["not_finite"] == 1


def test_nan_releases_the_setpoint_back_to_the_reference():
    env = _envelope()
    assert env.offer(1e-3, now_s=0.0) is None
    assert env.offer(math.nan, now_s=1.0) is None
    assert env.target is None and env.accepted == 2


def test_setpoints_faster_than_the_rate_limit_are_rejected():
    env = _envelope(max_rate_hz=20.0)
    assert env.offer(1e-3, now_s=10.0) is None
    assert env.offer(2e-3, now_s=10.049) == "too_frequent"
    assert env.target == 1e-3
    assert env.offer(2e-3, now_s=10.051) is None
    assert env.target == 2e-3


def test_the_applied_setpoint_ramps_at_the_speed_limit_from_the_reference():
    env = _envelope(max_speed_m_s=0.02)
    env.step(0.1e-3, t_s=0.999)
    env.offer(1.1e-3, now_s=0.0)
    assert env.step(0.1e-3, t_s=1.000) == pytest.approx(0.1e-3)  # starts where the loop is
    ramp = [env.step(0.0, t_s=1.000 + k * 1e-3) for k in range(1, 61)]
    assert ramp[9] == pytest.approx(0.1e-3 + 0.02 * 0.010)  # 0.2 mm in 10 ms
    assert ramp[-1] == pytest.approx(1.1e-3)  # reached after 50 ms, then held
    assert max(b - a for a, b in zip(ramp, ramp[1:])) <= 0.02 * 1e-3 * (1 + 1e-9)


def test_plant_end_stops_narrow_the_window():
    env = SetpointEnvelope(SetpointParams(), end_stops_m=(-1e-3, 2e-3))
    assert env.window_m == (-1e-3, 2e-3)
    assert env.offer(3e-3, now_s=0.0) == "outside_limits"
    assert env.offer(1.5e-3, now_s=1.0) is None


def test_an_inverted_window_in_a_config_names_the_key_and_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "/**:\n  ros__parameters:\n    controllers:\n      setpoint:\n"
        "        min_position_m: 0.01\n        max_position_m: -0.01\n"
    )
    with pytest.raises(ParameterError) as err:
        load_scenario("no_load_sine", controllers_file=bad)
    assert "controllers.setpoint.min_position_m" in str(err.value), err.value
    assert "bad.yaml" in str(err.value), err.value
