import numpy as np
import pytest

from rollservo_controller.eso import EsoParams, ExtendedStateObserver, fal


def test_fal_outside_the_linear_zone_is_a_signed_power():
    assert fal(0.04, 0.5, 0.01) == pytest.approx(0.2)
    assert fal(-0.04, 0.5, 0.01) == pytest.approx(-0.2)


def test_fal_inside_the_linear_zone_is_linear_and_continuous_at_delta():
    assert fal(0.005, 0.5, 0.01) == pytest.approx(0.005 / 0.1)
    assert fal(0.01, 0.25, 0.01) == pytest.approx(fal(0.01 + 1e-12, 0.25, 0.01))


def test_eso_converges_to_states_and_disturbance_of_a_known_plant():
    # x''' = b0 u + f with f = 40 + 20 sin(2t) m/s^3, a chirp-like input u
    b0, dt = 2.0e5, 1e-3
    eso = ExtendedStateObserver(
        EsoParams(bandwidth_rad_s=400.0, input_gain_m_s3=b0, fal_delta_m=1e-3)
    )
    x = np.zeros(3)
    worst = np.zeros(4)
    for k in range(6000):
        t = k * dt
        u = 1e-4 * np.sin(3.0 * t)
        eso.step(x[:1], np.array([u]), dt)
        f = 40.0 + 20.0 * np.sin(2.0 * t)
        for _ in range(10):
            x = x + dt / 10 * np.array([x[1], x[2], b0 * u + f])
        if t > 3.0:
            truth = np.array([*x, 40.0 + 20.0 * np.sin(2.0 * (t + dt))])
            worst = np.maximum(worst, np.abs(eso.z[0] - truth) / np.maximum(np.abs(truth), 1))
    assert worst[0] < 1e-3, worst
    assert worst[3] < 0.05, worst
