"""Tests of piezo_rt.control.smc: σ̂ (eq. 19), the surface helpers, and the laws (eqs. 20, 27)."""

import numpy as np
import pytest

from piezo_rt.control import observer as obs
from piezo_rt.control import smc


def _od(r, lam):
    od = np.zeros(obs.OD_SIZE)
    od[obs.OD_R] = r
    od[obs.OD_LAM:obs.OD_LAM + r - 1] = lam
    return od


@pytest.mark.parametrize("base", [0, 3])
def test_sliding_variable_r4_matches_eq19(base):
    rng = np.random.default_rng(1)
    lam = np.array([64.0, 48.0, 12.0])          # ascending: λ0, λ1, λ2
    od = _od(4, lam)
    for _ in range(50):
        st = rng.standard_normal(base + 8) * 100
        e = rng.standard_normal() * 10
        e1, e2, e3 = st[base + 1], st[base + 2], st[base + 3]
        expected = e3 + lam[2] * e2 + lam[1] * e1 + lam[0] * e
        got = smc.sliding_variable(od, st, base, e)
        assert got == pytest.approx(expected, rel=1e-13, abs=1e-10)


def test_sliding_variable_uses_measured_e_not_estimate():
    od = _od(4, [64.0, 48.0, 12.0])
    st = np.array([1000.0, 0.0, 0.0, 0.0])       # ê0 far from e: must not enter
    assert smc.sliding_variable(od, st, 0, 2.0) == pytest.approx(128.0)


def test_sliding_variable_ordering_is_ascending():
    # a swapped λ (descending storage) would give a different value
    st = np.array([0.0, 1.0, 0.0, 0.0])          # only ê'
    assert smc.sliding_variable(_od(4, [64.0, 48.0, 12.0]), st, 0, 0.0) == pytest.approx(48.0)
    st = np.array([0.0, 0.0, 1.0, 0.0])          # only ê''
    assert smc.sliding_variable(_od(4, [64.0, 48.0, 12.0]), st, 0, 0.0) == pytest.approx(12.0)


@pytest.mark.parametrize("r", [2, 3, 5])
def test_sliding_variable_other_r(r):
    rng = np.random.default_rng(r)
    lam = rng.uniform(1, 10, r - 1)
    st = rng.standard_normal(r)
    e = 0.7
    expected = st[r - 1] + lam[0] * e + sum(lam[k] * st[k] for k in range(1, r - 1))
    assert smc.sliding_variable(_od(r, lam), st, 0, e) == pytest.approx(expected, rel=1e-13)


def test_surface_coefficients_and_poles_round_trip():
    lam = smc.surface_coefficients([-4.0, -4.0, -4.0])
    np.testing.assert_allclose(lam, [64.0, 48.0, 12.0], rtol=1e-12)
    p = smc.surface_poles([64.0, 48.0, 12.0])
    np.testing.assert_allclose(np.sort(p.real), [-4, -4, -4], atol=1e-4)   # triple root: ~eps^(1/3)
    np.testing.assert_allclose(np.real(np.poly(p)), [1, 12, 48, 64], rtol=1e-10)
    rng = np.random.default_rng(3)
    poles = np.sort(-rng.uniform(0.5, 20, 4))
    np.testing.assert_allclose(np.sort(smc.surface_poles(smc.surface_coefficients(poles)).real), poles, rtol=1e-8)
    # complex pair
    lam = smc.surface_coefficients([-1 + 2j, -1 - 2j])
    np.testing.assert_allclose(lam, [5.0, 2.0])


def test_boundary_layer_law_bound_and_odd():
    rng = np.random.default_rng(4)
    for _ in range(300):
        sigma = rng.standard_normal() * 10 ** rng.uniform(-3, 6)
        rho1, rho2, eps = rng.uniform(0, 2), rng.uniform(0, 2), 10 ** rng.uniform(-3, 3)
        u = smc.boundary_layer_law(sigma, rho1, rho2, eps)
        assert abs(u) <= rho1 * abs(sigma) + rho2 + 1e-12 * (1 + abs(u))
        assert smc.boundary_layer_law(-sigma, rho1, rho2, eps) == -u
        # sign opposes σ
        assert u * sigma <= 0


def test_boundary_layer_tends_to_sgn_law():
    rho1, rho2 = 0.3, 0.7
    for sigma in (-5.0, -0.01, 0.01, 3.0):
        gaps = [abs(smc.boundary_layer_law(sigma, rho1, rho2, eps) - smc.sgn_law(sigma, rho1, rho2))
                for eps in (1e-1, 1e-4, 1e-8)]
        assert gaps[0] > gaps[1] > gaps[2]
        assert gaps[2] < 1e-5
    assert smc.boundary_layer_law(0.0, rho1, rho2, 1e-12) == 0.0


def test_boundary_layer_linear_inside_layer():
    rho1, rho2, eps = 0.2, 0.7, 10.0
    for sigma in (1e-4, -3e-3, 1e-2):
        u = smc.boundary_layer_law(sigma, rho1, rho2, eps)
        lin = -(rho1 + rho2 / eps) * sigma
        assert u == pytest.approx(lin, rel=2 * abs(sigma) / eps)
    # far outside the layer it is not linear: saturates at ρ2 (ρ1 = 0)
    assert smc.boundary_layer_law(1e6, 0.0, 0.7, 10.0) == pytest.approx(-0.7, rel=1e-4)


def test_sgn_law_values():
    assert smc.sgn_law(-2.0, 0.5, 0.7) == pytest.approx(1.0 + 0.7)
    assert smc.sgn_law(0.0, 0.5, 0.7) == 0.0
    assert smc.sgn_law(2.0, 0.5, 0.7) == pytest.approx(-1.0 - 0.7)
    assert smc.sgn_law(1e-300, 0.0, 0.7) == -0.7
    assert smc.sgn_law(-1e-300, 0.0, 0.7) == 0.7
