"""The controller of one sample: error → observer → σ̂ → law (eqs. 16, 19, 20, 27), PI, or open loop.

The laws (``controller.law``), each producing the command before the notch filters:

``boundary_layer``  eq. (27): ``u = -ρ1 σ̂ - ρ2 σ̂/(|σ̂| + ε)`` (exactly the paper's, with feedforward off)
``sgn``             eq. (20): ``u = -ρ1 σ̂ - ρ2 sgn(σ̂)``
``tracking_smc``    eq. (27) + feedforward + integral action: ``u = u_ff - I - ρ1 σ̂ - ρ2 σ̂/(|σ̂| + ε)``,
                    ``I += k_I e T`` unless the output limits hold it (the product's law)
``pi``              the baseline: ``u = u_ff - K_P e - I``, ``I += K_I e T``
``open_loop``       the reference is the command, in V (identification)

The run-time parameters live in ``lp``, the design-time ones (observer, notch
filters, the feedforward's inverse model) in ``od``
(:mod:`piezo_rt.control.layout`). Missed samples (HWTSP's missed clock edges):
the observer is rebased on the new error (no derivative spike from the jump)
and the command blends from its held value over ``controller.resume_time_s``.
"""

from __future__ import annotations

import numpy as np

from .. import hysteresis, metrics
from ..jit import hot_kernel, kernel
from . import filters
from . import observer as obs
from .layout import (CS_BUMP_V, CS_E_LAST, CS_EHAT, CS_FF_PLAY, CS_INT_V, CS_NOTCH, CS_OBS, CS_RESUME_V,
                     CS_SIGMA, CS_SIZE, CS_U_FF, CS_U_PRE, LAW_OPEN_LOOP, LAW_PI, LAW_SGN, LAW_TRACKING_SMC, LAWS,
                     LP_BUMP_DECAY, LP_EPS, LP_FF_ON, LP_KI, LP_KI_SMC, LP_KP, LP_LAW, LP_MAX_ERROR_NM,
                     LP_MAX_ERROR_SAMPLES, LP_MAX_LATE_PER_S, LP_MAX_LATE_ROW, LP_NM_PER_V, LP_OFFSET_NM,
                     LP_RAMP_SAMPLES, LP_RESUME_DECAY, LP_RHO1, LP_RHO2, LP_SENSOR_MAX_V, LP_SENSOR_MIN_V, LP_SIZE,
                     LP_SLEW_V, LP_T_S, LP_U_MAX_V, LP_U_MIN_V, LP_UHF_DECAY, LP_UHF_MAX_MS, LP_MAX_ERROR_GAP,
                     LP_EHF_MAX_MS, LP_CHATTER_MS, LP_CHATTER_SAMPLES, OD_HP_E, OD_FF_GAIN, OD_FF_NPLAY,
                     OD_FF_BW, OD_FF_BW_A, OD_FF_BW_B, OD_FF_BW_G, CS_FF_BW_H, CS_FF_BW_U,
                     OD_FF_PREVIEW_S, OD_FF_R, OD_FF_W, OD_FF_W0, OD_HP, OD_NNOTCH, OD_NOTCH, OD_R, OD_XDC, ST_X,
                     SS_SAT_DIR, BQ_SIZE)
from .sensor import volts_to_nm
from .smc import boundary_layer_law, sgn_law, sliding_variable

def _decay(time_s, period_s):
    return float(np.exp(-period_s / time_s)) if time_s > 0 else 0.0


