"""Tests of piezo_rt.control.controller, kernel by kernel: each law's output of control_step against its formula
written out here in NumPy (observer eq. 16 from the design's matrices, σ̂ eq. 19, laws eqs. 20/27, PI,
tracking_smc, open loop), the integral's anti-windup on SS_SAT_DIR, bumpless switches of gains and of laws,
the feedforward (linear, and with the inverse hysteresis), and the stall rebase with the resume blend."""

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.control import controller as ctl
from piezo_rt.control import safety
from piezo_rt.control import layout as L
from plain import PLAIN, bouc_wen_forward  # noqa: E402 (tests/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
BASE = PLAIN
T = BASE.period_s
#: a layer small enough for the boundary-layer law to be non-linear at these errors, and every gain non-zero
LAWCFG = {"controller.rho1": 2e-7, "controller.rho2": 0.5, "controller.eps": 3000.0, "controller.ki_v_per_nm_s": 0.02,
          "controller.pi.kp_v_per_nm": 4e-7, "controller.pi.ki_v_per_nm_s": 0.05}


def _cfg(law="boundary_layer", **over):
    return C.replace(BASE, **{"controller.law": law, **LAWCFG, **over})


@functools.lru_cache(maxsize=None)
def _design(cfg):
    """The observer design (a Riccati solution: tens of ms), once per config."""
    return ctl.design_observer(cfg)


def _setup(cfg):
    od = ctl.design_vector(cfg, _design(cfg))
    return ctl.loop_params(cfg), od, ctl.new_state(), safety.new_state(ctl.loop_params(cfg))


class Reference:
    """One sample of the controller written out from the formulas (no kernel code)."""

    def __init__(self, cfg):
        c = cfg.controller
        self.c, self.cfg = c, cfg
        self.d = _design(cfg)
        self.lam = np.asarray(c.lambdas[::-1], dtype=float)        # λ0, λ1, λ2
        self.x = np.zeros(self.d.r)
        self.integral = 0.0

    def step(self, ai_v, yr, yr_ahead, u_prev):
        c, d = self.c, self.d
        y = self.cfg.sensor.offset_nm + ai_v * self.cfg.sensor.nm_per_v
        e = y - yr
        if c.law == "open_loop":
            return y, e, yr, None
        inp = np.array([e, u_prev])
        ehat = d.Cd @ self.x + d.Dd @ inp                                     # eq. 16, Tustin
        self.x = d.Ad @ self.x + d.Bd @ inp
        sigma = ehat[3] + self.lam[2] * ehat[2] + self.lam[1] * ehat[1] + self.lam[0] * e   # eq. 19
        ff = yr_ahead / c.feedforward.gain_nm_per_v if c.feedforward.enabled else 0.0
        if c.law == "boundary_layer":                                         # eq. 27
            u = -c.rho1 * sigma - c.rho2 * sigma / (abs(sigma) + c.eps)
        elif c.law == "sgn":                                                  # eq. 20
            u = -c.rho1 * sigma - c.rho2 * np.sign(sigma)
        elif c.law == "pi":
            self.integral += c.pi.ki_v_per_nm_s * e * T
            u = ff - c.pi.kp_v_per_nm * e - self.integral
        else:                                                                 # tracking_smc
            self.integral += c.ki_v_per_nm_s * e * T
            u = ff - self.integral - c.rho1 * sigma - c.rho2 * sigma / (abs(sigma) + c.eps)
        return y, e, u, (sigma, ehat)


def _inputs(n, seed=0, noise_nm=3.0, f_err_hz=170.0):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    yr = 312.5 + 312.5 * np.sin(2 * np.pi * 50.0 * k * T + 1.5 * np.pi)
    ai = (yr + 80.0 * np.sin(2 * np.pi * f_err_hz * k * T) + rng.normal(0, noise_nm, n)) / 1e4
    return ai, yr


