"""Tests of piezo_rt.control.baselines: the PI baseline and the low-pass + backward-difference
differentiator (eq. 26), against scipy.signal and analytic answers."""

import math

import numpy as np
import pytest
from scipy import signal

from piezo_rt.control import baselines as bl

T = 1 / 20000.0
Q = 20 * math.pi   # eq. 26


# ----------------------------------------------------------------- PI
def test_pi_integrates_linearly():
    kp, ki, e = 0.01, 0.5, 3.0
    integ = 0.0
    for k in range(1, 101):
        u, integ = bl.pi_step(integ, e, kp, ki, T, -1e9, 1e9)
        assert integ == pytest.approx(k * ki * e * T, rel=1e-12)
        assert u == pytest.approx(-(kp * e + k * ki * e * T), rel=1e-12)


def test_pi_sign_convention():
    # e = y - y_r > 0 (too far): the command goes down
    u, _ = bl.pi_step(0.0, 1.0, 0.1, 0.0, T, -10, 10)
    assert u == pytest.approx(-0.1)


def test_pi_anti_windup_holds_when_saturated_in_direction_of_e():
    kp, ki = 0.0, 100.0
    # u above u_max with e < 0: integrating would push u further up: hold
    integ0 = -12.0                                 # u = 12 > 10
    u, integ = bl.pi_step(integ0, -1.0, kp, ki, T, -1.0, 10.0)
    assert integ == integ0 and u == pytest.approx(12.0)
    # below u_min with e > 0: hold
    u, integ = bl.pi_step(5.0, 1.0, kp, ki, T, -1.0, 10.0)
    assert integ == 5.0 and u == pytest.approx(-5.0)
    # saturated high but e > 0 (unwinding): integrates
    u, integ = bl.pi_step(integ0, 1.0, kp, ki, T, -1.0, 10.0)
    assert integ == pytest.approx(integ0 + ki * T)
    # a long run against the high limit: I stops growing
    integ = 0.0
    for _ in range(100000):
        u, integ = bl.pi_step(integ, -1.0, 0.0, ki, T, -1.0, 10.0)
    assert 10.0 - 1.0 * ki * T <= -integ <= 10.0 + ki * T


# ----------------------------------------------------------------- low-pass differentiator
def test_lowpass_design_dc_gain_and_poles():
    b, a = bl.lowpass_differentiator_design(Q, T, 3)
    assert a[0] == pytest.approx(1.0)
    # sum(a) = (1 - e^(-qT))^3 ≈ 3e-8 is a cancellation of O(1) terms: ~1e-8 relative is rounding
    assert np.sum(b) / np.sum(a) == pytest.approx(1.0, rel=1e-6)
    z = math.exp(-Q * T)
    np.testing.assert_allclose(a, np.poly([z, z, z]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.roots(a), [z, z, z], atol=1e-4)   # triple root: ~eps^(1/3)
    # ZOH: step-invariant -> discrete step response equals F's continuous step response at kT
    n = 400
    k = np.arange(n)
    y = signal.lfilter(b, a, np.ones(n))
    x = Q * k * T
    cont = 1 - np.exp(-x) * (1 + x + x**2 / 2)
    np.testing.assert_allclose(y, cont, atol=1e-9)


def _kernel_run(b, a, e, n_out=4):
    zi = np.zeros(len(a) - 1)
    prev = np.zeros(n_out)
    out = np.zeros(n_out)
    res = np.zeros((len(e), n_out))
    for k, ek in enumerate(e):
        bl.lowpass_difference_step(b, a, zi, prev, ek, T, out)
        res[k] = out
    return res


def test_lowpass_difference_step_matches_scipy():
    b, a = bl.lowpass_differentiator_design(Q, T, 3)
    f = 1.0
    n = 20000
    t = np.arange(n) * T
    e = 10 * np.sin(2 * np.pi * f * t) + 3.0
    got = _kernel_run(b, a, e)
    ref = [signal.lfilter(b, a, e)]
    for _ in range(3):
        ref.append(np.diff(ref[-1], prepend=0.0) / T)
    for k in range(4):
        scale = np.max(np.abs(ref[k]))
        # orders above 0 difference nearly equal numbers: rounding grows like 2^k eps / T^k
        tol = 1e-9 if k < 3 else 1e-6
        np.testing.assert_allclose(got[:, k], ref[k], rtol=0, atol=tol * scale)


def test_lowpass_difference_close_to_analytic_with_known_lag():
    b, a = bl.lowpass_differentiator_design(Q, T, 3)
    f = 1.0
    w = 2 * np.pi * f
    n = 40000
    t = np.arange(n) * T
    got = _kernel_run(b, a, np.sin(w * t))
    m = t >= 0.5                                  # transient of (q/(s+q))^3: e^-31
    F = (Q / (1j * w + Q)) ** 3                   # the filter's known gain and phase lag
    for k in range(4):
        # backward difference (1 - z^-1)/T ≈ jω e^(-jωT/2): half a sample of lag per order
        H = F * (1j * w) ** k * np.exp(-1j * w * T * k / 2)
        true = np.abs(H) * np.sin(w * t[m] + np.angle(H))
        err = np.sqrt(np.mean((got[m, k] - true) ** 2)) / (np.abs(H) / np.sqrt(2))
        assert err < 1e-3, (k, err)
    # the lag is real: against the unfiltered analytic derivative the error is not small
    raw = w**3 * np.sin(w * t[m] + 1.5 * np.pi)
    assert np.sqrt(np.mean((got[m, 3] - raw) ** 2)) / (w**3 / np.sqrt(2)) > 0.2
