"""Tests of piezo_rt.control.observer: the LTR design (eq. 17), the closed form, the
paper's numbers (docs/background.md#time-unit), the discretisation chosen by measurement, and the
per-sample kernel against a plain numpy state-space update."""

import dataclasses

import numpy as np
import pytest

from piezo_rt.control import observer as obs
from piezo_rt.errors import ObserverDesignError

PAPER = dict(r=4, delta=1.0, mu=1.0, xi=1e7)
TAU_S = 1e-3          # time unit: 1 ms (docs/background.md#time-unit)
FS_HZ = 20000.0       # loop rate of the configs

CASES = [
    (1, 1.0, 1.0, 1e7),
    (2, 0.5, 2.0, 1e3),
    (3, 0.0, 1.0, 10.0),
    (3, 2.0, 0.1, 1e5),
    (4, 1.0, 1.0, 1e7),
    (4, 0.3, 5.0, 123038.6),
    (5, 1.0, 1.0, 1e4),
    (6, 0.2, 1.0, 1e6),
]


# ----------------------------------------------------------------- design math
@pytest.mark.parametrize("r,delta,mu,xi", CASES)
def test_riccati_residual_is_zero(r, delta, mu, xi):
    Q = obs.riccati_q(r, delta, mu, xi)
    res = obs.riccati_residual(Q, r, delta, mu, xi)
    assert np.max(np.abs(res)) <= 1e-9 * xi
    # symmetric positive definite, stabilising: eig(A_r + δI - Q C^T C / μ) in the open left half plane
    assert np.allclose(Q, Q.T, rtol=1e-9, atol=0)
    assert np.all(np.linalg.eigvalsh(0.5 * (Q + Q.T)) > 0)
    A, _, C = obs.chain_matrices(r)
    shifted = A + delta * np.eye(r) - Q @ C.T @ C / mu
    assert np.all(np.linalg.eigvals(shifted).real < 0)


@pytest.mark.parametrize("r,delta,mu,xi", CASES)
def test_riccati_q_is_scipys_riccati_solution(r, delta, mu, xi):
    from scipy import linalg            # the reference: riccati_q itself solves it without scipy
    A, B, C = obs.chain_matrices(r)
    Ad = A + delta * np.eye(r)
    Q = linalg.solve_continuous_are(Ad.T, C.T, xi * (B @ B.T), np.array([[mu]]))
    np.testing.assert_allclose(obs.riccati_q(r, delta, mu, xi), Q, rtol=1e-9, atol=1e-12 * np.abs(Q).max())


def test_riccati_residual_detects_a_wrong_q():
    Q = obs.riccati_q(4, 1.0, 1.0, 1e7)
    res = obs.riccati_residual(Q * (1 + 1e-3), 4, 1.0, 1.0, 1e7)
    assert np.max(np.abs(res)) > 1e-6 * 1e7


@pytest.mark.parametrize("r", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("delta,mu,xi", [(1.0, 1.0, 1e7), (0.5, 2.0, 1e3), (0.0, 1.0, 10.0)])
def test_ltr_gain_equals_closed_form(r, delta, mu, xi):
    L = obs.ltr_gain(r, delta, mu, xi)
    Lc = obs.closed_form_gain(r, delta, mu, xi)
    assert L.shape == (r,)
    np.testing.assert_allclose(L, Lc, rtol=1e-8)


@pytest.mark.parametrize("r,delta,mu,xi", CASES)
def test_closed_form_poles_are_observer_eigenvalues(r, delta, mu, xi):
    L = obs.ltr_gain(r, delta, mu, xi)
    A, _, C = obs.chain_matrices(r)
    ev = np.sort_complex(np.linalg.eigvals(A - np.outer(L, C)))
    p = obs.closed_form_poles(r, delta, mu, xi)
    assert p.shape == (r,)
    scale = np.max(np.abs(p))
    np.testing.assert_allclose(np.sort_complex(p), ev, rtol=0, atol=1e-9 * scale)
    # every pole at least δ into the left half plane (the prescribed margin)
    assert np.all(p.real <= -delta + 1e-9 * scale)


def test_paper_numbers():
    L = obs.ltr_gain(**PAPER)
    np.testing.assert_allclose(L, [23.770, 258.742, 1556.234, 4482.540], rtol=0, atol=6e-4)
    p = np.sort_complex(obs.closed_form_poles(**PAPER))
    expected = np.sort_complex(np.array([-7.99 + 2.84j, -7.99 - 2.84j, -3.90 + 6.87j, -3.90 - 6.87j]))
    np.testing.assert_allclose(p, expected, rtol=0, atol=6e-3)
    d = obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=1 / FS_HZ)
    np.testing.assert_allclose(np.sort_complex(d.poles), expected, rtol=0, atol=6e-3)
    # |p| / (2π τ): about 1.3 kHz in milliseconds (docs/background.md#time-unit)
    assert 1.2e3 < d.poles_hz.max() < 1.45e3
    assert d.warnings == ()   # |pole|·T = 8.5 · 0.05 = 0.42 <= 0.5