# ------------------------------------------------------------------------------------- each law, by hand
@pytest.mark.parametrize("law, over", [
    ("boundary_layer", {}), ("sgn", {}), ("pi", {}), ("tracking_smc", {}),
    ("pi", {"controller.feedforward.enabled": True}),
    ("tracking_smc", {"controller.feedforward.enabled": True, "controller.feedforward.gain_nm_per_v": 9500.0}),
    ("open_loop", {}),
])
def test_control_step_is_the_laws_formula(law, over):
    cfg = _cfg(law, **{"sensor.offset_nm": 25.0, **over})
    lp, od, cs, ss = _setup(cfg)
    ref = Reference(cfg)
    ai, yr = _inputs(400)
    u_prev = 0.0
    got, want, est, est_ref = [], [], [], []
    for k in range(ai.size):
        ahead = yr[min(k + 3, ai.size - 1)]
        got.append(ctl.control_step(lp, od, cs, ss, ai[k], yr[k], ahead, u_prev, 0))
        y_r, e_r, u_r, extra = ref.step(ai[k], yr[k], ahead, u_prev)
        want.append((y_r, e_r, u_r))
        if extra is not None:
            est.append([cs[L.CS_SIGMA], *cs[L.CS_EHAT:L.CS_EHAT + 4]])
            est_ref.append([extra[0], *extra[1]])
        u_prev = got[-1][2]
    got, want = np.array(got), np.array(want)
    np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=1e-13, atol=1e-9)       # y, e
    np.testing.assert_allclose(got[:, 2], want[:, 2], rtol=1e-9, atol=1e-13)         # u
    saw_outside_layer = False
    if est:
        est, est_ref = np.array(est), np.array(est_ref)
        np.testing.assert_allclose(est, est_ref, rtol=1e-9, atol=1e-6)               # σ̂, Ê
        saw_outside_layer = np.any(np.abs(est_ref[:, 0]) > cfg.controller.eps)
    u = got[-1, 2]
    if law in ("boundary_layer", "tracking_smc"):
        assert saw_outside_layer        # the non-linear part of eq. 27 was exercised
    if law == "open_loop":
        assert u == yr[-1] and cs[L.CS_U_PRE] == yr[-1]


def test_laws_values_at_chosen_sigma():
    """law_term against numbers computed by hand."""
    lp = ctl.loop_params(_cfg("boundary_layer", **{"controller.rho1": 0.001, "controller.rho2": 0.7,
                                                    "controller.eps": 10.0}))
    assert ctl.law_term(lp, 30.0, 0.0) == pytest.approx(-0.001 * 30 - 0.7 * 30 / 40)
    assert ctl.law_term(lp, -10.0, 5.0) == pytest.approx(0.01 + 0.35)
    lp[L.LP_LAW] = L.LAW_SGN
    assert ctl.law_term(lp, 30.0, 0.0) == pytest.approx(-0.03 - 0.7)
    assert ctl.law_term(lp, 0.0, 0.0) == 0.0
    lp[L.LP_LAW] = L.LAW_PI
    lp[L.LP_KP] = 2e-3
    assert ctl.law_term(lp, 30.0, -4.0) == pytest.approx(8e-3)


# ------------------------------------------------------------------------------------- integral, anti-windup
@pytest.mark.parametrize("law, ki_slot", [("tracking_smc", L.LP_KI_SMC), ("pi", L.LP_KI)])
@pytest.mark.parametrize("sat_dir, e, moves", [
    (0.0, 10.0, True), (0.0, -10.0, True),
    (1.0, -10.0, False),     # held from above; e < 0 raises the command (-dI > 0): further into the limit
    (1.0, 10.0, True),       # ... e > 0 lowers it: out of the limit
    (-1.0, 10.0, False),     # held from below; e > 0 lowers the command
    (-1.0, -10.0, True),
])
def test_integral_anti_windup_on_sat_dir(law, ki_slot, sat_dir, e, moves):
    lp, _, cs, ss = _setup(_cfg(law))
    cs[L.CS_INT_V] = 0.3
    ss[L.SS_SAT_DIR] = sat_dir
    ctl.integrate(lp, cs, ss, e)
    expected = 0.3 + (lp[ki_slot] * e * T if moves else 0.0)
    assert cs[L.CS_INT_V] == pytest.approx(expected, rel=1e-15)