def loop_params(cfg):
    """Pack the run-time parameters of a :class:`~piezo_rt.config.Config` into ``lp``."""
    c, s = cfg.controller, cfg.safety
    T = cfg.period_s
    lp = np.zeros(LP_SIZE)
    lp[LP_LAW] = LAWS[c.law]
    lp[LP_RHO1], lp[LP_RHO2], lp[LP_EPS] = c.rho1, c.rho2, c.eps
    lp[LP_KP], lp[LP_KI] = c.pi.kp_v_per_nm, c.pi.ki_v_per_nm_s
    lp[LP_KI_SMC] = c.ki_v_per_nm_s
    lp[LP_T_S] = T
    lp[LP_BUMP_DECAY] = _decay(c.bump_time_s, T)
    lp[LP_RESUME_DECAY] = _decay(c.resume_time_s, T)
    lp[LP_U_MIN_V], lp[LP_U_MAX_V] = s.u_min_v, s.u_max_v
    lp[LP_SLEW_V] = s.slew_v_per_s * T
    lp[LP_SENSOR_MIN_V], lp[LP_SENSOR_MAX_V] = s.sensor_min_v, s.sensor_max_v
    lp[LP_NM_PER_V], lp[LP_OFFSET_NM] = cfg.sensor.nm_per_v, cfg.sensor.offset_nm
    lp[LP_MAX_LATE_ROW], lp[LP_MAX_LATE_PER_S] = s.max_late_in_row, s.max_late_per_s
    lp[LP_RAMP_SAMPLES] = s.ramp_down_s / T   # every exit ramps to 0 V over ramp_down_s
    lp[LP_FF_ON] = 1.0 if c.feedforward.enabled else 0.0
    lp[LP_MAX_ERROR_NM] = s.max_error_nm
    lp[LP_MAX_ERROR_SAMPLES] = max(1.0, round(s.max_error_s / T))
    lp[LP_UHF_MAX_MS] = s.max_u_hf_rms_v ** 2
    lp[LP_UHF_DECAY] = _decay(s.u_hf_window_s, T)
    lp[LP_MAX_ERROR_GAP] = max(1.0, round(0.5 / metrics.E_HF_HZ / T))  # the envelope holds half a period
    lp[LP_EHF_MAX_MS] = s.max_e_hf_rms_nm ** 2
    lp[LP_CHATTER_MS] = (metrics.CHATTER_FRACTION * s.max_u_hf_rms_v) ** 2
    lp[LP_CHATTER_SAMPLES] = round(s.max_chatter_s / T) if s.max_chatter_s > 0 else 0.0   # 0: no trip
    return lp


def surface_lambdas(cfg):
    """``[λ_0, ..., λ_(r-2)]`` from the config's ``controller.lambdas`` (given λ_(r-2) first, as the paper)."""
    return np.asarray(cfg.controller.lambdas[::-1], dtype=float).copy()


def design_observer(cfg, time_unit_s=None):
    """Design the config's observer (eqs. 16-17) at its sample period."""
    o, c = cfg.observer, cfg.controller
    return obs.design(c.r, o.delta, o.mu, o.xi, time_unit_s or c.time_unit_s, cfg.period_s,
                      alpha=o.alpha, method=o.method)


def design_vector(cfg, observer_design=None):
    """``od``: the discrete observer and surface, notch filters, oscillation high-pass and feedforward of ``cfg``.

    Parameters
    ----------
    cfg : Config
    observer_design : ObserverDesign, optional
        Default :func:`design_observer` of ``cfg``.
    """
    d = observer_design or design_observer(cfg)
    od = obs.pack(d, surface_lambdas(cfg))
    r = d.r
    # a unit step of e, held, leaves the observer's state at (I - Ad)^-1 Bd[:, e]: the rebase after missed samples
    od[OD_XDC:OD_XDC + r] = np.linalg.solve(np.eye(r) - d.Ad, d.Bd[:, 0])
    T = cfg.period_s
    fl = cfg.filters
    od[OD_NNOTCH] = len(fl.notch_hz)
    for i, (f, depth, width) in enumerate(zip(fl.notch_hz, fl.notch_depth_db, fl.notch_width_hz)):
        od[OD_NOTCH + BQ_SIZE * i:OD_NOTCH + BQ_SIZE * (i + 1)] = filters.notch(f, depth, width, T)
    od[OD_HP:OD_HP + BQ_SIZE] = filters.highpass(filters.U_HF_HZ, T)
    od[OD_HP_E:OD_HP_E + BQ_SIZE] = filters.highpass(metrics.E_HF_HZ, T)
    ff = cfg.controller.feedforward
    od[OD_FF_GAIN] = 1.0 / ff.gain_nm_per_v
    od[OD_FF_PREVIEW_S] = ff.preview_s
    if ff.model == "bouc_wen":
        od[OD_FF_BW] = 1.0
        od[OD_FF_BW_A], od[OD_FF_BW_B], od[OD_FF_BW_G] = ff.bw_a, ff.bw_b, ff.bw_gamma
    elif ff.model == "prandtl_ishlinskii" and ff.thresholds_v:
        w0, r_inv, w_inv = hysteresis.inverse_prandtl_ishlinskii(ff.linear_weight, ff.thresholds_v, ff.weights)
        od[OD_FF_NPLAY] = len(r_inv)
        od[OD_FF_W0] = w0
        od[OD_FF_R:OD_FF_R + len(r_inv)] = r_inv
        od[OD_FF_W:OD_FF_W + len(w_inv)] = w_inv
    return od


