import numpy as np
import pytest

from rollservo_controller.td import TdParams, ThirdOrderTD, fhan

# r = 1, h = 0.1 -> d = 0.1, d0 = 0.01; values computed by hand from eq. 8
FHAN_CASES = [
    # (x1 - v, x2, expected)   branch
    (1.0, 0.0, -1.0),  # |y| > d0, |a| > d: a0 = sqrt(0.01 + 8) -> a = 1.365 -> -r
    (-1.0, 0.0, 1.0),  # same with y < 0: needs sign(y) in a = x2 + (a0 - d)/2 sign(y)
    (0.02, -0.05, -0.802776),  # |y| > d0, |a| <= d: y = 0.015, a = -0.05 + 0.130278
    (-0.02, 0.05, 0.802776),  # mirror image
    (0.005, 0.0, -0.5),  # |y| <= d0: a = y / h = 0.05 -> -r a / d
    (0.015, -0.1, 0.5),  # |y| <= d0: y = 0.005, a = -0.1 + 0.05
]


@pytest.mark.parametrize("x1_minus_v, x2, expected", FHAN_CASES)
def test_fhan_matches_hand_computed_values(x1_minus_v, x2, expected):
    assert fhan(x1_minus_v, x2, 1.0, 0.1) == pytest.approx(expected, abs=1e-6)


def test_fhan_is_odd():
    for e, v in [(0.3, 0.1), (0.004, -0.02), (2.0, -3.0)]:
        assert fhan(-e, -v, 2.0, 0.05) == pytest.approx(-fhan(e, v, 2.0, 0.05))


def _run_sine(form, amplitude, seconds, **kw):
    td = ThirdOrderTD(TdParams(form=form, **kw))
    dt = 1e-3
    worst = np.zeros(4)
    peak = 0.0
    for k in range(int(seconds / dt)):
        t = (k + 1) * dt
        out = td.step(amplitude * np.sin(t), dt)[0]
        peak = max(peak, abs(out[0]))
        if t > 2.0:
            truth = amplitude * np.array([np.sin(t), np.cos(t), -np.sin(t), -np.cos(t)])
            worst = np.maximum(worst, np.abs(out - truth))
    return worst / amplitude, peak


def test_printed_third_order_td_diverges_on_sin_t():
    # eq. 7 as printed, T = h = 1 ms, r = 0.0001 / h^2 = 100 (PAPER-NOTES item 2)
    _, peak = _run_sine("printed", 1.0, 20.0, speed_m_s2=100.0, filter_factor_s=1e-3)
    assert peak > 1e3


def test_cascade_td_tracks_value_and_two_derivatives_of_a_sine():
    worst, _ = _run_sine(
        "cascade", 1e-3, 8.0, speed_m_s2=1.0, speed2_m_s3=100.0, filter_factor_s=1e-3
    )
    assert worst[0] < 0.005 and worst[1] < 0.005 and worst[2] < 0.01


def test_cascade_td_step_has_no_overshoot():
    td = ThirdOrderTD(TdParams())
    values = [td.step(1e-3, 1e-3)[0, 0] for _ in range(500)]
    assert max(values) <= 1e-3 * 1.001
    assert values[-1] == pytest.approx(1e-3, rel=1e-3)