@pytest.mark.parametrize("law", ["boundary_layer", "sgn"])
def test_laws_without_integral_do_not_integrate(law):
    lp, _, cs, ss = _setup(_cfg(law))
    for _ in range(10):
        ctl.integrate(lp, cs, ss, 100.0)
    assert cs[L.CS_INT_V] == 0.0


def test_anti_windup_holds_the_integral_while_the_clamp_holds_the_command():
    """A stuck sensor far below the reference: the command runs into u_max; the integral stops there."""
    def run(anti_windup):
        cfg = _cfg("tracking_smc", **{"safety.u_max_v": 2.0})
        lp, od, cs, ss = _setup(cfg)
        u_prev, ints, outs = 0.0, [], []
        for _ in range(4000):
            _, _, u = ctl.control_step(lp, od, cs, ss, 0.0, 5000.0, 5000.0, u_prev, 0)
            u_prev = safety.limit_output(lp, ss, u, u_prev)
            if not anti_windup:
                ss[L.SS_SAT_DIR] = 0.0
            ints.append(cs[L.CS_INT_V])
            outs.append(u_prev)
        return np.array(ints), np.array(outs)

    ints, outs = run(True)
    held = np.flatnonzero(outs >= 2.0)
    assert held.size > 1000 and held[0] < 2000
    assert np.all(np.diff(ints[held[0] + 1:]) == 0.0)          # frozen from the first clamped sample on
    free, _ = run(False)
    assert free[-1] < 2 * ints[-1]                              # without it the integral keeps winding (I < 0)
    assert free[-1] - free[held[0]] == pytest.approx(-0.02 * 5000.0 * T * (4000 - 1 - held[0]), rel=1e-6)


# ------------------------------------------------------------------------------------- bumpless switches
def _warm(cfg, n=400):
    lp, od, cs, ss = _setup(cfg)
    ai, yr = _inputs(n + 3000, seed=4, noise_nm=0.0, f_err_hz=5.0)    # smooth: the law moves little in a sample
    u_prev, outs = 0.0, []
    for k in range(n):
        _, _, u = ctl.control_step(lp, od, cs, ss, ai[k], yr[k], yr[k], u_prev, 0)
        outs.append(u)
        u_prev = u
    return lp, od, cs, ss, ai, yr, outs


def _run_on(lp, od, cs, ss, ai, yr, k0, m, u_prev_seq):
    return np.array([ctl.control_step(lp, od, cs, ss, ai[k], yr[k], yr[k], u_prev_seq[k - k0], 0)[2]
                     for k in range(k0, k0 + m)])


def _command_by_hand(law, c, sigma, e, integral):
    if law == "boundary_layer":
        return -c["rho1"] * sigma - c["rho2"] * sigma / (abs(sigma) + c["eps"])
    if law == "pi":
        return -c["kp"] * e - integral
    return -integral - c["rho1"] * sigma - c["rho2"] * sigma / (abs(sigma) + c["eps"])


def _gains(cfg):
    c = cfg.controller
    return {"rho1": c.rho1, "rho2": c.rho2, "eps": c.eps, "kp": c.pi.kp_v_per_nm}


SWITCHES = [
    # (law before, law after, changes): a gain change within a law, and changes of law
    ("boundary_layer", "boundary_layer", {"controller.rho2": 1.0, "controller.eps": 1500.0}),
    ("pi", "pi", {"controller.pi.kp_v_per_nm": 4e-5}),
    ("tracking_smc", "tracking_smc", {"controller.rho2": 1.5}),
    ("boundary_layer", "pi", {}),
    ("pi", "boundary_layer", {}),
    ("tracking_smc", "boundary_layer", {}),
    ("boundary_layer", "tracking_smc", {"controller.rho2": 0.8}),
]


