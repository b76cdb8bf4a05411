"""Model-assisted, exactly discretised ESO and a discrete-time NTSMC law for the 1 kHz loop.

Why this module exists
----------------------
At a 1 ms control period the loop's Nyquist frequency (3142 rad/s) sits on the 445 Hz
hydraulic resonance of the cylinder. The paper's model-free design (eq. 9 ESO, forward
Euler, total disturbance ``f`` estimated by z4; eq. 12 continuous-time NTSMC law) then has
to estimate the whole ``a2 x2`` term (about 7800 m/s^3 for a 1 mm, 1 rad/s sine) through a
sampled observer whose bandwidth is limited to a fraction of the resonance, and it does not
track (about 14 % best case, most settings unstable). Here the *known* part of eq. 5,

    x''' = a1 x1 + a2 x2 + a3 x3 + b0 u + d,                                   (eq. 5)

is put into the observer and into the control law, and both are designed in discrete time
on the exact zero-order-hold (ZOH) model, so the resonance is part of the design instead of
a disturbance:

* `ModelAssistedESO` -- fourth-order ESO (eq. 9 structure: z1..z3 = x, x', x''; z4 = the
  *residual* disturbance, i.e. everything of x''' that the a1..a3 / b0 model does not
  explain). ZOH discretisation of the extended model, gains by Ackermann pole placement
  at ``exp(-w_o T)``, optional fal shaping of the innovation (eq. 10), current-estimator
  form (the estimate used at sample k already contains y(k)), the command actually
  applied (after saturation) as input.
* `DiscreteNtsmcLaw` -- the eq. 11 surface on the estimated errors with regularised
  fractional powers, and an eq. 12-type law derived for the sampled system: the model
  terms and z4 are compensated through the one-step ZOH prediction, a discrete reaching
  law with a boundary layer replaces ``M sgn(s)``.
* `ModelAssistedNtsmcAdrc` -- TD (eq. 7-8, the project's convergent cascade TD) ->
  `ModelAssistedESO` -> `DiscreteNtsmcLaw`, on the same interface as the controllers of
  `rollservo_controller.controllers` (``reset``, ``step(y, x_d)``, ``reference``,
  ``estimate``, ``rejected_measurements``).

Servo-valve dynamics and sensor delay (``ModelEsoParams.valve_model``, default ``plant``:
the nominal plant's ``valve_natural_frequency_rad_s`` / ``valve_damping``; 0 = ideal valve,
which keeps the original fourth-order design bit for bit). With a second-order valve the
one-period law of the ideal design cancels the u -> s numerator of a relative-degree-5
plant, whose ZOH sampling zeros lie outside the unit circle: the loop limit-cycles
(linear spectral radius 1.13 on roll_eccentricity's plant). The valve-aware form adds the
valve states v1 = x_v / x_v,max, v2 = v1' (and optionally ``sensor_delay_samples`` delay
states) to the ZOH model, places *all* n - 1 u -> s zeros (`surface_coefficients`): the
hydraulic pair at the plant's own resonance (a 100 Hz valve cannot damp 445-490 Hz), a
pair at 2000 rad/s / 0.7; reaching gain ``valve_reaching_gain_1_s`` = 100 1/s and observer
``valve_bandwidth_rad_s`` = 1000 rad/s (measured best; 700 rad/s limit-cycles on strip
entry, 1500 rad/s loses the +/-30 % valve margin). `closed_loop_matrix` /
`spectral_radius` give the linear closed-loop check (true plant with its own valve,
b/b0 and sensor delay against the nominal controller).

Everything is pure numpy (no scipy): `expm` is scaling-and-squaring with a diagonal Pade
approximant, `acker` is Ackermann's formula in time-scaled coordinates. Per-sample work
runs in numba kernels over the batch dimension (N, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from rollservo_core.batch import as_batch
from rollservo_core.errors import ParameterError
from rollservo_core.params import spec
from rollservo_controller.eso import fal
from rollservo_controller.ntsmc import TerminalExponents
from rollservo_controller.td import TdParams, ThirdOrderTD
from rollservo_plant.params import PlantParams

# ----------------------------------------------------------------------------------------
# Linear-algebra helpers (numpy only)
# ----------------------------------------------------------------------------------------

_PADE_ORDER = 8


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a diagonal Pade approximant.

    Parameters
    ----------
    a : ndarray, shape (n, n)
        Real square matrix.

    Returns
    -------
    ndarray, shape (n, n)
        ``exp(a)``.

    Notes
    -----
    ``a`` is scaled by ``2**-s`` so that its 1-norm is at most 0.5, the (8, 8) Pade
    approximant ``D(a)^-1 N(a)`` is evaluated (truncation error far below double
    precision for that norm), and the result is squared ``s`` times. Eigen-decomposition
    is not used because the plant matrices can be nearly defective (repeated poles).
    """
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"expm needs a square matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("expm needs a finite matrix")
    n = a.shape[0]
    norm = np.linalg.norm(a, 1)
    s = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    x = a / 2.0**s
    q = _PADE_ORDER
    c = 1.0
    eye = np.eye(n)
    num = eye.copy()
    den = eye.copy()
    power = eye.copy()
    for k in range(1, q + 1):
        c = c * (q - k + 1) / (k * (2 * q - k + 1))
        power = power @ x
        num = num + c * power
        den = den + (-1.0) ** k * c * power
    e = np.linalg.solve(den, num)
    for _ in range(s):
        e = e @ e
    return e