def new_state():
    """A fresh controller state (observer at rest, no integral, no bump, filters at rest)."""
    return np.zeros(CS_SIZE)


@kernel
def feedforward(lp, od, cs, yr_ahead_nm):
    """Equivalent control (V): the command that puts the model stage on ``yr_ahead_nm`` (0 when off).

    Linear: ``y_r / gain``; with the model's Prandtl-Ishlinskii hysteresis,
    its inverse (again play operators, ``OD_FF_*``) on ``y_r / gain``; with
    Bouc-Wen, the online compensator :func:`~piezo_rt.hysteresis.bouc_wen_inverse`
    (``u = y_r / gain + h``, ``h`` the model's state stepped on this ``u``). Its
    states advance every sample, also when off.
    """
    y = yr_ahead_nm * od[OD_FF_GAIN]        # the command a hysteresis-free stage would need, AO volts
    if od[OD_FF_BW] != 0.0:
        u, h = hysteresis.bouc_wen_inverse(y, cs[CS_FF_BW_U], cs[CS_FF_BW_H], od[OD_FF_BW_A], od[OD_FF_BW_B],
                                           od[OD_FF_BW_G])
        cs[CS_FF_BW_U] = u
        cs[CS_FF_BW_H] = h
        cs[CS_U_FF] = u
        return u * lp[LP_FF_ON]
    n = int(od[OD_FF_NPLAY])
    u = y if n == 0 else od[OD_FF_W0] * y
    for i in range(n):
        p = hysteresis.play(y, cs[CS_FF_PLAY + i], od[OD_FF_R + i])
        cs[CS_FF_PLAY + i] = p
        u += od[OD_FF_W + i] * p
    cs[CS_U_FF] = u
    return u * lp[LP_FF_ON]


@kernel
def law_term(lp, sigma, e):
    """The law's feedback term, without feedforward and integral (V)."""
    law = int(lp[LP_LAW])
    if law == LAW_PI:
        return -lp[LP_KP] * e
    if law == LAW_SGN:
        return sgn_law(sigma, lp[LP_RHO1], lp[LP_RHO2])
    return boundary_layer_law(sigma, lp[LP_RHO1], lp[LP_RHO2], lp[LP_EPS])


@kernel
def command(lp, cs, sigma, e, u_ff):
    """The command before the bump terms and the notch filters, from the law, the feedforward and the integral (V)."""
    law = int(lp[LP_LAW])
    u = u_ff + law_term(lp, sigma, e)
    if law == LAW_TRACKING_SMC or law == LAW_PI:
        u -= cs[CS_INT_V]
    return u


@kernel
def integrate(lp, cs, ss, e):
    """Advance the integral term ``I += k_I e T``, unless the output limits held the command that way last sample."""
    law = int(lp[LP_LAW])
    if law == LAW_PI:
        ki = lp[LP_KI]
    elif law == LAW_TRACKING_SMC:
        ki = lp[LP_KI_SMC]
    else:
        return
    di = ki * e * lp[LP_T_S]
    if ss[SS_SAT_DIR] * (-di) > 0.0:       # the command moves by -dI: not further into a limit
        return
    cs[CS_INT_V] += di