@pytest.mark.parametrize("law0, law1, changes", SWITCHES)
def test_bumpless_switch_keeps_the_command_and_absorbs_or_fades(law0, law1, changes):
    cfg0, cfg1 = _cfg(law0), _cfg(law1, **changes)
    lp, od, cs, ss, ai, yr, outs = _warm(cfg0)
    k0 = len(outs)
    sigma, e, i_before, bump_before = cs[L.CS_SIGMA], cs[L.CS_E_LAST], cs[L.CS_INT_V], cs[L.CS_BUMP_V]
    # twin: the new parameters assigned abruptly
    lp_abrupt, cs_abrupt, ss_abrupt = ctl.loop_params(cfg1), cs.copy(), ss.copy()
    new_lp = ctl.loop_params(cfg1)
    ctl.bumpless_apply(lp, new_lp, cs, L.LP_SIZE)
    np.testing.assert_array_equal(lp, new_lp)
    du = (_command_by_hand(law0, _gains(cfg0), sigma, e, i_before)
          - _command_by_hand(law1, _gains(cfg1), sigma, e, i_before))
    absorbs = law1 in ("pi", "tracking_smc")
    if absorbs:        # the integral takes the step: the new law's command at the last σ̂, e is the old one
        assert cs[L.CS_INT_V] == pytest.approx(i_before - du, rel=1e-12, abs=1e-15)
        assert cs[L.CS_BUMP_V] == bump_before
        assert (_command_by_hand(law1, _gains(cfg1), sigma, e, cs[L.CS_INT_V])
                == pytest.approx(_command_by_hand(law0, _gains(cfg0), sigma, e, i_before), rel=1e-12, abs=1e-15))
    else:              # a bump term carries it
        assert cs[L.CS_BUMP_V] == pytest.approx(bump_before + du, rel=1e-12, abs=1e-15)
        assert cs[L.CS_INT_V] == i_before
    m = 2000
    u_prev_seq = np.full(m, outs[-1])                            # the same α·u input for both twins
    sw = _run_on(lp, od, cs, ss, ai, yr, k0, m, u_prev_seq)
    ab = _run_on(lp_abrupt, od, cs_abrupt, ss_abrupt, ai, yr, k0, m, u_prev_seq)
    # the largest move of either law in one sample
    typical = max(np.max(np.abs(np.diff(outs[-50:]))), np.max(np.abs(np.diff(ab[:50]))))
    assert abs(du) > 10 * typical                                # the switch is a real step of the law
    # continuous across the switch: the first new sample is as far from the last old one as the law moves in a
    # sample, while the abrupt twin steps by du
    assert abs(sw[0] - outs[-1]) < 3 * typical + 1e-12
    assert abs(ab[0] - outs[-1]) > 0.5 * abs(du)
    j = np.arange(m)
    if absorbs:        # the integral keeps the offset (the loop's own integral action works it off)
        np.testing.assert_allclose(sw - ab, du, rtol=1e-9, atol=1e-12)
    else:              # the bump fades with controller.bump_time_s
        d = math.exp(-T / cfg1.controller.bump_time_s)
        assert lp[L.LP_BUMP_DECAY] == pytest.approx(d, rel=1e-15)
        np.testing.assert_allclose(sw - ab, du * d ** j, rtol=1e-9, atol=1e-12)
        assert abs(cs[L.CS_BUMP_V]) == pytest.approx(abs(du) * d ** m, rel=1e-9)


def test_bumpless_feedforward_toggle_is_absorbed():
    cfg0 = _cfg("tracking_smc", **{"controller.feedforward.enabled": True})
    cfg1 = _cfg("tracking_smc")
    lp, od, cs, ss, ai, yr, outs = _warm(cfg0)
    i_before, uff = cs[L.CS_INT_V], cs[L.CS_U_FF]
    assert uff == pytest.approx(yr[len(outs) - 1] / 1e4, rel=1e-12)
    ctl.bumpless_apply(lp, ctl.loop_params(cfg1), cs, L.LP_SIZE)
    assert cs[L.CS_INT_V] == pytest.approx(i_before - uff, rel=1e-12)     # the feedforward's share moves in


def test_bumpless_apply_with_the_same_parameters_changes_nothing():
    lp, od, cs, ss, *_ = _warm(_cfg("tracking_smc"))
    before = cs.copy()
    ctl.bumpless_apply(lp, lp.copy(), cs, L.LP_SIZE)
    np.testing.assert_array_equal(cs, before)


