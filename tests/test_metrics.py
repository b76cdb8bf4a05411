import numpy as np
import pytest

from rollservo_sim.metrics import SUM_BLOCK, MetricsAccumulator, compute_metrics
from rollservo_core.timeseries import TimeSeries


def _series(x, x_d, u, **meta):
    t = np.arange(len(x)) * 1e-3
    return TimeSeries.from_mapping(
        t, {"x": x, "x_d": x_d, "u": u}, {"control_period_s": 1e-3, "settle_time_s": 0.5, **meta}
    )


def test_errors_after_settle_ignore_the_transient():
    n = 1000
    x_d = np.zeros(n)
    x = np.where(np.arange(n) < 400, 1e-3, 1e-6)
    m = compute_metrics(_series(x, x_d, np.zeros(n), amplitude_m=1e-3))
    assert m["max_abs_error_m"] == pytest.approx(1e-3)
    assert m["max_abs_error_after_settle_m"] == pytest.approx(1e-6)
    assert m["max_abs_error_after_settle_pct"] == pytest.approx(0.1)


def test_control_total_variation_is_per_second():
    u = np.tile([0.0, 0.1], 500)  # 999 jumps of 0.1 in 1 s
    m = compute_metrics(_series(np.zeros(1000), np.zeros(1000), u, amplitude_m=1.0))
    assert m["control_tv_per_s"] == pytest.approx(99.9)


def _step_metrics(x: np.ndarray, step_time_s: float = 0.1) -> dict:
    t = np.arange(len(x)) * 1e-3
    return compute_metrics(
        _series(
            x,
            np.where(t < step_time_s, 0.0, 1.0),
            np.zeros_like(t),
            reference_kind="step",
            step_time_s=step_time_s,
            amplitude_m=1.0,
        )
    )


def test_step_response_settle_time_and_overshoot():
    t = np.arange(0, 1, 1e-3)
    m = _step_metrics(np.where(t < 0.1, 0.0, 1.0 + 0.1 * np.exp(-(t - 0.1) / 0.05)))
    assert m["overshoot"] == pytest.approx(0.1, rel=1e-3)
    assert m["settle_time_s"] == pytest.approx(0.05 * np.log(5), abs=2e-3)  # 0.1 e^-t/tau = 0.02


def test_step_that_never_settles_reports_nan():
    assert np.isnan(_step_metrics(np.zeros(1000))["settle_time_s"])


def test_a_run_handed_over_in_pieces_gives_the_metrics_of_the_whole_bit_for_bit():
    n = 3 * SUM_BLOCK + 123
    t = np.arange(n) * 1e-3
    rng = np.random.default_rng(1)
    x_d = np.where(t < 0.5, 0.0, 1e-3)
    x = x_d + 1e-5 * np.exp(-t) * rng.standard_normal(n)
    cols = {
        "x": x,
        "x_d": x_d,
        "u": rng.uniform(-1, 1, n),
        "z4": rng.standard_normal(n),
        "f": rng.standard_normal(n),
    }
    meta = {
        "control_period_s": 1e-3,
        "settle_time_s": 0.5,
        "reference_kind": "step",
        "step_time_s": 0.5,
        "load_step_time_s": 20.0,
    }
    whole = compute_metrics(TimeSeries.from_mapping(t, cols, meta))
    acc = MetricsAccumulator(meta)
    for lo, hi in ((0, 7), (7, SUM_BLOCK + 5), (SUM_BLOCK + 5, 2 * SUM_BLOCK), (2 * SUM_BLOCK, n)):
        acc.add(TimeSeries.from_mapping(t[lo:hi], {k: v[lo:hi] for k, v in cols.items()}, meta))
    pieces = acc.result()
    assert {"load_recovery_time_s", "settle_time_s", "disturbance_rms"} <= set(whole)
    assert pieces == whole


def test_load_step_dip_and_recovery_time():
    t = np.arange(0, 1, 1e-3)
    x = np.where(t < 0.5, 0.0, -100e-6 * np.exp(-(t - 0.5) / 0.01))
    ts = TimeSeries.from_mapping(
        t,
        {"x": x, "x_d": np.zeros_like(t), "u": np.zeros_like(t)},
        {"control_period_s": 1e-3, "load_step_time_s": 0.5},
    )
    m = compute_metrics(ts)
    assert m["max_abs_error_after_load_step_m"] == pytest.approx(100e-6)
    assert m["load_recovery_time_s"] == pytest.approx(0.01 * np.log(20), abs=2e-3)


@pytest.mark.parametrize("step_time_s", [0.0, 0.1])
def test_a_downward_step_settles_and_overshoots_downwards_also_at_t0(step_time_s):
    t = np.arange(0, 1, 1e-3)
    after = t >= step_time_s
    x_d = np.where(after, -1e-3, 0.0)
    x = np.where(after, -1e-3 * (1.0 + 0.1 * np.exp(-(t - step_time_s) / 0.05)), 0.0)
    x[0] = 0.0  # at rest before the step, also when the step is at the first sample
    m = compute_metrics(
        _series(
            x,
            x_d,
            np.zeros_like(t),
            reference_kind="step",
            step_time_s=step_time_s,
            amplitude_m=1e-3,
        )
    )
    assert m["overshoot"] == pytest.approx(0.1, rel=3e-2)  # 0.098 at t0: x[1] is 1 ms in
    assert m["settle_time_s"] == pytest.approx(0.05 * np.log(5), abs=2e-3)
