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
  explain). ZOH discretisation of the extended model; gains (default) the steady-state
  Kalman gain for the sensor's noise and a random-walk z4 (noise-aware: a noisier sensor
  gives a slower observer), or Ackermann pole placement at ``exp(-w_o T)``; optional fal
  shaping of the innovation (eq. 10), current-estimator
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

Where the parts live: the observer in `rollservo_controller.model_eso`, the law in
`rollservo_controller.discrete_ntsmc`, the linear closed-loop check in
`rollservo_controller.analysis`, `expm` / `zoh_discretise` / `acker` in
`rollservo_core.discrete`; this module puts them together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numba
import numpy as np

from rollservo_controller.discrete_ntsmc import (
    DiscreteNtsmcLaw,
    DiscreteNtsmcParams,
    LawKernel,
    law_row,
)
from rollservo_controller.kernels import KernelController, register_row
from rollservo_controller.model_eso import (
    ModelAssistedESO,
    ModelEsoParams,
    ObserverKernel,
    observer_row,
)
from rollservo_controller.td import TdKernel, TdParams, ThirdOrderTD, td_row
from rollservo_plant.params import PlantParams


class ModelNtsmcAdrcKernel(NamedTuple):
    """State and design of `ModelAssistedNtsmcAdrc` for `model_ntsmc_adrc_row`."""

    u: np.ndarray
    rejected_measurements: np.ndarray
    estimate: np.ndarray
    """(N, n) observer state; its first four columns are z1..z4."""
    td: TdKernel
    eso: ObserverKernel
    law: LawKernel
    surface: np.ndarray
    inputs: np.ndarray
    """(N, d) the commands of the last d periods, oldest first (d: the command delay)."""
    correction: np.ndarray
    """(n,) change of the observer state per unit change of the input d steps ago."""
    period: float


@register_row(ModelNtsmcAdrcKernel)
@numba.njit(cache=True, inline="always")
def model_ntsmc_adrc_row(c, i, y, x_d, applied, use_applied):
    """TD (eq. 7-8) -> model-assisted ESO -> discrete NTSMC (eq. 11-12) for rig `i`.

    With a command delay d the applied command (clipped to [-1, 1]) is the input the
    observer assumed d steps ago; if it differs, the observer state is corrected by the
    difference times `correction` (a non-finite difference is skipped).
    """
    td_row(c.td, i, x_d, c.period)
    inputs = c.inputs
    d = inputs.shape[1]
    if d:
        if use_applied:
            a = 1.0 if applied > 1.0 else (-1.0 if applied < -1.0 else applied)
            du = a - inputs[i, 0]
            if du != 0.0 and math.isfinite(du):
                state = c.eso.state[i]
                for j in range(state.shape[0]):
                    state[j] += du * c.correction[j]
        for j in range(d - 1):
            inputs[i, j] = inputs[i, j + 1]
        inputs[i, d - 1] = c.u[i]
    observer_row(c.eso, i, y, c.u[i])
    c.u[i], c.surface[i] = law_row(c.law, i, c.eso.state[i], c.td.out[i])


@dataclass(frozen=True)
class ModelNtsmcAdrcConfig:
    """Parameters of `ModelAssistedNtsmcAdrc` (TD, observer, law).

    The TD is the project's convergent cascade TD (eq. 7-8) with the filter factor h set
    to the 1 ms control period (Han's usual h = T): its phase lag on a 1 rad/s sine is
    then exactly one period (`ThirdOrderTD.lag_s`), which the controller's reference lead
    cancels (`ModelAssistedNtsmcAdrc`).
    """

    td: TdParams = field(default_factory=TdParams)
    eso: ModelEsoParams = field(default_factory=ModelEsoParams)
    law: DiscreteNtsmcParams = field(default_factory=DiscreteNtsmcParams)