@kernel
def notch_chain(od, cs, u):
    """The notch filters on the command."""
    for i in range(int(od[OD_NNOTCH])):
        u = filters.biquad(od, OD_NOTCH + BQ_SIZE * i, cs, CS_NOTCH + 2 * i, u)
    return u


@hot_kernel
def control_step(lp, od, cs, ss, ai_v, yr_nm, yr_ahead_nm, u_prev, gap):
    """One sample of the data path from sensor volts to the raw command (before the safety chain).

    sensor volts → nm (:func:`~piezo_rt.control.sensor.volts_to_nm`) → e = y - y_r →
    observer (eq. 16) → σ̂ (eq. 19) → law + feedforward - integral → bumps → notches.

    Parameters
    ----------
    lp, od, cs, ss : ndarray
        Loop parameters, design vector, controller and safety state.
    ai_v : float
        Sensor sample, V.
    yr_nm, yr_ahead_nm : float
        Reference now, and ``feedforward.preview_s`` ahead, nm.
    u_prev : float
        Command applied over this sample (the observer's α·u term), V.
    gap : int
        Clock edges missed since the last sample (0 normally).

    Returns
    -------
    y_nm, e_nm, u_v : float
        Position, error and raw command.
    """
    y = volts_to_nm(ai_v, lp[LP_NM_PER_V], lp[LP_OFFSET_NM])
    e = y - yr_nm
    if int(lp[LP_LAW]) == LAW_OPEN_LOOP:       # identification: the reference is the command
        cs[CS_E_LAST] = e
        cs[CS_U_PRE] = yr_nm
        return y, e, yr_nm
    if gap > 0:      # rebase: the observer takes the error's jump across the gap as if it had always been there
        r = int(od[OD_R])
        de = e - cs[CS_E_LAST]
        for i in range(r):
            cs[CS_OBS + ST_X + i] += od[OD_XDC + i] * de
    obs.observer_step(od, cs, CS_OBS, e, u_prev)
    sigma = sliding_variable(od, cs, CS_EHAT, e)
    cs[CS_SIGMA] = sigma
    integrate(lp, cs, ss, e)
    u = command(lp, cs, sigma, e, feedforward(lp, od, cs, yr_ahead_nm))
    if gap > 0:      # blend from the held command instead of stepping (the resonance would ring)
        cs[CS_RESUME_V] += cs[CS_U_PRE] - (u + cs[CS_BUMP_V] + cs[CS_RESUME_V])
    u += cs[CS_BUMP_V] + cs[CS_RESUME_V]
    cs[CS_BUMP_V] *= lp[LP_BUMP_DECAY]
    cs[CS_RESUME_V] *= lp[LP_RESUME_DECAY]
    cs[CS_U_PRE] = u
    cs[CS_E_LAST] = e
    return y, e, notch_chain(od, cs, u)


@kernel
def bumpless_apply(lp, new_lp, cs, n):
    """Switch to the parameters ``new_lp`` (first ``n`` entries) without a step in the command.

    The command at the last σ̂ and e is computed with the old and the new
    parameters; a law with an integral absorbs the difference in it, the others
    carry it in a bump term that fades with ``controller.bump_time_s``.
    """
    sigma = cs[CS_SIGMA]
    e = cs[CS_E_LAST]
    u_old = command(lp, cs, sigma, e, cs[CS_U_FF] * lp[LP_FF_ON])
    for i in range(n):
        lp[i] = new_lp[i]
    du = u_old - command(lp, cs, sigma, e, cs[CS_U_FF] * lp[LP_FF_ON])
    law = int(lp[LP_LAW])
    if law == LAW_TRACKING_SMC or law == LAW_PI:
        cs[CS_INT_V] -= du
    else:
        cs[CS_BUMP_V] += du
