"""Model-assisted, exactly discretised fourth-order ESO (`ModelAssistedESO`) for the
1 kHz loop: z1..z3 = x, x', x'', z4 = the residual disturbance; ZOH model of eq. 5
(optionally with the servo valve and sensor-delay states, `ObserverLayout`), gains
from the sensor noise and a random-walk disturbance model (steady-state Kalman, default)
or by Ackermann pole placement, optional fal shaping of the innovation.

Why and how it is used with the discrete NTSMC law: `rollservo_controller.ntsmc_adrc`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from rollservo_controller.eso import fal
from rollservo_controller.kernels import zoh_predict
from rollservo_core.batch import as_batch
from rollservo_core.discrete import acker, steady_state_kalman, zoh_discretise
from rollservo_core.errors import ParameterError
from rollservo_core.params import spec
from rollservo_plant.params import PlantParams


class ObserverKernel(NamedTuple):
    """What one observer update reads and writes (`observer_row`): per-rig arrays of the
    batch (updated in place) and the design."""

    state: np.ndarray
    """(N, n) estimates: x1..x3, z4, then valve and delay states."""
    y_prev: np.ndarray
    innovation: np.ndarray
    rejected_measurements: np.ndarray
    rejected_commands: np.ndarray
    predicted: np.ndarray
    """(N, n) work row for the time update."""
    ad: np.ndarray
    bd: np.ndarray
    gain: np.ndarray
    alpha: np.ndarray
    delta: float
    current: bool
    y_limit: float
    u_limit: float
    measured: int


@numba.njit(cache=True, inline="always")
def observer_row(eso, i, y, u):
    """One ZOH observer update of rig `i` (eq. 9 structure, eq. 10 fal shaping) with the
    measurement `y` (m) and the command `u` applied over the period that just ended.

    A non-finite y or ``|y|`` > y_limit is rejected (prediction only); a non-finite u counts as
    0; u is clipped to +/- u_limit. Rejections are counted per rig. y measures
    state[measured] (0: x1; with sensor-delay states the oldest delayed position).
    current: z(k|k) = zbar + L fal(y(k) - zbar_meas), zbar = Ad z(k-1|k-1) + Bd u(k-1).
    predictor: z(k|k-1) = Ad z + Bd u + L fal(y(k-1) - z_meas).
    """
    s = eso.state[i]
    zbar = eso.predicted[i]
    m, meas = s.shape[0], eso.measured
    valid_y = np.isfinite(y) and abs(y) <= eso.y_limit
    if not valid_y:
        y = 0.0
        eso.rejected_measurements[i] += 1
    if not np.isfinite(u):
        eso.rejected_commands[i] += 1
        u = 0.0
    lim = eso.u_limit
    u = lim if u > lim else (-lim if u < -lim else u)
    eps = eso.y_prev[i] - s[meas]  # predictor: the innovation of the previous sample
    zoh_predict(eso.ad, eso.bd, s, u, zbar)
    if eso.current:
        eps = y - zbar[meas] if valid_y else 0.0
    eso.innovation[i] = eps
    for r in range(m):
        if eso.alpha[r] == 1.0:
            corr = eps
        else:  # normalised fal: equals eps for |eps| <= delta
            corr = fal(eps, eso.alpha[r], eso.delta) * eso.delta ** (1.0 - eso.alpha[r])
        s[r] = zbar[r] + eso.gain[r] * corr
    if valid_y:
        eso.y_prev[i] = y


@numba.njit(cache=True)
def _observer_batch(eso, y, u):
    for i in range(y.shape[0]):
        observer_row(eso, i, y[i], u[i])


@dataclass(frozen=True)
class ModelEsoParams:
    """Model-assisted fourth-order ESO, discretised exactly (ZOH) at the control period.

    The known model terms a1..a3 and b0 come from the nominal `PlantParams` handed to the
    observer (eq. 5); these fields only set the observer dynamics.
    """

    gain_design: str = spec(
        "kalman",
        choices=("kalman", "pole_placement"),
        doc="kalman: steady-state Kalman gain from the sensor noise "
        "and the disturbance rate (below); pole_placement: all "
        "error poles at exp(-w_o T) (bandwidth_rad_s)",
    )
    disturbance_rate_m_s4: float = spec(
        1.0e5,
        "m/s^4",
        low=0.0,
        low_open=True,
        doc="kalman: expected rate of change of the residual disturbance z4 (random "
        "walk: its change over one period has standard deviation rate * T)",
    )
    measurement_noise_m: float = spec(
        0.0,
        "m",
        low=0.0,
        doc="kalman: standard deviation of the position measurement "
        "error; 0 = the scenario sensor's (noise_std_m and "
        "quantisation_m / sqrt(12))",
    )
    min_measurement_noise_m: float = spec(
        1.0e-7,
        "m",
        low=0.0,
        low_open=True,
        doc="kalman: the design never assumes a sensor better than this (a real "
        "transducer's resolution; also keeps the gain finite for a noise-free "
        "simulated sensor)",
    )
    bandwidth_rad_s: float = spec(
        4000.0,
        "rad/s",
        low=0.0,
        low_open=True,
        doc="pole_placement: w_o, all four observer poles at exp(-w_o T)",
    )
    current_estimator: bool = spec(
        True, doc="use y(k) in the estimate used at sample k (False: one-step predictor, y(k-1))"
    )
    fal_alpha2: float = spec(
        1.0,
        "1",
        low=0.0,
        low_open=True,
        high=1.0,
        doc="eq. 10 exponent on the z2 innovation (1: linear)",
    )
    fal_alpha3: float = spec(
        1.0,
        "1",
        low=0.0,
        low_open=True,
        high=1.0,
        doc="eq. 10 exponent on the z3 innovation (1: linear)",
    )
    fal_alpha4: float = spec(
        1.0,
        "1",
        low=0.0,
        low_open=True,
        high=1.0,
        doc="eq. 10 exponent on the z4 innovation (1: linear)",
    )
    fal_delta_m: float = spec(
        1.0e-5,
        "m",
        low=0.0,
        low_open=True,
        doc="linear zone of fal; normalised so the observer is "
        "the linear pole-placed one for |innovation| <= delta",
    )
    measurement_limit_m: float = spec(
        1.0, "m", low=0.0, low_open=True, doc="|y| above this is treated as invalid"
    )
    command_limit: float = spec(
        1.0,
        "1",
        low=0.0,
        low_open=True,
        doc="the applied command is clipped to +/- this (the valve "
        "cannot apply more; keeps the estimate bounded)",
    )
    valve_model: str = spec(
        "plant",
        choices=("plant", "ideal", "explicit"),
        doc="servo-valve dynamics in the observer/law model: plant = "
        "the nominal PlantParams' valve_natural_frequency_rad_s / "
        "valve_damping (0: ideal); ideal = x_v = u x_v,max; "
        "explicit = the two keys below",
    )
    valve_natural_frequency_rad_s: float = spec(
        0.0, "rad/s", low=0.0, doc="nominal valve w_v for valve_model explicit (0: ideal valve)"
    )
    valve_damping: float = spec(
        0.7, "1", low=0.0, low_open=True, doc="nominal valve zeta for valve_model explicit"
    )
    valve_bandwidth_rad_s: float = spec(
        1000.0,
        "rad/s",
        low=0.0,
        doc="w_o used instead of bandwidth_rad_s with a valve model (0: bandwidth_rad_s)",
    )
    valve_error_poles: str = spec(
        "bandwidth",
        choices=("valve", "bandwidth"),
        doc="estimation-error poles of the two valve states: at "
        "the nominal valve's own poles exp(T p_v), or at "
        "exp(-w_o T) with the others",
    )
    sensor_delay_samples: int = spec(
        0,
        "1",
        low=0,
        high=10,
        doc="known transducer delay in periods: y(k) = "
        "x(k - D); adds D delay states (error poles at 0)",
    )

    def valve(self, plant: PlantParams) -> tuple[float, float]:
        """(w_v, zeta_v) of the valve model; w_v = 0 means an ideal valve."""
        if self.valve_model == "ideal":
            return 0.0, self.valve_damping
        if self.valve_model == "explicit":
            return self.valve_natural_frequency_rad_s, self.valve_damping
        return plant.valve_natural_frequency_rad_s, plant.valve_damping


@dataclass(frozen=True)
class ObserverLayout:
    """Where things are in the observer state of `ModelAssistedESO` (and the law's model).

    State order: ``x1, x2, x3, z4`` (always, so ``z[:, :4]`` is the eq. 9 estimate), then
    the valve states ``v1 = x_v / x_v,max, v2 = v1'`` (if `valve`), then the delayed
    positions ``w_j = x1(k - j)``, j = 1..`delay`.
    """

    coefficients: tuple[float, float, float, float]
    """a1, a2, a3, b0 of the nominal model."""
    valve_natural_frequency_rad_s: float = 0.0
    valve_damping: float = 0.7
    delay: int = 0

    @property
    def valve(self) -> bool:
        return self.valve_natural_frequency_rad_s > 0.0

    @property
    def size(self) -> int:
        return 4 + (2 if self.valve else 0) + self.delay

    @property
    def measured(self) -> int:
        """Index of the state the sensor measures."""
        return self.size - 1 if self.delay else 0

    @property
    def output_row(self) -> np.ndarray:
        """C: the row that picks the measured state out of the observer state."""
        c = np.zeros(self.size)
        c[self.measured] = 1.0
        return c

    @property
    def physical(self) -> np.ndarray:
        """Indices of the plant states the law acts on: x1..x3 (and v1, v2)."""
        return np.array([0, 1, 2, 4, 5] if self.valve else [0, 1, 2], dtype=np.int64)

    def scale(self, period_s: float) -> np.ndarray:
        """Time scaling that keeps Ackermann's observability matrix well conditioned."""
        t = period_s
        b0 = abs(self.coefficients[3]) or 1.0
        s = [1.0, t, t * t, t**3]
        if self.valve:
            s += [b0 * t**3, b0 * t**4]
        return np.array(s + [1.0] * self.delay)

    def zoh(self, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH model (Ad, Bd) of the extended (valve, delay) model at period T."""
        a1, a2, a3, b0 = self.coefficients
        nc = 6 if self.valve else 4
        a = np.zeros((nc, nc))
        b = np.zeros(nc)
        a[0, 1] = a[1, 2] = 1.0
        a[2, :4] = [a1, a2, a3, 1.0]
        if self.valve:
            wv, zv = self.valve_natural_frequency_rad_s, self.valve_damping
            a[2, 4] = b0
            a[4, 5] = 1.0
            a[5, 4], a[5, 5] = -wv * wv, -2.0 * zv * wv
            b[5] = wv * wv
        else:
            b[2] = b0
        adc, bdc = zoh_discretise(a, b, period_s)
        if not self.delay:
            return adc, bdc
        n = self.size
        ad = np.zeros((n, n))
        bd = np.zeros(n)
        ad[:nc, :nc] = adc
        bd[:nc] = bdc
        ad[nc, 0] = 1.0  # w1(k+1) = x1(k)
        for j in range(1, self.delay):
            ad[nc + j, nc + j - 1] = 1.0
        return ad, bd


class ModelAssistedESO:
    """Fourth-order ESO on the known third-order model, exact ZOH discretisation.

    Continuous extended model (eq. 5 with the disturbance as a fourth state, eq. 9's
    structure)::

        z1' = z2,  z2' = z3,  z3' = a1 z1 + a2 z2 + a3 z3 + z4 + b0 u,  z4' = 0

    so z4 estimates only the *residual* ``d + (a-model errors) + (b(p_l) - b0) u`` instead
    of the full total disturbance of the paper's model-free eq. 9. With ``(Ad, Bd)`` the ZOH
    model at period T (the valve command is held over the period, which is exactly what
    the plant does), the observer is

        current (default):  zbar = Ad z(k-1) + Bd u(k-1);  z(k) = zbar + L fal(y(k) - zbar_1)
        predictor:          z(k+1) = Ad z(k) + Bd u(k) + L fal(y(k) - z1(k))

    ``L`` (``gain_design: kalman``, default) is the steady-state Kalman gain of the same
    ZOH model (`steady_state_kalman`): z4 a random walk whose change per period has the
    standard deviation ``disturbance_rate_m_s4 * T``, the measurement error white with
    the sensor's standard deviation (`measurement_noise_m`); the observer then weighs the
    model against the sensor by what is known of both, and a noisier sensor gives a
    slower observer.

    With ``gain_design: pole_placement``, ``L`` by Ackermann's formula (`acker`) so that
    the error dynamics ``Ad - Lp C`` (predictor)
    or ``Ad - Lc C Ad`` (current; ``Lc = Ad^-1 Lp``) have all four poles at
    ``exp(-w_o T)`` -- the exact discrete image of the bandwidth parameterisation
    ``(s + w_o)^4`` instead of forward Euler's ``1 - w_o T``. Ackermann is evaluated in
    time-scaled coordinates ``diag(1, T, T^2, T^3) z`` to keep the observability matrix
    well conditioned. The current form removes the one-period measurement delay of the
    predictor, which matters here because the loop's phase margin at the resonance is
    small.

    The optional fal shaping (eq. 10) multiplies the innovation of z_r by
    ``fal(eps, alpha_r, delta) delta^(1 - alpha_r)``: identical to the linear observer for
    ``|eps| <= delta``, lower gain for large innovations (outliers, start-up).

    Parameters
    ----------
    params : ModelEsoParams
    plant : PlantParams
        Nominal plant; a1..a3 (`PlantParams.third_order_coefficients`) and
        ``b0 = PlantParams.input_gain_m_per_s3`` (jerk per unit command at p_l = 0).
    period_s : float
        Sampling / control period T, s.
    batch : int
        Number of rigs N.

    Attributes
    ----------
    z : ndarray (N, 4)
        Estimates of x (m), x' (m/s), x'' (m/s^2) and the residual disturbance (m/s^3).
    ad, bd, gain : ndarray
        ZOH model (n x n, n; `ObserverLayout.zoh`) and observer gain (n,) in physical
        units, n = ``layout.size`` (4 without valve and delay states).
    innovation : ndarray (N,)
        Last innovation (m); 0 where the measurement was rejected.
    rejected_measurements, rejected_commands : ndarray (N,) of int
        Non-finite / out-of-range y (prediction only) and non-finite u (taken as 0).
    """

    def __init__(
        self,
        params: ModelEsoParams,
        plant: PlantParams,
        period_s: float,
        batch: int = 1,
        *,
        sensor_error_std_m: float = 0.0,
    ) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ParameterError("period_s", f"must be finite and > 0, got {period_s}")
        self.params = params
        self.measurement_noise_m = max(
            params.measurement_noise_m or sensor_error_std_m, params.min_measurement_noise_m
        )
        self.plant = plant
        self.period_s = float(period_s)
        self.batch = int(batch)
        a1, a2, a3 = plant.third_order_coefficients()
        self.input_gain_m_s3 = plant.input_gain_m_per_s3
        wv, zv = params.valve(plant)
        self.layout = ObserverLayout(
            (a1, a2, a3, self.input_gain_m_s3), wv, zv, int(params.sensor_delay_samples)
        )
        self.ad, self.bd = self.layout.zoh(self.period_s)
        self.gain = self._gain()
        n = self.layout.size
        self._alpha = np.ones(n)
        self._alpha[1:4] = [params.fal_alpha2, params.fal_alpha3, params.fal_alpha4]
        self.reset()

    def _design_poles(self) -> np.ndarray:
        """Estimation-error poles of the states other than the measured delay state."""
        t = self.period_s
        lay = self.layout
        wo = self.params.bandwidth_rad_s
        if lay.valve and self.params.valve_bandwidth_rad_s > 0.0:
            wo = self.params.valve_bandwidth_rad_s
        poles = [math.exp(-wo * t)] * 4
        if lay.valve:
            if self.params.valve_error_poles == "valve":
                wv, zv = lay.valve_natural_frequency_rad_s, lay.valve_damping
                poles += list(np.exp(np.roots([1.0, 2.0 * zv * wv, wv * wv]) * t))
            else:
                poles += poles[:2]
        poles += [0.0] * max(lay.delay - 1, 0)
        return np.array(poles)

    def _gain(self) -> np.ndarray:
        """Observer gain in physical units, designed in time-scaled coordinates
        (`ObserverLayout.scale`; C is unchanged by the scaling)."""
        lay = self.layout
        scale = lay.scale(self.period_s)
        ad_s = (self.ad * scale[:, None]) / scale[None, :]
        c = lay.output_row
        if self.params.gain_design == "kalman":
            return self._kalman_gain(ad_s, c, scale) / scale
        n = lay.size
        poles = self._design_poles()
        if not lay.delay:
            lp_s = acker(ad_s, c, poles)
            if self.params.current_estimator:
                lp_s = np.linalg.solve(ad_s, lp_s)  # Lc = Ad^-1 Lp: eig(Ad - Lc C Ad) = poles
            return lp_s / scale
        # With delay states the oldest one, w_D = y, drives nothing (a zero column of Ad):
        # its error mode sits at 0 whatever L is. Design the other n - 1 on the reduced
        # model with the measurement y(k) = w_D(k) = C Ad z(k-1) (current form) or
        # y(k) = C z(k) (predictor), and set L_wD = 1 (w_D = y after the update).
        red = slice(0, n - 1)
        a_r = ad_s[red, red]
        if self.params.current_estimator:
            c_r = (c @ ad_s)[red]  # = the row of w_(D-1) (or x1 for D = 1)
            l_r = acker(a_r, c_r, poles)
            gain_s = np.append(l_r, 1.0)
        else:  # predictor: y(k) = w_D(k); w_D(k+1) = w_(D-1)(k) carries the information
            c_r = (c @ ad_s)[red]
            l_r = acker(a_r, c_r, poles)
            # z(k+1) = Ad z + L (y - C z): the correction of step k acts through Ad on
            # the next prediction; use Lp = Ad L so eig(Ad - Lp C) matches the design.
            gain_s = ad_s @ np.append(l_r, 1.0)
        return gain_s / scale

    def _kalman_gain(self, ad_s: np.ndarray, c: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """Steady-state Kalman gain (scaled coordinates) of the same ZOH model: z4 a random
        walk whose change per period has standard deviation ``disturbance_rate_m_s4 * T``,
        the measurement error white with standard deviation `measurement_noise_m`; the
        other states are driven by the model alone (valve and delay states included)."""
        n = self.layout.size
        q = np.zeros((n, n))
        q[3, 3] = (self.params.disturbance_rate_m_s4 * self.period_s * scale[3]) ** 2
        _, gain_s = steady_state_kalman(ad_s, c, q, self.measurement_noise_m**2)
        return gain_s if self.params.current_estimator else ad_s @ gain_s

    def reset(self, position_m: np.ndarray | float = 0.0) -> None:
        """Estimates at rest at `position_m`, zero residual disturbance."""
        self.state = np.zeros((self.batch, self.layout.size))
        self.state[:, 0] = position_m
        if self.layout.delay:
            self.state[:, self.layout.size - self.layout.delay :] = self.state[:, :1]
        self._y_prev = self.state[:, 0].copy()
        self.innovation = np.zeros(self.batch)
        self.rejected_measurements = np.zeros(self.batch, dtype=np.int64)
        self.rejected_commands = np.zeros(self.batch, dtype=np.int64)
        p = self.params
        self.kernel = ObserverKernel(
            self.state,
            self._y_prev,
            self.innovation,
            self.rejected_measurements,
            self.rejected_commands,
            np.zeros_like(self.state),
            self.ad,
            self.bd,
            self.gain,
            self._alpha,
            p.fal_delta_m,
            p.current_estimator,
            p.measurement_limit_m,
            p.command_limit,
            self.layout.measured,
        )

    def step(self, y: np.ndarray | float, u_applied: np.ndarray | float) -> np.ndarray:
        """Advance one period.

        Parameters
        ----------
        y : array_like (N,)
            Measured position at this sample, m.
        u_applied : array_like (N,)
            Command actually applied to the valve over the period that just ended (after
            saturation), normalised; clipped to ``command_limit``, non-finite -> 0.

        Returns
        -------
        ndarray (N, 4)
            ``z`` (a view; current form: estimate at this sample given y up to now;
            predictor form: estimate at this sample given y up to the previous one).
        """
        _observer_batch(self.kernel, as_batch(y, self.batch), as_batch(u_applied, self.batch))
        return self.z

    def input_correction(self, steps: int) -> np.ndarray:
        """Change of the state now per unit change of the input used `steps` steps ago
        (1: the last step) — ``M^(steps-1) N`` of the linear observer
        ``z(k) = M z(k-1) + N u(k-1) + L y(k)``."""
        n = self.layout.size
        c = self.layout.output_row
        if self.params.current_estimator:
            i_lc = np.eye(n) - np.outer(self.gain, c)
            m, vec = i_lc @ self.ad, i_lc @ self.bd
        else:
            m, vec = self.ad - np.outer(self.gain, c), self.bd.copy()
        for _ in range(steps - 1):
            vec = m @ vec
        return vec

    @property
    def z(self) -> np.ndarray:
        """(N, 4) view of x1, x2, x3, z4 (the valve and delay states are in `state`)."""
        return self.state[:, :4]

    def error_poles(self) -> np.ndarray:
        """Eigenvalues of the estimation-error dynamics (design check)."""
        c = self.layout.output_row
        if self.params.current_estimator:
            m = self.ad - np.outer(self.gain, c) @ self.ad
        else:
            m = self.ad - np.outer(self.gain, c)
        return np.linalg.eigvals(m)