# ------------------------------------------------------------------------------------- feedforward
def test_feedforward_linear():
    cfg = _cfg("tracking_smc", **{"controller.feedforward.enabled": True, "controller.feedforward.gain_nm_per_v": 8000.0})
    lp, od, cs, _ = _setup(cfg)
    assert od[L.OD_FF_NPLAY] == 0 and od[L.OD_FF_GAIN] == 1 / 8000.0
    for y in (0.0, 312.5, -40.0, 6.25e4):
        assert ctl.feedforward(lp, od, cs, y) == pytest.approx(y / 8000.0, rel=1e-15)
        assert cs[L.CS_U_FF] == pytest.approx(y / 8000.0, rel=1e-15)
    lp[L.LP_FF_ON] = 0.0
    assert ctl.feedforward(lp, od, cs, 800.0) == 0.0 and cs[L.CS_U_FF] == 0.1     # off: 0, its state still advances


FF_HYST = {"controller.feedforward.enabled": True, "controller.feedforward.gain_nm_per_v": 10000.0,
           "controller.feedforward.linear_weight": 0.5,
           "controller.feedforward.thresholds_v": [0.01, 0.05, 0.2, 0.6, 1.5, 3.0],
           "controller.feedforward.weights": [0.06, 0.06, 0.08, 0.1, 0.1, 0.1]}


def _forward_pi(u, w0, r, w):
    """The model y = w0 u + Σ w_i play_{r_i}(u), play from rest, written out with NumPy."""
    p = np.zeros(len(r))
    out = np.empty(len(u))
    for k, v in enumerate(u):
        p = np.maximum(v - np.asarray(r), np.minimum(v + np.asarray(r), p))
        out[k] = w0 * v + np.dot(w, p)
    return out


def test_feedforward_inverts_the_models_hysteresis():
    """The stage model (gain × Prandtl-Ishlinskii) driven by the feedforward puts out the reference."""
    cfg = _cfg("tracking_smc", **FF_HYST)
    lp, od, cs, _ = _setup(cfg)
    assert od[L.OD_FF_NPLAY] == 6
    rng = np.random.default_rng(11)
    yr = np.concatenate([312.5 + 312.5 * np.sin(np.linspace(0, 6 * np.pi, 800) + 1.5 * np.pi),
                         np.cumsum(rng.normal(0, 150.0, 1500)), rng.uniform(-3e4, 5e4, 300)])
    u = np.array([ctl.feedforward(lp, od, cs, y) for y in yr])
    ff = cfg.controller.feedforward
    y = ff.gain_nm_per_v * _forward_pi(u, ff.linear_weight, ff.thresholds_v, ff.weights)
    np.testing.assert_allclose(y, yr, rtol=0, atol=1e-8 * np.max(np.abs(yr)))
    # and it is not the linear feedforward: hysteresis makes a difference of several per cent of the span
    assert np.max(np.abs(u - yr / ff.gain_nm_per_v)) > 0.02 * np.ptp(yr) / ff.gain_nm_per_v


# ------------------------------------------------------------------------------------- stall rebase, resume
def _steady(d, e, u):
    """Observer state and estimates for e, u held (from the design's matrices)."""
    x = np.linalg.solve(np.eye(d.r) - d.Ad, d.Bd @ np.array([e, u]))
    return x, d.Cd @ x + d.Dd @ np.array([e, u])


def test_design_vector_holds_the_unit_step_state():
    cfg = _cfg()
    od, d = ctl.design_vector(cfg), _design(cfg)
    np.testing.assert_allclose(od[L.OD_XDC:L.OD_XDC + 4], _steady(d, 1.0, 0.0)[0], rtol=1e-12)


