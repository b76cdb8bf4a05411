"""Linear ADRC (LADRC) with bandwidth parameterisation, discretised for the 1 kHz loop.

Gao's linear ADRC: the plant is modelled as an n-th order chain

    x^(n) = alpha_1 x + ... + alpha_n x^(n-1) + b0 u + f,

the total disturbance ``f`` is a state of a linear (n+1)-th order extended state observer
(LESO), and the law cancels it:

    u = (r^(n) + sum_i k_i (r_i - z_i) - sum_i alpha_i z_i - z_(n+1)) / b0,

with the controller gains ``k_i`` the coefficients of ``(s + w_c)^n`` and the observer
poles at the image of ``(s + w_o)^(n+1)``: the two bandwidths w_c, w_o are the only
tuning knobs. ``r_i`` are the TD outputs (x_d, x_d', x_d'', x_d''').

Options (`LadrcParams`), each a documented choice:

* ``order`` n = 1, 2, 3: which reduced form of eq. 5 the observer assumes. The cylinder
  is third order (eq. 5, ``x''' = a1 x + a2 x' + a3 x'' + b u + d``); dropping the highest
  derivatives gives the lower orders (`reduced_model`). Order 1 is the hydraulic
  integrator ``x' = K_v u + f`` (``b0 = -b/a2 = K_v``, the valve's piston speed per unit
  command): at 1 kHz the 445 Hz resonance is then part of the unmodelled dynamics, which
  the observer and law never try to move. Order 3 is the paper's structure; model-free
  its observer estimates ``a2 x'`` (~ -omega_h^2 x') as part of the disturbance.
* ``model_assisted``: put the known alpha_i of the reduced model into the observer and the
  law (z_(n+1) then is only the residual); off = the classical model-free LADRC.
* ``discretisation``: ``zoh`` (exact zero-order-hold model of the chain, observer poles at
  ``exp(-w_o T)``, the exact discrete image of ``(s + w_o)^(n+1)``) or ``euler`` (forward
  Euler, ``z(k+1) = z + T (A z + B u + beta (y - z1))``, poles at ``1 - w_o T``; the
  common textbook discrete LESO, kept for comparison).
* ``current_estimator``: use y(k) in the estimate used at sample k (no one-period
  measurement delay in the loop) or the one-step predictor.

The default (`LadrcParams`) is order 1, model-free, ZOH, current estimator; how it was
chosen: docs/control/controllers.md.

The observer is fed the command actually applied (saturated, from the previous period).
The ZOH model, matrix exponential and observer pole placement reuse `zoh_discretise` and
`acker` of `rollservo_core.discrete`. The per-sample work runs in one numba kernel
over the batch dimension (N, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from rollservo_core.errors import ParameterError
from rollservo_core.params import spec
from rollservo_core.discrete import acker, zoh_discretise
from rollservo_controller.kernels import KernelController, register_row, zoh_predict
from rollservo_controller.td import TdKernel, TdParams, ThirdOrderTD, td_row
from rollservo_plant.params import PlantParams


@dataclass(frozen=True)
class LadrcParams:
    """Linear ADRC of order n, bandwidth-parameterised (Gao 2003), ZOH-discretised LESO."""

    bandwidth_rad_s: float = spec(
        44.29, "rad/s", low=0.0, low_open=True, doc="w_c: controller gains from (s + w_c)^n"
    )
    observer_bandwidth_rad_s: float = spec(
        201.4,
        "rad/s",
        low=0.0,
        low_open=True,
        doc="w_o: LESO poles at the image of (s + w_o)^(n+1)",
    )
    order: int = spec(
        1,
        "1",
        low=1,
        high=3,
        doc="n: order of the reduced eq. 5 model in the LESO (1: x' = K_v u "
        "+ f, 3: x''' = b u + f)",
    )
    model_assisted: bool = spec(
        False,
        doc="known alpha_i of the reduced eq. 5 model in LESO and law (false: model-free LADRC)",
    )
    discretisation: str = spec(
        "zoh",
        choices=("zoh", "euler"),
        doc="zoh: exact, poles exp(-w_o T); euler: forward Euler, poles 1 - w_o T",
    )
    current_estimator: bool = spec(
        True, doc="use y(k) in the estimate used at sample k (false: one-step predictor)"
    )
    input_gain_scale: float = spec(
        1.0, "1", low=0.0, low_open=True, doc="b0 = scale * the reduced model's b at p_l = 0"
    )
    command_limit: float = spec(
        1.0, "1", low=0.0, low_open=True, high=1.0, doc="|u| limit (normalised valve command)"
    )

    def validate(self) -> None:
        """Euler LESO poles 1 - w_o T must lie inside the unit circle (checked at build)."""


def reduced_model(plant: PlantParams, order: int) -> tuple[tuple[float, ...], float]:
    """Known coefficients (alpha_1..alpha_n) and input gain b0 of the order-n form of eq. 5.

    Eq. 5 is ``x''' = a1 x + a2 x' + a3 x'' + b u + d``. Dropping the derivatives above n
    (singular perturbation of the fast hydraulic mode)::

        n = 3:  x''' = a1 x + a2 x' + a3 x'' + b u
        n = 2:  x''  = -(a1 x + a2 x' + b u) / a3
        n = 1:  x'   = -(a1 x + b u) / a2            (b0 = -b / a2 = K_v, the valve's
                                                      piston speed per unit command)

    Parameters
    ----------
    plant : PlantParams
        Nominal plant; ``b = PlantParams.input_gain_m_per_s3`` (at p_l = 0).
    order : int
        1, 2 or 3.

    Returns
    -------
    alphas : tuple of float
        alpha_1..alpha_n (SI: 1/s^n ... 1/s).
    b0 : float
        Input gain in m/s^n per unit command.
    """
    a1, a2, a3 = plant.third_order_coefficients()
    b = plant.input_gain_m_per_s3
    if order == 3:
        return (a1, a2, a3), b
    if order == 2:
        return (-a1 / a3, -a2 / a3), -b / a3
    if order == 1:
        return (-a1 / a2,), -b / a2
    raise ParameterError("order", f"must be 1, 2 or 3, got {order}")


def bandwidth_gains(bandwidth_rad_s: float, order: int) -> np.ndarray:
    """(k_1..k_n): ``s^n + k_n s^(n-1) + … + k_1 = (s + w)^n`` (k_1 multiplies e)."""
    coeffs = np.poly(np.full(order, -bandwidth_rad_s))  # [1, k_n, ..., k_1]
    return np.ascontiguousarray(coeffs[1:][::-1], dtype=float)


class LadrcKernel(NamedTuple):
    """State and design of `LinearAdrc` for `ladrc_row`."""

    u: np.ndarray
    rejected_measurements: np.ndarray
    estimate: np.ndarray
    """(N, 4) the LESO state for order 3; (N, 0) otherwise (no jerk-level z4)."""
    td: TdKernel
    recoveries: np.ndarray
    z: np.ndarray
    y_prev: np.ndarray
    predicted: np.ndarray
    """(N, n+1) work row for the time update."""
    ad: np.ndarray
    bd: np.ndarray
    gain: np.ndarray
    feedback_gains: np.ndarray
    alphas: np.ndarray
    input_gain: float
    current: bool
    u_max: float
    period: float


@register_row(LadrcKernel)
@numba.njit(cache=True, inline="always")
def ladrc_row(c, i, y, x_d, applied, use_applied):
    """TD (eq. 7-8), LESO update and LADRC law for rig `i`. A non-finite y is rejected
    (prediction only); a non-finite state restarts the observer at the measurement with
    the valve at 0 (counted in `recoveries`).

    current: z(k|k) = zbar + L (y(k) - zbar_1), zbar = Ad z(k-1|k-1) + Bd u(k-1)
    predictor: z(k|k-1) = Ad z + Bd u(k-1) + L (y(k-1) - z_1)
    """
    valid_y = math.isfinite(y)
    if not valid_y:
        c.rejected_measurements[i] += 1
        y = 0.0
    td_row(c.td, i, x_d, c.period)
    ref = c.td.out[i]
    s = c.z[i]
    zbar = c.predicted[i]
    gain = c.gain
    m = s.shape[0]
    n = m - 1
    u_prev = c.u[i]
    eps = c.y_prev[i] - s[0]  # predictor: the innovation of the previous sample
    zoh_predict(c.ad, c.bd, s, u_prev, zbar)
    if c.current:
        eps = y - zbar[0] if valid_y else 0.0
    for r in range(m):
        s[r] = zbar[r] + gain[r] * eps
    if valid_y:
        c.y_prev[i] = y
    acc = ref[n] - s[n]  # r^(n) - z_(n+1)
    for j in range(n):
        acc += c.feedback_gains[j] * (ref[j] - s[j]) - c.alphas[j] * s[j]
    u = acc / c.input_gain
    ok = math.isfinite(u)
    for r in range(m):
        ok = ok and math.isfinite(s[r])
    if not ok:  # restart this rig's observer at the measurement, valve to 0
        c.recoveries[i] += 1
        for r in range(m):
            s[r] = 0.0
        s[0] = y if valid_y else c.y_prev[i]
        u = 0.0
    if u > c.u_max:
        u = c.u_max
    elif u < -c.u_max:
        u = -c.u_max
    c.u[i] = u


class LinearAdrc(KernelController):
    """TD (eq. 7-8) -> linear ESO of order n+1 -> LADRC law; bandwidth-parameterised.

    Same interface as the other controllers (`rollservo_controller.controllers`): once per
    period T, ``step(y, x_d)`` (`ladrc_row`) takes the measured position y (m) and the raw
    reference x_d (m) and returns the normalised valve command u in [-1, 1], shape (N,).

    Parameters
    ----------
    params : LadrcParams
        Bandwidths w_c, w_o and the structural options (see the module docstring).
    td : TdParams
        The reference TD (the same for every controller).
    plant : PlantParams
        Nominal plant: b0 and, with ``model_assisted``, the alpha_i (`reduced_model`).
    period_s : float
        Control period T, s.
    batch : int
        Number of rigs N.

    Attributes
    ----------
    ad, bd, gain : ndarray
        Discrete LESO model ((n+1)x(n+1), n+1) and observer gain (n+1,), physical units.
    feedback_gains : ndarray (n,)
        k_1..k_n of ``(s + w_c)^n``.
    input_gain : float
        b0 (m/s^n per unit command).
    known_model : tuple
        (a1, a2, a3, b0) that z4 of ``estimate`` is the residual of (order 3:
        ``z4 ~ x''' - a1 x - a2 x' - a3 x'' - b0 u``; a_i = 0 when model-free); order < 3
        has no z4 (``estimate`` is None) and ``known_model`` is all zeros.
    rejected_measurements, recoveries : ndarray (N,) of int
        Non-finite y (the observer then only predicts) and observer restarts after a
        non-finite state.
    """

    name = "ladrc"
    reference_lead_s = 0.0
    predicts = True

    def __init__(
        self,
        params: LadrcParams,
        td: TdParams,
        plant: PlantParams,
        period_s: float,
        batch: int = 1,
    ) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ParameterError("period_s", f"must be finite and > 0, got {period_s}")
        if batch < 1:
            raise ParameterError("batch", f"must be >= 1, got {batch}")
        self.params = params
        self.period_s = float(period_s)
        self.batch = int(batch)
        n = params.order
        alphas, b = reduced_model(plant, n)
        self.input_gain = b * params.input_gain_scale
        self.alphas = np.array(alphas if params.model_assisted else np.zeros(n), dtype=float)
        a = np.zeros((n + 1, n + 1))
        for i in range(n):
            a[i, i + 1] = 1.0
        a[n - 1, :n] = self.alphas
        bvec = np.zeros(n + 1)
        bvec[n - 1] = self.input_gain
        t = self.period_s
        if params.discretisation == "zoh":
            self.ad, self.bd = zoh_discretise(a, bvec, t)
            pole = math.exp(-params.observer_bandwidth_rad_s * t)
        else:
            self.ad, self.bd = np.eye(n + 1) + a * t, bvec * t
            pole = 1.0 - params.observer_bandwidth_rad_s * t
            if not -1.0 < pole < 1.0:
                raise ParameterError(
                    "observer_bandwidth_rad_s",
                    f"Euler LESO needs 0 < w_o T < 2, got {params.observer_bandwidth_rad_s * t:g}",
                )
        self.ad = np.ascontiguousarray(self.ad)
        self.bd = np.ascontiguousarray(self.bd)
        self.gain = self._observer_gain(pole)
        self.feedback_gains = bandwidth_gains(params.bandwidth_rad_s, n)
        if n == 3:
            self.known_model = (*(float(v) for v in self.alphas), float(self.input_gain))
        else:
            self.known_model = (0.0, 0.0, 0.0, 0.0)
        self.td = ThirdOrderTD(td, batch)
        self.reset()

    def _observer_gain(self, pole: float) -> np.ndarray:
        """Ackermann in time-scaled coordinates diag(1, T, .., T^n) (well conditioned)."""
        m = self.params.order + 1
        scale = self.period_s ** np.arange(m)
        ad_s = (self.ad * scale[:, None]) / scale[None, :]
        c = np.zeros(m)
        c[0] = 1.0
        lp = acker(ad_s, c, np.full(m, pole))
        if self.params.current_estimator:
            lp = np.linalg.solve(ad_s, lp)  # Lc = Ad^-1 Lp: eig(Ad - Lc C Ad) = poles
        return np.ascontiguousarray(lp / scale)

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        """Forget all state; rest at `position_m` with u = 0 and zero disturbance."""
        self.td.reset(position_m)
        self.z = np.zeros((self.batch, self.params.order + 1))
        self.z[:, 0] = position_m
        self.u = np.zeros(self.batch)
        self.rejected_measurements = np.zeros(self.batch, dtype=np.int64)
        self.recoveries = np.zeros(self.batch, dtype=np.int64)
        p = self.params
        self.kernel = LadrcKernel(
            self.u,
            self.rejected_measurements,
            self.z if p.order == 3 else np.zeros((self.batch, 0)),
            self.td.kernel,
            self.recoveries,
            self.z,
            self.z[:, 0].copy(),
            np.zeros_like(self.z),
            self.ad,
            self.bd,
            self.gain,
            self.feedback_gains,
            self.alphas,
            self.input_gain,
            p.current_estimator,
            p.command_limit,
            self.period_s,
        )

    @property
    def reference(self) -> np.ndarray:
        """(N, 4) TD output: x_d, x_d', x_d'', x_d''' (m, m/s, m/s^2, m/s^3)."""
        return self.td.output

    @property
    def observer_state(self) -> np.ndarray:
        """(N, n+1) LESO state: x, ..., x^(n-1) estimates and the (residual) disturbance."""
        return self.z

    @property
    def estimate(self) -> np.ndarray | None:
        """(N, 4) z1..z4 (m, m/s, m/s^2, m/s^3) for order 3, else None (no jerk-level z4)."""
        if self.params.order != 3:
            return None
        return self.z
