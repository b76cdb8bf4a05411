"""Discrete-time helpers: matrix exponential, exact zero-order-hold (ZOH)
discretisation, Ackermann pole placement, steady-state Kalman gain.

Pure numpy: scipy is not a dependency of the project, so `expm` is scaling-and-
squaring with a diagonal Pade approximant (no eigen-decomposition: the plant
matrices can be nearly defective), `acker` is Ackermann's formula and
`steady_state_kalman` solves the filter Riccati equation by doubling. Used at
design time only (observer and law gains), never per sample.
"""

from __future__ import annotations

import math

import numpy as np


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


def zoh_discretise(a: np.ndarray, b: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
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


def steady_state_kalman(
    a: np.ndarray,
    c: np.ndarray,
    process_cov: np.ndarray,
    noise_var: float,
    *,
    tol: float = 1e-12,
    max_iter: int = 100,
) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman filter of ``x(k+1) = A x + w``, ``y = C x + v`` (single output).

    Returns ``(P, L)``: the a-priori error covariance, the stabilising solution of the
    filter Riccati equation

        P = A P A' - A P C' (C P C' + R)^-1 C P A' + Q,

    and the measurement-update gain ``L = P C' / (C P C' + R)`` (the current-estimator
    form ``x(k|k) = x(k|k-1) + L (y(k) - C x(k|k-1))``; the one-step predictor's gain is
    ``A L``). Solved by the structure-preserving doubling algorithm on the dual control
    problem (A', C'), which converges quadratically and needs A neither invertible (delay
    states) nor stable (integrators).

    Parameters
    ----------
    a : ndarray (n, n)
    c : ndarray (n,)
    process_cov : ndarray (n, n)
        Q, covariance of w per step (symmetric, positive semi-definite).
    noise_var : float
        R > 0, variance of v.
    """
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float)
    q = np.asarray(process_cov, dtype=float)
    if not (noise_var > 0.0 and math.isfinite(noise_var)):
        raise ValueError(f"noise variance must be finite and > 0, got {noise_var}")
    n = a.shape[0]
    eye = np.eye(n)
    ak, gk, hk = a.T.copy(), np.outer(c, c) / noise_var, q.copy()
    for _ in range(max_iter):
        w = eye + gk @ hk
        w_a = np.linalg.solve(w, ak)
        w_g = np.linalg.solve(w, gk)
        h_next = hk + ak.T @ hk @ w_a
        gk = gk + ak @ w_g @ ak.T
        ak = ak @ w_a
        done = np.linalg.norm(h_next - hk) <= tol * np.linalg.norm(h_next)
        hk = 0.5 * (h_next + h_next.T)
        if done:
            break
    else:
        raise ValueError(f"Riccati doubling did not converge in {max_iter} iterations")
    gain = hk @ c / (c @ hk @ c + noise_var)
    return hk, gain