@pytest.mark.parametrize("gap", [0, 1, 40])
def test_stall_rebase_derivative_estimates_do_not_jump(gap):
    cfg = _cfg()
    lp, od, cs, ss = _setup(cfg)
    d = _design(cfg)
    e0, e1, u0 = 100.0, 400.0, 0.03
    x0, ehat0 = _steady(d, e0, u0)
    cs[L.CS_OBS + L.ST_X:L.CS_OBS + L.ST_X + 4] = x0
    cs[L.CS_E_LAST] = e0
    ctl.control_step(lp, od, cs, ss, 0.0, -e1, -e1, u0, gap)     # y = 0, so e = e1
    ehat = cs[L.CS_EHAT:L.CS_EHAT + 4].copy()
    spike = np.abs(ehat[1:] - ehat0[1:]) / np.abs(ehat0[1:] + 1.0)
    if gap == 0:       # the plain observer sees a step of 300 nm: its derivative estimates jump
        assert spike.max() > 1.0
        return
    # rebased: the estimates are those of e1 held, the derivatives those of before (they depend on u only)
    np.testing.assert_allclose(ehat, _steady(d, e1, u0)[1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ehat[1:], ehat0[1:], rtol=1e-9, atol=1e-9)
    assert ehat[0] - ehat0[0] == pytest.approx(e1 - e0, rel=1e-9)


@pytest.mark.parametrize("resume_time_s", [0.003, 0.0005])
def test_resume_blend_is_continuous_and_fades_with_resume_time(resume_time_s):
    cfg = _cfg(**{"controller.resume_time_s": resume_time_s})
    lp, od, cs, ss, ai, yr, outs = _warm(cfg)
    decay = math.exp(-T / resume_time_s)
    assert lp[L.LP_RESUME_DECAY] == pytest.approx(decay, rel=1e-15)
    held = cs[L.CS_U_PRE]
    assert held == outs[-1]
    k0 = len(outs) + 60                                          # 60 edges missed: the reference moved on
    _, _, u_gap = ctl.control_step(lp, od, cs, ss, ai[k0], yr[k0], yr[k0], held, 60)
    assert u_gap == pytest.approx(held, rel=1e-14, abs=1e-15)    # continuous: the held command
    r0 = cs[L.CS_RESUME_V] / decay                              # what the blend added at the gap sample
    assert abs(r0) > 1e-3
    twin_cs, twin_ss = cs.copy(), ss.copy()
    twin_cs[L.CS_RESUME_V] = 0.0                                 # the twin without the blend
    m = 120
    u_prev = np.full(m, held)
    a = _run_on(lp, od, cs, ss, ai, yr, k0 + 1, m, u_prev)
    b = _run_on(lp, od, twin_cs, twin_ss, ai, yr, k0 + 1, m, u_prev)
    np.testing.assert_allclose(a - b, r0 * decay ** np.arange(1, m + 1), rtol=1e-9, atol=1e-13)


def test_no_gap_no_resume_term():
    lp, od, cs, ss, ai, yr, outs = _warm(_cfg())
    assert cs[L.CS_RESUME_V] == 0.0 and cs[L.CS_BUMP_V] == 0.0


# ------------------------------------------------------------------------------------- loop_params
def test_loop_params_units():
    cfg = _cfg(**{"controller.bump_time_s": 0.0, "safety.max_error_s": 0.0})
    lp = ctl.loop_params(cfg)
    assert lp[L.LP_T_S] == T
    assert lp[L.LP_SLEW_V] == pytest.approx(2000.0 * T)
    assert lp[L.LP_BUMP_DECAY] == 0.0                      # bump_time_s 0: a bump lasts one sample
    assert lp[L.LP_RESUME_DECAY] == pytest.approx(math.exp(-T / 0.003))
    assert lp[L.LP_MAX_ERROR_SAMPLES] == 1.0               # at least one sample
    assert lp[L.LP_UHF_MAX_MS] == pytest.approx(cfg.safety.max_u_hf_rms_v ** 2)
    assert lp[L.LP_UHF_DECAY] == pytest.approx(math.exp(-T / cfg.safety.u_hf_window_s))
    assert lp[L.LP_LAW] == L.LAW_BOUNDARY_LAYER


FF_BW = {"controller.feedforward.enabled": True, "controller.feedforward.gain_nm_per_v": 10000.0,
         "controller.feedforward.model": "bouc_wen", "controller.feedforward.bw_a": 0.37731,
         "controller.feedforward.bw_b": 0.0833, "controller.feedforward.bw_gamma": 0.0833,
         # operators left in the config are not used by the Bouc-Wen model
         "controller.feedforward.thresholds_v": [0.5], "controller.feedforward.weights": [0.3]}


def test_feedforward_compensates_the_models_bouc_wen():
    """The stage model (gain × Bouc-Wen) driven by the feedforward puts out the reference."""
    cfg = _cfg("tracking_smc", **FF_BW)
    lp, od, cs, _ = _setup(cfg)
    assert od[L.OD_FF_BW] == 1.0 and od[L.OD_FF_NPLAY] == 0
    assert (od[L.OD_FF_BW_A], od[L.OD_FF_BW_B], od[L.OD_FF_BW_G]) == (0.37731, 0.0833, 0.0833)
    rng = np.random.default_rng(12)
    yr = np.concatenate([312.5 + 312.5 * np.sin(np.linspace(0, 6 * np.pi, 800) + 1.5 * np.pi),
                         5000 + 5000 * np.sin(np.linspace(0, 4 * np.pi, 800) + 1.5 * np.pi),
                         np.cumsum(rng.normal(0, 150.0, 1500))])
    u = np.array([ctl.feedforward(lp, od, cs, y) for y in yr])
    ff = cfg.controller.feedforward
    y = ff.gain_nm_per_v * bouc_wen_forward(u, ff.bw_a, ff.bw_b, ff.bw_gamma)
    np.testing.assert_allclose(y, yr, rtol=0, atol=1e-9 * np.max(np.abs(yr)))
    assert cs[L.CS_U_FF] == u[-1] and cs[L.CS_FF_BW_U] == u[-1]
    assert np.max(np.abs(u - yr / ff.gain_nm_per_v)) > 0.1 * np.ptp(yr) / ff.gain_nm_per_v
    lp[L.LP_FF_ON] = 0.0
    h = cs[L.CS_FF_BW_H]
    assert ctl.feedforward(lp, od, cs, 800.0) == 0.0 and cs[L.CS_FF_BW_H] != h     # off: 0, its state advances


def test_feedforward_model_none_is_linear_whatever_the_operators():
    cfg = _cfg("tracking_smc", **{**FF_HYST, "controller.feedforward.model": "none"})
    lp, od, cs, _ = _setup(cfg)
    assert od[L.OD_FF_NPLAY] == 0 and od[L.OD_FF_BW] == 0.0
    assert ctl.feedforward(lp, od, cs, 5000.0) == pytest.approx(0.5, rel=1e-15)


@pytest.mark.parametrize("over, key", [
    ({"controller.feedforward.bw_a": 1.0}, "controller.feedforward.bw_a"),
    ({"controller.feedforward.bw_b": -0.1}, "controller.feedforward.bw_b"),
    ({"controller.feedforward.model": "preisach"}, "controller.feedforward.model"),
    # monotone only if a max(1, 2b/(b+γ)) < 1: 0.6 * 2 * 0.1 / 0.1 = 1.2
    ({"controller.feedforward.bw_a": 0.6, "controller.feedforward.bw_b": 0.1, "controller.feedforward.bw_gamma": 0.0},
     "controller.feedforward.bw_gamma"),
    ({"controller.feedforward.bw_gamma": -0.0833}, "controller.feedforward.bw_gamma"),   # b + γ = 0: unbounded
])
def test_feedforward_bouc_wen_config_is_validated(over, key):
    with pytest.raises(C.ConfigError, match=key.replace(".", r"\.")) as exc:
        _cfg("tracking_smc", **{**FF_BW, **over})
    assert "not allowed" in str(exc.value)


def test_the_paper_preset_feedforward_is_unchanged():
    ff = C.load(ROOT / "configs" / "paper.yaml").controller.feedforward
    assert not ff.enabled and ff.model == "prandtl_ishlinskii" and not ff.thresholds_v


def test_tuner_inverts_the_model_identify_chose():
    """``tune``'s feedforward: Bouc-Wen compensated with a = A/d_p, b = B k, γ = Γ k; a Bouc-Wen with no inverse
    falls back to a Prandtl-Ishlinskii fit with its residual; a Prandtl-Ishlinskii stage keeps its operators."""
    from piezo_rt.tools import tuning
    bw = C.replace(BASE, **{"stage.piezo.hysteresis.model": "bouc_wen"})
    h, k = bw.stage.piezo.hysteresis, bw.stage.amplifier.gain
    inv = tuning.feedforward_inverse(bw)
    ff = inv["keys"]
    assert inv["model"] == "bouc_wen" and inv["fallback"] is None
    assert ff["controller.feedforward.bw_a"] == pytest.approx(h.bw_a / h.bw_dp)
    assert ff["controller.feedforward.bw_b"] == pytest.approx(h.bw_b * k)
    assert ff["controller.feedforward.bw_gamma"] == pytest.approx(h.bw_gamma * k)
    C.replace(bw, **ff)                                 # a valid config
    bad = C.replace(bw, **{"stage.piezo.hysteresis.bw_gamma": -0.006})
    inv = tuning.feedforward_inverse(bad)
    assert inv["model"] == "prandtl_ishlinskii" and inv["fallback"]["from"] == "bouc_wen"
    assert 0 < inv["fallback"]["residual_rms_nm"] < np.inf and "no inverse" in inv["fallback"]["reason"]
    assert inv["keys"]["controller.feedforward.weights"] and C.replace(bad, **inv["keys"])
    pi = tuning.feedforward_inverse(BASE)
    assert pi["model"] == "prandtl_ishlinskii" and len(pi["keys"]["controller.feedforward.weights"]) == \
        len([w for w in BASE.stage.piezo.hysteresis.weights if w > 0])


def test_bouc_wen_compensator_beats_the_prandtl_ishlinskii_inverse_in_the_loop():
    """On the simulator with Bouc-Wen hysteresis, the preset's controller tracks Table 1's 5 µm sines at 10 and
    50 Hz with less than 0.7x the error with the compensator than with the inverse of a Prandtl-Ishlinskii fit
    of the same model (the feedforward before it), in the same run of this test. (At 312.5 nm the sensor noise
    and the feedforward's linear dynamics dominate: both give 0.36-0.56 %.)"""
    from piezo_rt import metrics
    from piezo_rt.runtime.offline import simulate
    from piezo_rt.tools import tuning
    from piezo_rt.tools.experiments import sine_config
    stage = C.replace(C.load(ROOT / "configs" / "sim.yaml"), **{"stage.piezo.hysteresis.model": "bouc_wen"})
    assert stage.controller.law == "tracking_smc" and stage.controller.feedforward.enabled
    comp = tuning.feedforward_inverse(stage)["keys"]
    h, k = stage.stage.piezo.hysteresis, stage.stage.amplifier.gain
    fit = tuning.pi_fit_of_bouc_wen(stage, h.bw_a / h.bw_dp, h.bw_b * k, h.bw_gamma * k)
    pi_inv = {**comp, "controller.feedforward.model": "prandtl_ishlinskii",
              "controller.feedforward.gain_nm_per_v": comp["controller.feedforward.gain_nm_per_v"] * fit["gain"],
              "controller.feedforward.linear_weight": fit["linear_weight"],
              "controller.feedforward.thresholds_v": fit["thresholds_v"],
              "controller.feedforward.weights": fit["weights"]}
    amplitude_nm = 5000.0
    for f_hz in (10.0, 50.0):
        e = {}
        for name, over in (("bouc_wen", comp), ("pi_inverse", pi_inv)):
            r = simulate(sine_config(C.replace(stage, **over), [f_hz], amplitude_nm), 1.5)
            assert r.trip in L.TRIPS_NORMAL
            m = (r.t_s >= 0.5) & (r.t_s < 1.5)
            e[name] = metrics.e_percent(float(np.sqrt(np.mean(r.e_nm[m] ** 2))), 2 * amplitude_nm)
        assert e["bouc_wen"] < 0.7 * e["pi_inverse"], (f_hz, e)