def test_cross_check_python_control_lqe():
    control = pytest.importorskip("control")
    r, delta, mu, xi = 4, 1.0, 1.0, 1e7
    A, B, C = obs.chain_matrices(r)
    L, _, _ = control.lqe(A + delta * np.eye(r), B, C, xi, mu)
    np.testing.assert_allclose(np.ravel(L), obs.ltr_gain(r, delta, mu, xi), rtol=1e-6)


# ----------------------------------------------------------------- discretisation
def _run_sine(method, f_hz, duration_s, settle_s=0.02):
    """Feed e = sin(2π f t) sampled at FS_HZ; return estimates and analytic derivatives (τ units)."""
    d = obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=1 / FS_HZ, method=method)
    od = obs.pack(d, np.zeros(3))
    st = np.zeros(obs.ST_SIZE)
    n = int(round(duration_s * FS_HZ))
    t_tau = np.arange(n) / FS_HZ / TAU_S
    w = 2 * np.pi * f_hz * TAU_S          # rad/τ
    e = np.sin(w * t_tau)
    est = np.zeros((n, 4))
    for k in range(n):
        obs.observer_step(od, st, 0, e[k], 0.0)
        est[k] = st[obs.ST_EHAT:obs.ST_EHAT + 4]
    m = t_tau >= settle_s / TAU_S         # slowest pole -3.9/τ: e^-78 after 20 ms
    true = np.stack([w**k * np.sin(w * t_tau[m] + k * np.pi / 2) for k in range(4)], axis=1)
    return d, est[m], true, w, t_tau[m]


def _rel_rms(est, true):
    return np.sqrt(np.mean((est - true) ** 2, axis=0)) / np.sqrt(np.mean(true**2, axis=0))


@pytest.fixture(scope="module")
def sine_runs():
    runs = {}
    for method in ("bilinear", "zoh"):
        for f in (1.0, 50.0):
            runs[method, f] = _run_sine(method, f, 1.0 if f == 1.0 else 0.1)
    return runs


def test_default_method_is_bilinear():
    assert obs.DEFAULT_METHOD == "bilinear"


@pytest.mark.parametrize("f_hz", [1.0, 50.0])
def test_bilinear_keeps_second_derivative(sine_runs, f_hz):
    _, est, true, _, _ = sine_runs["bilinear", f_hz]
    rel = _rel_rms(est, true)
    assert rel[0] < 1e-4 and rel[1] < 1e-3
    assert rel[2] < 1e-2


def test_bilinear_third_derivative_at_1hz(sine_runs):
    _, est, true, _, _ = sine_runs["bilinear", 1.0]
    assert _rel_rms(est, true)[3] < 1e-2


def test_bilinear_third_derivative_at_50hz_is_the_continuous_observers_error(sine_runs):
    """At 50 Hz the e⃛ error (~0.11) is the continuous observer's own lag, not the
    discretisation: 1e-2 is out of reach for any method (measured, docs/background.md#discretisation).
    The sampled bilinear observer must reproduce the continuous observer's
    steady-state sinusoidal response (frequency response at jω) closely."""
    d, est, true, w, t = sine_runs["bilinear", 50.0]
    A, B, C, _ = obs.continuous_observer(d.L, 0.0, 4)
    H = C @ np.linalg.solve(1j * w * np.eye(4) - A, B[:, 0])    # Ê/e at jω
    cont = np.stack([np.abs(H[k]) * np.sin(w * t + np.angle(H[k])) for k in range(4)], axis=1)
    cont_err = np.abs(H / (1j * w) ** np.arange(4) - 1)
    assert 0.05 < cont_err[3] < 0.2          # the observer's own e⃛ error at 50 Hz
    rel = _rel_rms(est, true)
    assert rel[3] == pytest.approx(cont_err[3], rel=0.05)
    # discretisation error alone (sampled vs continuous observer): small
    disc = _rel_rms(est, cont)
    assert np.all(disc < 1e-2), disc


def test_zoh_is_much_worse_on_third_derivative(sine_runs):
    _, est_b, true_b, _, _ = sine_runs["bilinear", 1.0]
    _, est_z, true_z, _, _ = sine_runs["zoh", 1.0]
    rb, rz = _rel_rms(est_b, true_b), _rel_rms(est_z, true_z)
    assert rz[3] >= 100 * rb[3]
    assert rz[2] >= 100 * rb[2]


def test_euler_unstable_at_long_period_raises():
    # euler is stable only while T < 0.125 τ (docs/background.md#discretisation): 0.2 τ here
    with pytest.raises(ObserverDesignError, match="unstable"):
        obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=0.2 * TAU_S, method="euler")
    # the same period with bilinear is stable (A-stable) but warns: |pole|·T = 1.7 > 0.5
    d = obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=0.2 * TAU_S, method="bilinear")
    assert np.max(np.abs(d.discrete_poles)) < 1
    assert d.warnings and "long for the observer" in d.warnings[0]


