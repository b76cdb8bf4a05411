import numpy as np
import pytest

from rollservo_controller.ntsmc import NtsmcLaw, NtsmcParams, reg_power, sig, switching


def test_sig_is_real_for_negative_errors():
    assert sig(-8.0, 1 / 3) == pytest.approx(-2.0)
    assert sig(0.0, 0.6) == 0.0


def test_reg_power_floors_the_base_for_negative_exponents():
    assert reg_power(0.0, -0.4, 1e-6) == pytest.approx(1e-6**-0.4)
    assert reg_power(-1e-3, -0.4, 1e-6) == pytest.approx(1e-3**-0.4)


def test_switching_uses_sgn_without_and_saturation_with_a_boundary_layer():
    assert switching(-3.0, 0.0) == -1.0
    assert switching(0.5, 1.0) == 0.5
    assert switching(5.0, 1.0) == 1.0


@pytest.mark.parametrize("p, q", [(5, 3), (7, 5), (9, 7), (11, 7)])
def test_exponents_follow_p_and_q(p, q):
    params = NtsmcParams(p=p, q=q)
    assert params.alpha1 == pytest.approx(q / (2 * p - q))
    assert params.alpha2 == pytest.approx(q / p)


@pytest.mark.parametrize("law", ["derived", "printed"])
@pytest.mark.parametrize("boundary_layer", [0.0, 0.05])
def test_law_never_returns_nan_or_inf(law, boundary_layer):
    rng = np.random.default_rng(7)
    n = 4000
    scales = 10.0 ** rng.uniform(-12, 0, size=(n, 3))
    errors = rng.choice([-1.0, 0.0, 1.0], size=(n, 3)) * scales
    errors[:50] = 0.0  # exact zeros, where e^(alpha - 1) is singular
    law_fn = NtsmcLaw(NtsmcParams(law=law, boundary_layer_m_s2=boundary_layer), 2e5, n)
    out = law_fn(
        errors[:, 0], errors[:, 1], errors[:, 2], rng.normal(size=n), rng.normal(size=n) * 1e4
    )
    assert np.isfinite(out).all()


def test_derived_law_reaches_the_surface_on_a_triple_integrator():
    # x''' = b u exactly, states known: s must decay (s' = -K s - M sat(s/phi))
    b = 2e5
    law = NtsmcLaw(NtsmcParams(), b)
    x = np.array([1e-4, 0.0, 0.0])
    dt = 1e-5
    for _ in range(20000):
        u, s = law(x[:1], x[1:2], x[2:3], np.zeros(1), np.zeros(1))[0]
        x = x + dt * np.array([x[1], x[2], b * u])
    assert abs(x[0]) < 1e-6