def zoh_discretise(a: np.ndarray, b: np.ndarray, period_s: float) -> tuple[np.ndarray,
                                                                            np.ndarray]:
    """Exact zero-order-hold discretisation ``x(k+1) = Ad x(k) + Bd u(k)``.

    Uses ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]`` (Van Loan), so ``A`` need not
    be invertible (the extended model has a pure integrator).

    Parameters
    ----------
    a : ndarray, shape (n, n)
    b : ndarray, shape (n,) or (n, m)
    period_s : float
        Sampling period T, s.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    vec = b.ndim == 1
    b2 = b.reshape(a.shape[0], -1)
    n, m = b2.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b2
    e = expm(big * period_s)
    ad, bd = e[:n, :n], e[:n, n:]
    return ad, (bd[:, 0] if vec else bd)


def acker(a: np.ndarray, c: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Observer gain by Ackermann's formula: eig(A - L C) = `poles` (single output).

    ``L = phi(A) O^-1 e_n`` with ``O = [C; C A; ...; C A^(n-1)]`` and
    ``phi(z) = prod(z - p_i)``.

    Parameters
    ----------
    a : ndarray, shape (n, n)
    c : ndarray, shape (n,)
    poles : array_like, n values (complex ones in conjugate pairs)
    """
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float)
    n = a.shape[0]
    coeffs = np.real(np.poly(np.asarray(poles)))
    phi = np.zeros((n, n))
    for co in coeffs:  # Horner: phi = (((A + c1) A + c2) A + ...)
        phi = phi @ a + co * np.eye(n)
    obs = np.empty((n, n))
    row = c.copy()
    for i in range(n):
        obs[i] = row
        row = row @ a
    en = np.zeros(n)
    en[-1] = 1.0
    return phi @ np.linalg.solve(obs, en)


# ----------------------------------------------------------------------------------------
# Model-assisted ESO
# ----------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _fal_slope(e, alpha, delta):
    """d fal / d e (right-hand value at the knot): alpha |e|^(alpha-1), delta^(alpha-1)."""
    if abs(e) > delta:
        return alpha * abs(e) ** (alpha - 1.0)
    return delta ** (alpha - 1.0)


@numba.njit(cache=True)
def _observer_step(z, y_in, u_in, y_limit, u_limit, rejected_y, rejected_u, ad, bd, gain,
                   alpha, delta, current, y_prev, innov, meas):
    """One ZOH observer update for every rig; z (N, n) is updated in place.

    A non-finite y or |y| > y_limit is rejected (prediction only); a non-finite u counts as
    0; u is clipped to +/- u_limit. Rejections are counted per rig. y measures z[meas]
    (0: x1; with sensor-delay states the oldest delayed position).
    current: z(k|k) = zbar + L fal(y(k) - zbar_meas), zbar = Ad z(k-1|k-1) + Bd u(k-1).
    predictor: z(k|k-1) = Ad z + Bd u + L fal(y(k-1) - z_meas).
    """
    n = z.shape[0]
    m = z.shape[1]
    zbar = np.empty(m)
    u = np.empty(n)
    y = np.empty(n)
    valid_y = np.empty(n, dtype=np.bool_)
    for i in range(n):
        valid_y[i] = np.isfinite(y_in[i]) and abs(y_in[i]) <= y_limit
        y[i] = y_in[i] if valid_y[i] else 0.0
        if not valid_y[i]:
            rejected_y[i] += 1
        ui = u_in[i]
        if not np.isfinite(ui):
            rejected_u[i] += 1
            ui = 0.0
        u[i] = u_limit if ui > u_limit else (-u_limit if ui < -u_limit else ui)
    for i in range(n):
        s = z[i]
        if current:
            for r in range(m):
                acc = bd[r] * u[i]
                for col in range(m):
                    acc += ad[r, col] * s[col]
                zbar[r] = acc
            eps = y[i] - zbar[meas] if valid_y[i] else 0.0
        else:
            eps = y_prev[i] - s[meas]
            for r in range(m):
                acc = bd[r] * u[i]
                for col in range(m):
                    acc += ad[r, col] * s[col]
                zbar[r] = acc
        innov[i] = eps
        for r in range(m):
            if alpha[r] == 1.0:
                corr = eps
            else:  # normalised fal: equals eps for |eps| <= delta
                corr = fal(eps, alpha[r], delta) * delta ** (1.0 - alpha[r])
            s[r] = zbar[r] + gain[r] * corr
        if valid_y[i]:
            y_prev[i] = y[i]