class ModelAssistedNtsmcAdrc(KernelController):
    """TD (eq. 7-8) -> model-assisted ZOH ESO -> discrete NTSMC with -z4 (eq. 11-12).

    Same interface as the controllers in `rollservo_controller.controllers`: once per
    period T, ``step(y, x_d)`` takes the measured position y (m) and the raw reference x_d
    (m) and returns the normalised valve command in [-1, 1] (`model_ntsmc_adrc_row`). The
    observer is fed the command actually applied (the saturated one from the previous
    period); with a command delay d, ``step(y, x_d, applied)`` with the command the plant
    reports it applied (the valve's measured spool command) corrects the observer when
    that differs from the one it assumed d steps ago (a late or missing command: the plant
    held an older one), propagated through the steps since (exact for the linear
    observer, fal exponents 1).

    Where it aims: with the command delay d modelled as delay states, z(k) estimates the
    state at t_k + d T, and the law predicts it one period ahead; the reference must be
    x_d at those times, but the TD's output lags its input by the TD's own delay (one
    period at h = T). So the controller asks for x_d(t_k + d T + `reference_lead_s`)
    (`rollservo_sim.loop.ControllerLoop.aim`), with the lead the TD's measured lag. The
    baselines compare the TD output with y(k) = x(t_k): for them the delay d of the aim
    already cancels the TD's one-period lag, and their lead is 0.

    Parameters
    ----------
    config : ModelNtsmcAdrcConfig
    plant : PlantParams
        Nominal plant model used by observer and law (the true plant may differ).
    period_s : float
    batch : int
    command_delay_periods : int, optional
        The loop's command delay d (use the applied command, `step`).
    sensor_error_std_m : float
        The sensor's measurement error (noise and quantisation), m, for the Kalman design
        of the observer (`ModelEsoParams.measurement_noise_m` overrides it).
    """

    name = "ntsmc_adrc"
    predicts = True  # its ZOH model of plant, valve and delay predicts the next commands

    def __init__(
        self,
        config: ModelNtsmcAdrcConfig,
        plant: PlantParams,
        period_s: float,
        batch: int = 1,
        *,
        command_delay_periods: int | None = None,
        sensor_error_std_m: float = 0.0,
    ) -> None:
        self.config = config
        self.period_s = float(period_s)
        self.batch = int(batch)
        self.command_delay_periods = command_delay_periods
        self.td = ThirdOrderTD(config.td, batch)
        self.reference_lead_s = self.td.lag_s(self.period_s)
        self.eso = ModelAssistedESO(
            config.eso, plant, period_s, batch, sensor_error_std_m=sensor_error_std_m
        )
        self.law = DiscreteNtsmcLaw(
            config.law, self.eso.ad, self.eso.bd, period_s, batch, layout=self.eso.layout
        )
        a1, a2, a3 = plant.third_order_coefficients()
        self.known_model = (a1, a2, a3, self.eso.input_gain_m_s3)
        lag = command_delay_periods or 0
        self._correction = (
            self.eso.input_correction(lag) if lag else np.zeros(self.eso.layout.size)
        )
        self.reset()

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        """Forget all state; rest at `position_m` with u = 0."""
        self.td.reset(position_m)
        self.eso.reset(position_m)
        self.u = np.zeros(self.batch)
        self.surface = np.zeros(self.batch)
        self.rejected_measurements = self.eso.rejected_measurements
        self.kernel = ModelNtsmcAdrcKernel(
            self.u,
            self.rejected_measurements,
            self.eso.state,
            self.td.kernel,
            self.eso.kernel,
            self.law.kernel,
            self.surface,
            np.zeros((self.batch, self.command_delay_periods or 0)),
            self._correction,
            self.period_s,
        )

    @property
    def reference(self) -> np.ndarray:
        """(N, 4) TD output: x_d, x_d', x_d'', x_d''' (m, m/s, m/s^2, m/s^3)."""
        return self.td.output

    @property
    def estimate(self) -> np.ndarray:
        """(N, 4) ESO estimate z1..z4 (m, m/s, m/s^2, residual m/s^3)."""
        return self.eso.z
