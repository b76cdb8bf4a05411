"""Discrete-time NTSMC law for the ZOH-sampled plant (eq. 11-12): the surface on
the model-assisted ESO's estimated errors with regularised fractional powers, the
one-step ZOH prediction of the model terms and z4, a discrete reaching law with a
boundary layer; and the design of its surface zeros.

Design and reasons: `rollservo_controller.ntsmc_adrc`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from rollservo_controller.eso import fal
from rollservo_controller.model_eso import ObserverLayout
from rollservo_controller.ntsmc import TerminalExponents
from rollservo_core.errors import ParameterError
from rollservo_core.params import spec


@numba.njit(cache=True, inline="always")
def _fal_slope(e, alpha, delta):
    """d fal / d e (right-hand value at the knot): alpha |e|^(alpha-1), delta^(alpha-1)."""
    if abs(e) > delta:
        return alpha * abs(e) ** (alpha - 1.0)
    return delta ** (alpha - 1.0)


class LawKernel(NamedTuple):
    """The design `law_row` evaluates (`DiscreteNtsmcLaw`) and a per-rig work row."""

    ad: np.ndarray
    bd: np.ndarray
    period: float
    c1: float
    c2: float
    alpha1: float
    alpha2: float
    eps1: float
    eps2: float
    reaching_gain: float
    switching_gain: float
    boundary_layer: float
    u_max: float
    compensate: bool
    physical: np.ndarray
    """Rows of the observer state the law acts on (x1..x3, and v1, v2 with a valve)."""
    valve_coefficients: np.ndarray
    model: np.ndarray
    """a1..a3, b0 of the nominal model (valve reference from the model inverse)."""
    predicted: np.ndarray
    """(N, 5) work row: the one-step prediction without control."""


@numba.njit(cache=True, inline="always")
def law_row(law, i, zi, r):
    """Discrete eq. 11-12 law of rig `i` from its estimate `zi` and TD reference `r`;
    returns (u saturated, s).

    Without `compensate` the prediction ignores z4 (no disturbance compensation). With a
    valve model the valve errors enter the surface with `valve_coefficients`.
    """
    ad, bd, phys, t = law.ad, law.bd, law.physical, law.period
    c1, c2, a1, a2, eps1, eps2 = law.c1, law.c2, law.alpha1, law.alpha2, law.eps1, law.eps2
    m = zi.shape[0]
    npx = phys.shape[0]
    zp = law.predicted[i]
    e1 = zi[0] - r[0]
    e2 = zi[1] - r[1]
    e3 = zi[2] - r[2]
    s = e3 + c2 * fal(e2, a2, eps2) + c1 * fal(e1, a1, eps1)  # eq. 11
    g1 = c1 * _fal_slope(e1, a1, eps1)
    g2 = c2 * _fal_slope(e2, a2, eps2)
    # one-step ZOH prediction without control: known model terms (a1..a3) and z4
    for row in range(npx):
        acc = 0.0
        pr = phys[row]
        for col in range(m):
            if col == 3 and not law.compensate:
                continue
            acc += ad[pr, col] * zi[col]
        zp[row] = acc
    # reference one period ahead from the TD's (v, v', v'', v''') (jerk held)
    rp0 = r[0] + t * r[1] + 0.5 * t * t * r[2] + t * t * t / 6.0 * r[3]
    rp1 = r[1] + t * r[2] + 0.5 * t * t * r[3]
    rp2 = r[2] + t * r[3]
    de1 = (zp[0] - rp0) - e1
    de2 = (zp[1] - rp1) - e2
    de3 = (zp[2] - rp2) - e3
    free = g1 * de1 + g2 * de2 + de3  # ~ T s'_free
    den = g1 * bd[phys[0]] + g2 * bd[phys[1]] + bd[phys[2]]
    if npx == 5:
        # valve reference: the spool that makes the model produce the reference jerk
        # (v1_r = (r''' - a.r - z4) / b0), its rate taken as 0
        model, cv = law.model, law.valve_coefficients
        dist = zi[3] if law.compensate else 0.0
        v1r = (r[3] - model[0] * r[0] - model[1] * r[1] - model[2] * r[2] - dist) / model[3]
        v1rp = (r[3] - model[0] * rp0 - model[1] * rp1 - model[2] * rp2 - dist) / model[3]
        e4 = zi[4] - v1r
        e5 = zi[5]
        s += cv[0] * e4 + cv[1] * e5
        free += cv[0] * ((zp[3] - v1rp) - e4) + cv[1] * (zp[4] - e5)
        den += cv[0] * bd[phys[3]] + cv[1] * bd[phys[4]]
    x = s / law.boundary_layer
    sat = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
    target = -t * law.reaching_gain * s - t * law.switching_gain * sat  # reaching law
    u = (target - free) / den
    if not math.isfinite(u):
        u = 0.0
    if u > law.u_max:
        u = law.u_max
    elif u < -law.u_max:
        u = -law.u_max
    return u, s


@numba.njit(cache=True)
def _law_batch(law, z, ref, out):
    for i in range(z.shape[0]):
        out[i, 0], out[i, 1] = law_row(law, i, z[i], ref[i])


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

    bandwidth_rad_s: float = spec(
        3556.0,
        "rad/s",
        low=0.0,
        low_open=True,
        doc="w: natural frequency of the surface polynomial "
        "(default ~ the no-load hydraulic resonance)",
    )
    damping: float = spec(0.7, "1", low=0.0, low_open=True, doc="zeta of p^2 + 2 zeta w p + w^2")
    linear_zone_m: float = spec(
        2.0e-5,
        "m",
        low=0.0,
        low_open=True,
        doc="eps1: |e1| below which sig^alpha1 is linear; eps2 = w eps1",
    )
    reaching_gain_1_s: float = spec(
        96.96, "1/s", low=0.0, doc="K in s(k+1) = (1 - K T) s(k) - M T sat(s/phi)"
    )
    switching_gain_m_s3: float = spec(0.0, "m/s^3", low=0.0, doc="M of eq. 12")
    boundary_layer_m_s2: float = spec(
        0.05, "m/s^2", low=0.0, low_open=True, doc="phi of sat(s/phi), replaces sgn(s)"
    )
    command_limit: float = spec(
        1.0, "1", low=0.0, low_open=True, high=1.0, doc="|u| limit (normalised valve command)"
    )
    compensate_disturbance: bool = spec(
        True, doc="use -z4 (eq. 12); false: the NTSMC baseline without compensation"
    )
    valve_surface: str = spec(
        "plant",
        choices=("plant", "parameters"),
        doc="with a valve model: the hydraulic pair of surface zeros "
        "at the nominal plant's own hydraulic poles (plant: the "
        "law leaves the resonance alone) or at bandwidth_rad_s / "
        "damping (parameters)",
    )
    valve_reaching_gain_1_s: float = spec(
        100.0, "1/s", low=0.0, doc="K used instead of reaching_gain_1_s with a valve model"
    )
    valve_zero_frequency_rad_s: float = spec(
        2000.0,
        "rad/s",
        low=0.0,
        doc="with a valve model: natural frequency of the two "
        "extra surface zeros (0: the nominal valve's w_v)",
    )
    valve_zero_damping: float = spec(
        0.7, "1", low=0.0, doc="their damping (0: the nominal valve's zeta)"
    )


def discrete_surface_coefficients(
    ad3: np.ndarray, bd3: np.ndarray, zeros: tuple[complex, complex]
) -> tuple[float, float]:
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


def surface_coefficients(
    ad: np.ndarray, bd: np.ndarray, zeros, unit_index: int = 2, scale: np.ndarray | None = None
) -> np.ndarray:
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


def hydraulic_zeros(
    coefficients: tuple[float, float, float], period_s: float
) -> tuple[complex, complex]:
    """exp(T p) for the complex pole pair of ``s^3 - a3 s^2 - a2 s - a1`` (eq. 5's own
    hydraulic resonance; a real pair if the model has no complex poles)."""
    a1, a2, a3 = coefficients
    roots = np.roots([1.0, -a3, -a2, -a1]).astype(complex)
    pair = roots[np.argsort(-np.abs(roots))[:2]]  # the two fast ones (not the ~0 pole)
    z = np.exp(pair * period_s)
    return complex(z[0]), complex(z[1])


def surface_zeros(
    bandwidth_rad_s: float, damping: float, period_s: float
) -> tuple[complex, complex]:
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

    def __init__(
        self,
        params: DiscreteNtsmcParams,
        ad: np.ndarray,
        bd: np.ndarray,
        period_s: float,
        batch: int = 1,
        *,
        layout: ObserverLayout | None = None,
    ) -> None:
        if params.reaching_gain_1_s * period_s > 1.0:
            raise ParameterError(
                "reaching_gain_1_s",
                f"K T must be <= 1 for the discrete reaching law, got "
                f"{params.reaching_gain_1_s * period_s:g}",
            )
        self.params = params
        self.period_s = float(period_s)
        self.ad = np.ascontiguousarray(ad, dtype=float)
        self.bd = np.ascontiguousarray(bd, dtype=float)
        zeros = surface_zeros(params.bandwidth_rad_s, params.damping, period_s)
        # 2 zeros; 4 with the valve states (the pair of the valve added below)
        self.zeros: tuple[complex, ...] = zeros
        self.layout = layout
        self.physical = np.array([0, 1, 2], dtype=np.int64)
        self.valve_coefficients = np.zeros(2)
        self.model = np.zeros(4)
        self.reaching_gain_1_s = params.reaching_gain_1_s
        if layout is not None and layout.valve:
            if params.valve_reaching_gain_1_s * period_s > 1.0:
                raise ParameterError(
                    "valve_reaching_gain_1_s",
                    f"K T must be <= 1 for the discrete reaching law, got "
                    f"{params.valve_reaching_gain_1_s * period_s:g}",
                )
            self.reaching_gain_1_s = params.valve_reaching_gain_1_s
            if params.valve_surface == "plant":
                self.zeros = hydraulic_zeros(layout.coefficients[:3], period_s)
            wv = params.valve_zero_frequency_rad_s or layout.valve_natural_frequency_rad_s
            zv = params.valve_zero_damping or layout.valve_damping
            self.zeros = self.zeros + surface_zeros(wv, zv, period_s)
            self.physical = layout.physical
            ph = self.physical
            c = surface_coefficients(
                self.ad[np.ix_(ph, ph)], self.bd[ph], self.zeros, scale=layout.scale(period_s)[ph]
            )
            self.c1d, self.c2d = float(c[0]), float(c[1])
            self.valve_coefficients = np.ascontiguousarray(c[3:5])
            self.model = np.array(layout.coefficients, dtype=float)
        else:
            self.c1d, self.c2d = discrete_surface_coefficients(
                self.ad[:3, :3], self.bd[:3], zeros
            )  # = self.zeros here
        self.eps1 = params.linear_zone_m
        self.eps2 = params.linear_zone_m * params.bandwidth_rad_s
        self.c1 = self.c1d * self.eps1 ** (1.0 - params.alpha1)
        self.c2 = self.c2d * self.eps2 ** (1.0 - params.alpha2)
        self._out = np.zeros((batch, 2))
        self.kernel = LawKernel(
            self.ad,
            self.bd,
            self.period_s,
            self.c1,
            self.c2,
            params.alpha1,
            params.alpha2,
            self.eps1,
            self.eps2,
            self.reaching_gain_1_s,
            params.switching_gain_m_s3,
            params.boundary_layer_m_s2,
            params.command_limit,
            params.compensate_disturbance,
            self.physical,
            self.valve_coefficients,
            self.model,
            np.zeros((batch, 5)),
        )

    def __call__(self, z: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """(N, 2): saturated command u and surface value s, from z (N, 4) and ref (N, 4)."""
        _law_batch(self.kernel, z, ref, self._out)
        return self._out