def test_warning_threshold():
    fastest = np.max(np.abs(obs.closed_form_poles(4, 1.0, 1.0, 1e7)))
    T_ok = 0.45 / fastest * TAU_S
    T_warn = 0.55 / fastest * TAU_S
    assert obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=T_ok).warnings == ()
    assert len(obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=T_warn).warnings) == 1


def test_unknown_method_rejected():
    with pytest.raises(ValueError, match="method"):
        obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=1 / FS_HZ, method="tustin")


# ----------------------------------------------------------------- kernel vs numpy
def _random_design(r, rng):
    Ad = rng.standard_normal((r, r))
    Ad *= 0.9 / np.max(np.abs(np.linalg.eigvals(Ad)))   # stable, so 200 steps stay O(1)
    mats = dict(Ad=Ad, Bd=rng.standard_normal((r, 2)), Cd=rng.standard_normal((r, r)),
                Dd=rng.standard_normal((r, 2)))
    base = obs.design(r, 1.0, 1.0, 10.0, TAU_S, 1 / FS_HZ)
    return dataclasses.replace(base, **{k: np.ascontiguousarray(v) for k, v in mats.items()})


def _numpy_run(d, e, u):
    x = np.zeros(d.r)
    out = []
    for ek, uk in zip(e, u):
        inp = np.array([ek, uk])
        out.append(d.Cd @ x + d.Dd @ inp)
        x = d.Ad @ x + d.Bd @ inp
    return np.array(out), x


def _kernel_run(od, r, e, u, base):
    st = np.full(base + obs.ST_SIZE + 3, np.nan)   # NaN around the block: writes outside it would show
    st[base:base + obs.ST_SIZE] = 0.0
    out = []
    for ek, uk in zip(e, u):
        obs.observer_step(od, st, base, ek, uk)
        out.append(st[base + obs.ST_EHAT:base + obs.ST_EHAT + r].copy())
    return np.array(out), st


@pytest.mark.parametrize("r", [3, 4, 5])
def test_kernel_equals_numpy_state_space(r):
    rng = np.random.default_rng(100 + r)
    d = _random_design(r, rng)
    od = obs.pack(d, rng.standard_normal(r - 1))
    e, u = rng.standard_normal(200), rng.standard_normal(200)
    ref_out, ref_x = _numpy_run(d, e, u)
    base = 5
    out, st = _kernel_run(od, r, e, u, base)
    np.testing.assert_allclose(out, ref_out, rtol=0, atol=1e-12 * max(1.0, np.abs(ref_out).max()))
    np.testing.assert_allclose(st[base + obs.ST_X:base + obs.ST_X + r], ref_x, rtol=0, atol=1e-12)
    assert np.all(np.isnan(st[:base])) and np.all(np.isnan(st[base + obs.ST_SIZE:]))


def test_unrolled_r4_equals_generic_branch():
    """r = 4 takes the unrolled branch; the same system embedded in r = 5 (a fifth,
    decoupled state) takes the generic loops: the first four estimates must agree."""
    rng = np.random.default_rng(7)
    d4 = _random_design(4, rng)
    d5 = _random_design(5, rng)
    Z = np.zeros
    d5 = dataclasses.replace(
        d5,
        Ad=np.block([[d4.Ad, Z((4, 1))], [Z((1, 4)), 0.5 * np.ones((1, 1))]]),
        Bd=np.vstack([d4.Bd, [[1.0, -1.0]]]),
        Cd=np.block([[d4.Cd, Z((4, 1))], [Z((1, 4)), np.ones((1, 1))]]),
        Dd=np.vstack([d4.Dd, [[0.0, 0.0]]]))
    e, u = rng.standard_normal(300), rng.standard_normal(300)
    out4, _ = _kernel_run(obs.pack(d4, np.zeros(3)), 4, e, u, 0)
    out5, _ = _kernel_run(obs.pack(d5, np.zeros(4)), 5, e, u, 0)
    np.testing.assert_allclose(out4, out5[:, :4], rtol=0, atol=1e-12 * max(1.0, np.abs(out4).max()))


def test_pack_layout():
    d = obs.design(**PAPER, time_unit_s=TAU_S, sample_period_s=1 / FS_HZ)
    lam = [64.0, 48.0, 12.0]
    od = obs.pack(d, lam)
    assert od.shape == (obs.OD_SIZE,) and od[obs.OD_R] == 4
    np.testing.assert_array_equal(od[obs.OD_AD:obs.OD_AD + 16], d.Ad.ravel())
    np.testing.assert_array_equal(od[obs.OD_LAM:obs.OD_LAM + 3], lam)
    with pytest.raises(ValueError):
        obs.pack(dataclasses.replace(d, r=obs.MAX_R + 1), np.zeros(obs.MAX_R))