@dataclass(frozen=True)
class ModelEsoParams:
    """Model-assisted fourth-order ESO, discretised exactly (ZOH) at the control period.

    The known model terms a1..a3 and b0 come from the nominal `PlantParams` handed to the
    observer (eq. 5); these fields only set the observer dynamics.
    """

    bandwidth_rad_s: float = spec(2000.0, "rad/s", low=0.0, low_open=True,
                                  doc="w_o: all four observer poles at exp(-w_o T)")
    current_estimator: bool = spec(True, doc="use y(k) in the estimate used at sample k "
                                             "(False: one-step predictor, y(k-1))")
    fal_alpha2: float = spec(1.0, "1", low=0.0, low_open=True, high=1.0,
                             doc="eq. 10 exponent on the z2 innovation (1: linear)")
    fal_alpha3: float = spec(1.0, "1", low=0.0, low_open=True, high=1.0,
                             doc="eq. 10 exponent on the z3 innovation (1: linear)")
    fal_alpha4: float = spec(1.0, "1", low=0.0, low_open=True, high=1.0,
                             doc="eq. 10 exponent on the z4 innovation (1: linear)")
    fal_delta_m: float = spec(1.0e-5, "m", low=0.0, low_open=True,
                              doc="linear zone of fal; normalised so the observer is "
                                  "the linear pole-placed one for |innovation| <= delta")
    measurement_limit_m: float = spec(1.0, "m", low=0.0, low_open=True,
                                      doc="|y| above this is treated as invalid")
    command_limit: float = spec(1.0, "1", low=0.0, low_open=True,
                                doc="the applied command is clipped to +/- this (the valve "
                                    "cannot apply more; keeps the estimate bounded)")
    valve_model: str = spec("plant", choices=("plant", "ideal", "explicit"),
                            doc="servo-valve dynamics in the observer/law model: plant = "
                                "the nominal PlantParams' valve_natural_frequency_rad_s / "
                                "valve_damping (0: ideal); ideal = x_v = u x_v,max; "
                                "explicit = the two keys below")
    valve_natural_frequency_rad_s: float = spec(0.0, "rad/s", low=0.0,
                                                doc="nominal valve w_v for valve_model "
                                                    "explicit (0: ideal valve)")
    valve_damping: float = spec(0.7, "1", low=0.0, low_open=True,
                                doc="nominal valve zeta for valve_model explicit")
    valve_bandwidth_rad_s: float = spec(1000.0, "rad/s", low=0.0,
                                        doc="w_o used instead of bandwidth_rad_s with a "
                                            "valve model (0: bandwidth_rad_s)")
    valve_error_poles: str = spec("bandwidth", choices=("valve", "bandwidth"),
                                  doc="estimation-error poles of the two valve states: at "
                                      "the nominal valve's own poles exp(T p_v), or at "
                                      "exp(-w_o T) with the others")
    sensor_delay_samples: int = spec(0, "1", low=0, high=10,
                                     doc="known transducer delay in periods: y(k) = "
                                         "x(k - D); adds D delay states (error poles at 0)")

    def validate(self) -> None:
        """All fields are range-checked by their specs."""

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

    ``L`` by Ackermann's formula (`acker`) so that the error dynamics ``Ad - Lp C`` (predictor)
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
        ZOH model (4x4, 4) and observer gain (4,) in physical units.
    innovation : ndarray (N,)
        Last innovation (m); 0 where the measurement was rejected.
    rejected_measurements, rejected_commands : ndarray (N,) of int
        Non-finite / out-of-range y (prediction only) and non-finite u (taken as 0).
    """

    def __init__(self, params: ModelEsoParams, plant: PlantParams, period_s: float,
                 batch: int = 1) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ParameterError("period_s", f"must be finite and > 0, got {period_s}")
        self.params = params
        self.plant = plant
        self.period_s = float(period_s)
        self.batch = int(batch)
        a1, a2, a3 = plant.third_order_coefficients()
        self.input_gain_m_s3 = plant.input_gain_m_per_s3
        wv, zv = params.valve(plant)
        self.layout = ObserverLayout((a1, a2, a3, self.input_gain_m_s3), wv, zv,
                                     int(params.sensor_delay_samples))
        a = np.array([[0.0, 1.0, 0.0, 0.0],
                      [0.0, 0.0, 1.0, 0.0],
                      [a1, a2, a3, 1.0],
                      [0.0, 0.0, 0.0, 0.0]])
        b = np.array([0.0, 0.0, self.input_gain_m_s3, 0.0])
        self.a_continuous, self.b_continuous = a, b
        if self.layout.size == 4:
            self.ad, self.bd = zoh_discretise(a, b, self.period_s)
        else:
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
        t = self.period_s
        lay = self.layout
        if lay.size == 4:
            scale = np.array([1.0, t, t * t, t**3])
            ad_s = (self.ad * scale[:, None]) / scale[None, :]
            pole = math.exp(-self.params.bandwidth_rad_s * t)
            c = np.array([1.0, 0.0, 0.0, 0.0])  # C is unchanged by the scaling
            lp_s = acker(ad_s, c, np.full(4, pole))
            if self.params.current_estimator:
                lp_s = np.linalg.solve(ad_s, lp_s)  # Lc = Ad^-1 Lp: eig(Ad - Lc C Ad) = poles
            return lp_s / scale
        scale = lay.scale(t)
        ad_s = (self.ad * scale[:, None]) / scale[None, :]
        n = lay.size
        c = np.zeros(n)
        c[lay.measured] = 1.0
        poles = self._design_poles()
        if not lay.delay:
            lp_s = acker(ad_s, c, poles)
            if self.params.current_estimator:
                lp_s = np.linalg.solve(ad_s, lp_s)
            return lp_s / scale
        # With delay states the oldest one, w_D = y, drives nothing (a zero column of Ad):
        # its error mode sits at 0 whatever L is. Design the other n - 1 on the reduced
        # model with the measurement y(k) = w_D(k) = C Ad z(k-1) (current form) or
        # y(k) = C z(k) (predictor), and set L_wD = 1 (w_D = y after the update).
        red = slice(0, n - 1)
        a_r = ad_s[red, red]
        if self.params.current_estimator:
            c_r = (c @ ad_s)[red]   # = the row of w_(D-1) (or x1 for D = 1)
            l_r = acker(a_r, c_r, poles)
            gain_s = np.append(l_r, 1.0)
        else:  # predictor: y(k) = w_D(k); w_D(k+1) = w_(D-1)(k) carries the information
            c_r = (c @ ad_s)[red]
            l_r = acker(a_r, c_r, poles)
            # z(k+1) = Ad z + L (y - C z): the correction of step k acts through Ad on
            # the next prediction; use Lp = Ad L so eig(Ad - Lp C) matches the design.
            gain_s = ad_s @ np.append(l_r, 1.0)
        return gain_s / scale

    def reset(self, position_m: np.ndarray | float = 0.0) -> None:
        """Estimates at rest at `position_m`, zero residual disturbance."""
        self.state = np.zeros((self.batch, self.layout.size))
        self.state[:, 0] = position_m
        if self.layout.delay:
            self.state[:, self.layout.size - self.layout.delay:] = \
                self.state[:, :1]
        self._y_prev = self.state[:, 0].copy()
        self.innovation = np.zeros(self.batch)
        self.rejected_measurements = np.zeros(self.batch, dtype=np.int64)
        self.rejected_commands = np.zeros(self.batch, dtype=np.int64)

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
        p = self.params
        _observer_step(self.state, as_batch(y, self.batch), as_batch(u_applied, self.batch),
                       p.measurement_limit_m, p.command_limit, self.rejected_measurements,
                       self.rejected_commands, self.ad, self.bd, self.gain, self._alpha,
                       p.fal_delta_m, p.current_estimator, self._y_prev, self.innovation,
                       self.layout.measured)
        return self.z

    def input_correction(self, steps: int) -> np.ndarray:
        """Change of the state now per unit change of the input used `steps` steps ago
        (1: the last step) — ``M^(steps-1) N`` of the linear observer
        ``z(k) = M z(k-1) + N u(k-1) + L y(k)``."""
        n = self.layout.size
        c = np.zeros(n)
        c[self.layout.measured] = 1.0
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
        c = np.zeros(self.layout.size)
        c[self.layout.measured] = 1.0
        if self.params.current_estimator:
            m = self.ad - np.outer(self.gain, c) @ self.ad
        else:
            m = self.ad - np.outer(self.gain, c)
        return np.linalg.eigvals(m)


# ----------------------------------------------------------------------------------------
# Discrete NTSMC law
# ----------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _law_step(z, ref, ad, bd, t, c1, c2, a1, a2, eps1, eps2, gain_k, gain_m, phi, u_max,
              compensate, out, phys, cv, model):
    """Discrete eq. 11-12 law for every rig; out[:, 0] = u (saturated), out[:, 1] = s.

    With `compensate` false the prediction ignores z4 (no disturbance compensation).
    `phys` lists the plant states of z the law acts on (x1..x3, and v1, v2 with a valve
    model); `cv` are the surface coefficients of the valve errors; `model` = a1..a3, b0
    of the nominal model (valve reference v1_r from the model inverse).
    """
    n = z.shape[0]
    m = z.shape[1]
    npx = phys.shape[0]
    zp = np.empty(npx)
    rp = np.empty(3)
    for i in range(n):
        zi = z[i]
        r = ref[i]
        e1 = zi[0] - r[0]
        e2 = zi[1] - r[1]
        e3 = zi[2] - r[2]
        s = e3 + c2 * fal(e2, a2, eps2) + c1 * fal(e1, a1, eps1)          # eq. 11
        g1 = c1 * _fal_slope(e1, a1, eps1)
        g2 = c2 * _fal_slope(e2, a2, eps2)
        # one-step ZOH prediction without control: known model terms (a1..a3) and z4
        for row in range(npx):
            acc = 0.0
            pr = phys[row]
            for col in range(m):
                if col == 3 and not compensate:
                    continue
                acc += ad[pr, col] * zi[col]
            zp[row] = acc
        # reference one period ahead from the TD's (v, v', v'', v''') (jerk held)
        rp[0] = r[0] + t * r[1] + 0.5 * t * t * r[2] + t * t * t / 6.0 * r[3]
        rp[1] = r[1] + t * r[2] + 0.5 * t * t * r[3]
        rp[2] = r[2] + t * r[3]
        de1 = (zp[0] - rp[0]) - e1
        de2 = (zp[1] - rp[1]) - e2
        de3 = (zp[2] - rp[2]) - e3
        free = g1 * de1 + g2 * de2 + de3                                    # ~ T s'_free
        den = g1 * bd[phys[0]] + g2 * bd[phys[1]] + bd[phys[2]]
        if npx == 5:
            # valve reference: the spool that makes the model produce the reference jerk
            # (v1_r = (r''' - a.r - z4) / b0), its rate taken as 0
            dist = zi[3] if compensate else 0.0
            v1r = (r[3] - model[0] * r[0] - model[1] * r[1] - model[2] * r[2] - dist) \
                / model[3]
            v1rp = (r[3] - model[0] * rp[0] - model[1] * rp[1] - model[2] * rp[2]
                    - dist) / model[3]
            e4 = zi[4] - v1r
            e5 = zi[5]
            s += cv[0] * e4 + cv[1] * e5
            free += cv[0] * ((zp[3] - v1rp) - e4) + cv[1] * (zp[4] - e5)
            den += cv[0] * bd[phys[3]] + cv[1] * bd[phys[4]]
        x = s / phi
        sat = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
        target = -t * gain_k * s - t * gain_m * sat                         # reaching law
        u = (target - free) / den
        if not math.isfinite(u):
            u = 0.0
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        out[i, 0] = u
        out[i, 1] = s


@dataclass(frozen=True)
class DiscreteNtsmcParams(TerminalExponents):
    """Eq. 11 surface and a discrete eq. 12-type law for the ZOH-sampled plant.

    The surface is ``s = e3 + c2 fal(e2, alpha2, eps2) + c1 fal(e1, alpha1, eps1)``
    (eq. 11 with the sig power regularised by a linear zone, the same function as eq. 10).
    Inside the linear zones ``s = e3 + c2d e2 + c1d e1`` where ``(c1d, c2d)`` place the
    discrete zeros of the u -> s transfer at ``exp(T r)``, ``r`` the roots of
    ``p^2 + 2 zeta w p + w^2`` (eq. 11's Hurwitz polynomial); the eq. 11 constants are
    ``c1 = c1d eps1^(1 - alpha1)``, ``c2 = c2d eps2^(1 - alpha2)``. Outside the linear
    zones the fractional powers lower the surface gain (softer for large errors, e.g.
    steps); the finite-time property of the unregularised eq. 11 near e = 0 is given up on
    purpose: its unbounded slope at e = 0 is a sampled-loop instability at 1 kHz.

    Why ``w`` ~ the hydraulic resonance (2800 rad/s) and ``zeta = 0.7``: on s = 0 the
    error follows the surface polynomial, so a slow surface (``w`` of a few hundred rad/s)
    forces the closed loop to *replace* the lightly damped 445 Hz pole pair, which needs
    cancelling most of ``a2 x2`` through the model; that loop had a gain margin of about
    +/-10 % in b (z-plane spectral radius > 1 for b/b0 = 0.8 or 1.2, and the loaded valve
    gain ``b(p_l)/b0`` is 0.76 or 1.19 depending on the sign of u at F_L = 2 MN). With
    the surface zeros at the resonance frequency, damped to 0.7, the law keeps the
    plant's own stiffness and only adds damping; the reaching pole ``1 - K T`` is then
    the position bandwidth (in the continuous limit, with ``s = x'' - a3 x' - a2 x``,
    ``s' = b u`` and ``s' = -K s`` is P control with bandwidth K, as ``-a2 / b = 1 / K_v``).
    Linear closed-loop analysis (true ZOH plant + observer + law) with these defaults:
    spectral radius <= 0.77 for b/b0 in [0.7, 1.3] and m, beta_e +/-30 %, loaded and
    unloaded; stable for b/b0 in [0.5, 1.8] (no load) and [0.5, 2] (loaded).
    """

    bandwidth_rad_s: float = spec(2800.0, "rad/s", low=0.0, low_open=True,
                                  doc="w: natural frequency of the surface polynomial "
                                      "(default ~ the no-load hydraulic resonance)")
    damping: float = spec(0.7, "1", low=0.0, low_open=True,
                          doc="zeta of p^2 + 2 zeta w p + w^2")
    linear_zone_m: float = spec(2.0e-5, "m", low=0.0, low_open=True,
                                doc="eps1: |e1| below which sig^alpha1 is linear; "
                                    "eps2 = w eps1")
    reaching_gain_1_s: float = spec(700.0, "1/s", low=0.0,
                                    doc="K in s(k+1) = (1 - K T) s(k) - M T sat(s/phi)")
    switching_gain_m_s3: float = spec(0.0, "m/s^3", low=0.0, doc="M of eq. 12")
    boundary_layer_m_s2: float = spec(0.05, "m/s^2", low=0.0, low_open=True,
                                      doc="phi of sat(s/phi), replaces sgn(s)")
    command_limit: float = spec(1.0, "1", low=0.0, low_open=True, high=1.0,
                                doc="|u| limit (normalised valve command)")
    compensate_disturbance: bool = spec(True, doc="use -z4 (eq. 12); false: the NTSMC "
                                                  "baseline without compensation")
    valve_surface: str = spec("plant", choices=("plant", "parameters"),
                              doc="with a valve model: the hydraulic pair of surface zeros "
                                  "at the nominal plant's own hydraulic poles (plant: the "
                                  "law leaves the resonance alone) or at bandwidth_rad_s / "
                                  "damping (parameters)")
    valve_reaching_gain_1_s: float = spec(100.0, "1/s", low=0.0,
                                          doc="K used instead of reaching_gain_1_s with a "
                                              "valve model")
    valve_zero_frequency_rad_s: float = spec(
        2000.0, "rad/s", low=0.0, doc="with a valve model: natural frequency of the two "
                                      "extra surface zeros (0: the nominal valve's w_v)")
    valve_zero_damping: float = spec(0.7, "1", low=0.0,
                                     doc="their damping (0: the nominal valve's zeta)")


def discrete_surface_coefficients(ad3: np.ndarray, bd3: np.ndarray,
                                  zeros: tuple[complex, complex]) -> tuple[float, float]:
    """(c1d, c2d) so that ``s = c1d e1 + c2d e2 + e3`` has its u -> s zeros at `zeros`.

    The numerator of ``c (zI - Ad)^-1 Bd`` is ``c adj(zI - Ad) Bd``; with Faddeev-LeVerrier
    ``adj(zI - A) = z^2 I + z (A + p1 I) + (A^2 + p1 A + p2 I)`` (``det(zI - A) = z^3 + p1 z^2
    + p2 z + p3``), so matching it to ``g (z - zero_1)(z - zero_2)`` is linear in
    (c1d, c2d, g). This is the discrete counterpart of choosing ``p^2 + c2 p + c1``
    Hurwitz in eq. 11: on s = 0 the sampled error decays like the zeros' powers.

    Parameters
    ----------
    ad3, bd3 : ndarray
        ZOH model of (x1, x2, x3) (3x3, 3).
    zeros : pair of complex
        Real pair or complex-conjugate pair inside the unit circle.
    """
    a = np.asarray(ad3, dtype=float)
    b = np.asarray(bd3, dtype=float)
    p = np.poly(a)  # [1, p1, p2, p3]
    m2 = b
    m1 = (a + p[1] * np.eye(3)) @ b
    m0 = (a @ a + p[1] * a + p[2] * np.eye(3)) @ b
    target = np.real(np.poly(np.asarray(zeros, dtype=complex)))
    # unknowns (c1d, c2d, g): sum_i c_i m_k[i] + m_k[2] = g target_k, k over z^2, z^1, z^0
    rows = [[mk[0], mk[1], -tk] for mk, tk in zip((m2, m1, m0), target)]
    rhs = [-mk[2] for mk in (m2, m1, m0)]
    sol = np.linalg.solve(np.array(rows), np.array(rhs))
    return float(sol[0]), float(sol[1])


def surface_coefficients(ad: np.ndarray, bd: np.ndarray, zeros, unit_index: int = 2,
                         scale: np.ndarray | None = None) -> np.ndarray:
    """c with ``c[unit_index] = 1`` so that ``s = c x`` has its u -> s zeros at `zeros`.

    n-state form of `discrete_surface_coefficients` (n - 1 zeros): the numerator
    ``c adj(zI - Ad) Bd`` by Faddeev-LeVerrier, ``adj(zI - A) = sum_j z^(n-1-j) M_j``,
    ``M_0 = I``, ``M_j = A M_(j-1) + p_j I``, matched to ``g prod(z - zero_i)``. With the
    sliding-mode law ``s(k+1) = lambda s(k)`` the closed loop then has the poles
    ``{lambda} + zeros`` (the equivalent control cancels the u -> s numerator), so on a
    plant of relative degree > 1 (valve dynamics) the law must not cancel the ZOH
    sampling zeros, which lie outside the unit circle: placing all n - 1 zeros is what
    makes the one-period law well posed. `scale` (state scaling) conditions the solve.
    """
    a = np.asarray(ad, dtype=float)
    b = np.asarray(bd, dtype=float)
    n = a.shape[0]
    sc = np.ones(n) if scale is None else np.asarray(scale, dtype=float)
    a = (a * sc[:, None]) / sc[None, :]
    b = b * sc
    p = np.poly(a)
    ms = []
    mj = np.eye(n)
    for j in range(n):
        ms.append(mj @ b)
        mj = a @ mj + p[j + 1] * np.eye(n)
    target = np.real(np.poly(np.asarray(zeros, dtype=complex)))
    free = [i for i in range(n) if i != unit_index]
    rows = [[mk[i] for i in free] + [-tk] for mk, tk in zip(ms, target)]
    rhs = [-mk[unit_index] for mk in ms]
    sol = np.linalg.solve(np.array(rows), np.array(rhs))
    c = np.empty(n)
    c[free] = sol[:-1]
    c[unit_index] = 1.0
    c = c * sc  # s = c_s (x sc) = (c_s sc) x ...
    return c / c[unit_index]


def hydraulic_zeros(coefficients: tuple[float, float, float],
                    period_s: float) -> tuple[complex, complex]:
    """exp(T p) for the complex pole pair of ``s^3 - a3 s^2 - a2 s - a1`` (eq. 5's own
    hydraulic resonance; a real pair if the model has no complex poles)."""
    a1, a2, a3 = coefficients
    roots = np.roots([1.0, -a3, -a2, -a1]).astype(complex)
    pair = roots[np.argsort(-np.abs(roots))[:2]]  # the two fast ones (not the ~0 pole)
    z = np.exp(pair * period_s)
    return complex(z[0]), complex(z[1])


def surface_zeros(bandwidth_rad_s: float, damping: float, period_s: float) -> tuple[complex,
                                                                                   complex]:
    """exp(T r) for the roots r of ``p^2 + 2 zeta w p + w^2`` (eq. 11's Hurwitz polynomial)."""
    roots = np.roots([1.0, 2.0 * damping * bandwidth_rad_s, bandwidth_rad_s**2])
    z = np.exp(roots.astype(complex) * period_s)
    return complex(z[0]), complex(z[1])


class DiscreteNtsmcLaw:
    """NTSMC (eq. 11-12) for the sampled plant, using the model-assisted ESO estimates.

    With errors ``e = z_(1..3) - r_(1..3)`` (estimated state minus TD reference), the
    surface of eq. 11 is evaluated with regularised powers and its gradient
    ``g = (c1 alpha1 |e1|^(alpha1-1), c2 alpha2 |e2|^(alpha2-1), 1)`` (eq. 12's
    ``c1 alpha1 e1^(alpha1-1)``, ``c2 alpha2 e2^(alpha2-1)`` terms; inside the linear zones
    the constant slopes). Eq. 12 sets ``s' = -M sgn(s)`` for ``x''' = f + b u``; its
    sampled counterpart here sets

        s(k+1) = (1 - K T) s(k) - M T sat(s(k) / phi)                  (reaching law)

    with ``s(k+1) - s(k) ~ g . (e(k+1) - e(k))`` and ``e(k+1)`` from the exact ZOH model:

        e(k+1) = Ad3 z_(1..3) + Ed z4 + Bd u - r(k+1)

    which gives

        u = [ target - g.(Ad3 z - z - (r(k+1) - r(k))) - g.Ed z4 ] / (g . Bd)

    The ``Ad3 z`` term is the sampled form of the model terms ``a1 x1 + a2 x2 + a3 x3``,
    ``-g.Ed z4 / g.Bd`` (about ``-z4 / b0``) is eq. 12's ``-z4`` compensation, and the
    reference prediction (TD jerk held over T) is the ``x_d'''`` feed-forward. Because the
    law inverts the ZOH model over one period, the 445 Hz resonance and the hold are
    accounted for exactly; the closed loop (nominal, linear zone) has the reaching pole
    ``1 - K T``, the two surface zeros and the four observer poles. ``sgn`` is replaced
    by a boundary layer (``M = 0`` by default: the ESO compensation makes the switching
    term unnecessary and it only adds chattering at 1 kHz).

    Parameters
    ----------
    params : DiscreteNtsmcParams
    ad, bd : ndarray
        ZOH model of the extended plant (4x4, 4), e.g. `ModelAssistedESO.ad` / ``.bd``.
    period_s : float
    batch : int
    """

    def __init__(self, params: DiscreteNtsmcParams, ad: np.ndarray, bd: np.ndarray,
                 period_s: float, batch: int = 1, *,
                 layout: ObserverLayout | None = None) -> None:
        if params.reaching_gain_1_s * period_s > 1.0:
            raise ParameterError("reaching_gain_1_s",
                                 f"K T must be <= 1 for the discrete reaching law, got "
                                 f"{params.reaching_gain_1_s * period_s:g}")
        self.params = params
        self.period_s = float(period_s)
        self.ad = np.ascontiguousarray(ad, dtype=float)
        self.bd = np.ascontiguousarray(bd, dtype=float)
        self.zeros = surface_zeros(params.bandwidth_rad_s, params.damping, period_s)
        self.layout = layout
        self.physical = np.array([0, 1, 2], dtype=np.int64)
        self.valve_coefficients = np.zeros(2)
        self.model = np.zeros(4)
        self.reaching_gain_1_s = params.reaching_gain_1_s
        if layout is not None and layout.valve:
            if params.valve_reaching_gain_1_s * period_s > 1.0:
                raise ParameterError("valve_reaching_gain_1_s",
                                     f"K T must be <= 1 for the discrete reaching law, got "
                                     f"{params.valve_reaching_gain_1_s * period_s:g}")
            self.reaching_gain_1_s = params.valve_reaching_gain_1_s
            if params.valve_surface == "plant":
                self.zeros = hydraulic_zeros(layout.coefficients[:3], period_s)
            wv = params.valve_zero_frequency_rad_s or layout.valve_natural_frequency_rad_s
            zv = params.valve_zero_damping or layout.valve_damping
            self.zeros = self.zeros + surface_zeros(wv, zv, period_s)
            self.physical = layout.physical
            ph = self.physical
            c = surface_coefficients(self.ad[np.ix_(ph, ph)], self.bd[ph], self.zeros,
                                     scale=layout.scale(period_s)[ph])
            self.c1d, self.c2d = float(c[0]), float(c[1])
            self.valve_coefficients = np.ascontiguousarray(c[3:5])
            self.model = np.array(layout.coefficients, dtype=float)
        else:
            self.c1d, self.c2d = discrete_surface_coefficients(self.ad[:3, :3], self.bd[:3],
                                                               self.zeros)
        self.eps1 = params.linear_zone_m
        self.eps2 = params.linear_zone_m * params.bandwidth_rad_s
        self.c1 = self.c1d * self.eps1 ** (1.0 - params.alpha1)
        self.c2 = self.c2d * self.eps2 ** (1.0 - params.alpha2)
        self._out = np.zeros((batch, 2))

    def __call__(self, z: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """(N, 2): saturated command u and surface value s, from z (N, 4) and ref (N, 4)."""
        p = self.params
        _law_step(z, ref, self.ad, self.bd,
                  self.period_s, self.c1, self.c2, p.alpha1, p.alpha2, self.eps1, self.eps2,
                  self.reaching_gain_1_s, p.switching_gain_m_s3, p.boundary_layer_m_s2,
                  p.command_limit, p.compensate_disturbance, self._out, self.physical,
                  self.valve_coefficients, self.model)
        return self._out


# ----------------------------------------------------------------------------------------
# Composite controller: TD -> model-assisted ESO -> discrete NTSMC
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelNtsmcAdrcConfig:
    """Parameters of `ModelAssistedNtsmcAdrc` (TD, observer, law).

    The TD is the project's convergent cascade TD (eq. 7-8) with the filter factor h set
    to the 1 ms control period (Han's usual h = T): its phase lag on a 1 rad/s sine is
    then about 1 ms (0.1 % of the amplitude) instead of 3 ms with h = 2 ms, and this lag,
    not the feedback loop, dominates the no-load sine error.
    """

    td: TdParams = field(default_factory=lambda: TdParams(filter_factor_s=1.0e-3))
    eso: ModelEsoParams = field(default_factory=ModelEsoParams)
    law: DiscreteNtsmcParams = field(default_factory=DiscreteNtsmcParams)


class ModelAssistedNtsmcAdrc:
    """TD (eq. 7-8) -> model-assisted ZOH ESO -> discrete NTSMC with -z4 (eq. 11-12).

    Same interface as the controllers in `rollservo_controller.controllers`: once per
    period T, ``step(y, x_d)`` takes the measured position y (m) and the raw reference x_d
    (m) and returns the normalised valve command in [-1, 1]. The observer is fed the
    command actually applied (the saturated one from the previous period).

    Parameters
    ----------
    config : ModelNtsmcAdrcConfig
    plant : PlantParams
        Nominal plant model used by observer and law (the true plant may differ).
    period_s : float
    batch : int
    """

    name = "ntsmc_adrc"

    def __init__(self, config: ModelNtsmcAdrcConfig, plant: PlantParams, period_s: float,
                 batch: int = 1, *, command_delay_periods: int | None = None) -> None:
        self.config = config
        self.period_s = float(period_s)
        self.batch = int(batch)
        self.command_delay_periods = command_delay_periods
        self.td = ThirdOrderTD(config.td, batch)
        self.eso = ModelAssistedESO(config.eso, plant, period_s, batch)
        self.law = DiscreteNtsmcLaw(config.law, self.eso.ad, self.eso.bd, period_s, batch,
                                    layout=self.eso.layout)
        a1, a2, a3 = plant.third_order_coefficients()
        self.known_model = (a1, a2, a3, self.eso.input_gain_m_s3)
        lag = command_delay_periods or 0
        self._correction = self.eso.input_correction(lag) if lag else None
        self.reset()

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        """Forget all state; rest at `position_m` with u = 0."""
        self.td.reset(position_m)
        self.eso.reset(position_m)
        self.u = np.zeros(self.batch)
        self.surface = np.zeros(self.batch)
        self.rejected_measurements = self.eso.rejected_measurements
        self._inputs = [np.zeros(self.batch) for _ in range(self.command_delay_periods or 0)]

    def step(self, y: np.ndarray | float, x_d: np.ndarray | float,
             applied: np.ndarray | float | None = None) -> np.ndarray:
        """One control period: measured `y` (m), raw reference `x_d` (m) -> u in [-1, 1].

        `applied`: the command the plant reports it applied over the period that just ended
        (the valve's measured spool command). With a command delay d it is the input the
        observer assumed d steps ago; if it differs (a late or missing command: the plant
        held an older one) the observer state is corrected by the difference, propagated
        through the steps since (exact for the linear observer, fal exponents 1).
        """
        ref = self.td.step(x_d, self.period_s)
        if self._inputs:
            if applied is not None:
                assumed = self._inputs[0]
                du = np.clip(as_batch(applied, self.batch), -1.0, 1.0) - assumed
                if np.any(du != 0.0) and np.all(np.isfinite(du)):
                    self.eso.state += np.outer(du, self._correction)
            self._inputs.pop(0)
            self._inputs.append(self.u.copy())
        self.eso.step(y, self.u)
        out = self.law(self.eso.state, ref)
        self.u = out[:, 0].copy()
        self.surface = out[:, 1]
        return self.u

    @property
    def reference(self) -> np.ndarray:
        """(N, 4) TD output: x_d, x_d', x_d'', x_d''' (m, m/s, m/s^2, m/s^3)."""
        return self.td.output

    @property
    def estimate(self) -> np.ndarray:
        """(N, 4) ESO estimate z1..z4 (m, m/s, m/s^2, residual m/s^3)."""
        return self.eso.z


# ----------------------------------------------------------------------------------------
# Linear closed-loop analysis (design check)
# ----------------------------------------------------------------------------------------


def law_gain(controller: ModelAssistedNtsmcAdrc) -> np.ndarray:
    """Linear-zone gain ``u = -F z`` of the law (returns ``-F``), probed on the kernel."""
    n = controller.eso.layout.size
    gain = np.zeros(n)
    ref = np.zeros((1, 4))
    law = DiscreteNtsmcLaw(controller.law.params, controller.law.ad, controller.law.bd,
                           controller.period_s, 1, layout=controller.law.layout)
    probe = 1.0e-12  # far inside every linear zone
    for j in range(n):
        z = np.zeros((1, n))
        z[0, j] = probe
        gain[j] = law(z, ref)[0, 0] / probe
    return gain


def closed_loop_matrix(controller: ModelAssistedNtsmcAdrc, plant: PlantParams, *,
                       delay_samples: int = 0, gain_factor: float = 1.0) -> np.ndarray:
    """Transition matrix of true ZOH plant + sensor delay + observer + law (linear zone).

    The true plant is eq. 5 of `plant` (its own a1..a3) with the valve gain
    ``gain_factor * b0`` (``b(p_l) / b0``: 0.76 / 1.19 for u > 0 / u < 0 at F_L = 2 MN)
    and, if ``plant.valve_natural_frequency_rad_s > 0``, its second-order valve; the
    sensor returns x1(k - delay_samples). Only the current-estimator form is handled.
    Its spectral radius < 1 is local stability of the sampled loop.
    """
    if not controller.eso.params.current_estimator:
        raise ValueError("closed_loop_matrix handles the current-estimator form only")
    t = controller.period_s
    a1, a2, a3 = plant.third_order_coefficients()
    b = plant.input_gain_m_per_s3 * gain_factor
    wv, zv = plant.valve_natural_frequency_rad_s, plant.valve_damping
    if wv > 0.0:
        ac = np.zeros((5, 5))
        bc = np.zeros(5)
        ac[2, 3] = b
        ac[3, 4] = 1.0
        ac[4, 3], ac[4, 4] = -wv * wv, -2.0 * zv * wv
        bc[4] = wv * wv
    else:
        ac = np.zeros((3, 3))
        bc = np.zeros(3)
        bc[2] = b
    ac[0, 1] = ac[1, 2] = 1.0
    ac[2, :3] = [a1, a2, a3]
    ap, bp = zoh_discretise(ac, bc, t)
    eso = controller.eso
    n = eso.layout.size
    npl, d = ap.shape[0], int(delay_samples)
    c = np.zeros(n)
    c[eso.layout.measured] = 1.0
    big = npl + d + n + 1  # plant, x1(k-1..k-d), z(k-1), u(k-1)
    iz = slice(npl + d, npl + d + n)
    y = np.zeros(big)
    y[npl + d - 1 if d else 0] = 1.0
    il = np.eye(n) - np.outer(eso.gain, c)
    zk = np.zeros((n, big))
    zk[:, iz] = il @ eso.ad
    zk[:, -1] = il @ eso.bd
    zk += np.outer(eso.gain, y)
    uk = law_gain(controller) @ zk
    m = np.zeros((big, big))
    m[:npl, :npl] = ap
    m[:npl] += np.outer(bp, uk)
    if d:
        m[npl, 0] = 1.0
        for j in range(1, d):
            m[npl + j, npl + j - 1] = 1.0
    m[iz] = zk
    m[-1] = uk
    return m


def spectral_radius(m: np.ndarray) -> float:
    """max |eig(m)|."""
    return float(np.max(np.abs(np.linalg.eigvals(m))))
