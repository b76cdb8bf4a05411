"""Linear closed-loop analysis of `ModelAssistedNtsmcAdrc` (design check): the
law's linear-zone gain, the transition matrix of true ZOH plant + sensor delay +
observer + law, and its spectral radius (< 1: the sampled loop is locally stable);
what white sensor noise costs in that loop (`noise_response`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rollservo_controller.discrete_ntsmc import DiscreteNtsmcLaw
from rollservo_controller.ntsmc_adrc import ModelAssistedNtsmcAdrc
from rollservo_core.discrete import zoh_discretise
from rollservo_plant.params import PlantParams


def law_gain(controller: ModelAssistedNtsmcAdrc) -> np.ndarray:
    """Linear-zone gain ``u = -F z`` of the law (returns ``-F``), probed on the kernel."""
    n = controller.eso.layout.size
    gain = np.zeros(n)
    ref = np.zeros((1, 4))
    law = DiscreteNtsmcLaw(
        controller.law.params,
        controller.law.ad,
        controller.law.bd,
        controller.period_s,
        1,
        layout=controller.law.layout,
    )
    probe = 1.0e-12  # far inside every linear zone
    for j in range(n):
        z = np.zeros((1, n))
        z[0, j] = probe
        gain[j] = law(z, ref)[0, 0] / probe
    return gain


def closed_loop_matrix(
    controller: ModelAssistedNtsmcAdrc,
    plant: PlantParams,
    *,
    delay_samples: int = 0,
    gain_factor: float = 1.0,
) -> np.ndarray:
    """Transition matrix of true ZOH plant + sensor delay + observer + law (linear zone).

    The true plant is eq. 5 of `plant` (its own a1..a3) with the valve gain
    ``gain_factor * b0`` (``b(p_l) / b0``: 0.76 / 1.19 for u > 0 / u < 0 at F_L = 2 MN)
    and, if ``plant.valve_natural_frequency_rad_s > 0``, its second-order valve; the
    sensor returns x1(k - delay_samples). Only the current-estimator form is handled.
    Its spectral radius < 1 is local stability of the sampled loop.
    """
    return _closed_loop(controller, plant, delay_samples, gain_factor)[0]


def _closed_loop(
    controller: ModelAssistedNtsmcAdrc, plant: PlantParams, delay_samples: int, gain_factor: float
) -> tuple[np.ndarray, np.ndarray]:
    """`closed_loop_matrix` M and the column g through which white measurement noise v
    enters, ``x(k+1) = M x(k) + g v(k)`` (v reaches z(k) through L, u(k) through the law
    and the plant through the held u(k))."""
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
    c = eso.layout.output_row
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
    noise_u = float(law_gain(controller) @ eso.gain)
    g = np.zeros(big)
    g[:npl] = bp * noise_u
    g[iz] = eso.gain
    g[-1] = noise_u
    return m, g


def spectral_radius(m: np.ndarray) -> float:
    """max ``|eig(m)|``."""
    return float(np.max(np.abs(np.linalg.eigvals(m))))


@dataclass(frozen=True)
class NoiseResponse:
    """What white sensor noise of standard deviation 1 m does to the linear closed loop
    (scale every figure by the sensor's sigma: the loop is linear)."""

    position_std: float
    """Standard deviation of the true position, m per m of noise."""
    command_std: float
    """Standard deviation of the valve command u, 1 per m of noise."""
    command_step_std: float
    """Standard deviation of u(k) - u(k-1), 1 per m of noise."""
    period_s: float

    @property
    def control_tv_per_s(self) -> float:
        """Expected control TV (sum of ``|du|`` per second) per m of noise; du is Gaussian,
        so E|du| = sqrt(2 / pi) std(du)."""
        return math.sqrt(2.0 / math.pi) * self.command_step_std / self.period_s


def noise_response(
    controller: ModelAssistedNtsmcAdrc,
    plant: PlantParams,
    *,
    delay_samples: int = 0,
    gain_factor: float = 1.0,
) -> NoiseResponse:
    """Steady-state response of the loop of `closed_loop_matrix` to white measurement
    noise: the valve activity and position jitter a sensor's noise costs with these
    observer and law gains, i.e. what noise level they can afford. Needs a stable loop."""
    m, g = _closed_loop(controller, plant, delay_samples, gain_factor)
    if spectral_radius(m) >= 1.0:
        raise ValueError("noise_response needs a stable loop (spectral radius >= 1)")
    cov = np.outer(g, g)
    power = m.copy()
    for _ in range(64):  # doubling: X = sum_j M^j g g' M'^j
        step = power @ cov @ power.T
        cov = cov + step
        power = power @ power
        if np.linalg.norm(step) <= 1e-15 * np.linalg.norm(cov):
            break
    big = m.shape[0]
    du = (m - np.eye(big))[-1]  # u(k) - u(k-1) = (M - I)[u row] x(k) + g_u v(k)
    step_var = du @ cov @ du + g[-1] ** 2
    return NoiseResponse(
        math.sqrt(cov[0, 0]), math.sqrt(cov[-1, -1]), math.sqrt(step_var), controller.period_s
    )
