"""The controller of one sample: error → observer → σ̂ → law (eqs. 16, 19, 20, 27) or PI.

The parameters that may change at run time live in one float64 vector ``lp``
(:mod:`piezo_rt.control.layout`), so the hard loop can swap them between two
samples; the observer's discrete matrices are fixed at design time
(:mod:`piezo_rt.control.observer`).
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from . import observer as obs
from .baselines import pi_step
from .layout import (CS_BUMP_V, CS_EHAT, CS_INT_E, CS_OBS, CS_PI_I, CS_SIGMA, CS_SIZE, LAW_BOUNDARY_LAYER,
                     LAW_PI, LAW_SGN, LAWS, LP_BUMP_DECAY, LP_EPS, LP_KI, LP_KP, LP_LAMBDA_I, LP_LAW,
                     LP_MAX_LATE_PER_S, LP_MAX_LATE_ROW, LP_NM_PER_V, LP_OFFSET_NM, LP_RAMP_SAMPLES, LP_RHO1,
                     LP_RHO2, LP_SENSOR_MAX_V, LP_SENSOR_MIN_V, LP_SIZE, LP_SLEW_V, LP_T_S, LP_T_TAU,
                     LP_U_MAX_V, LP_U_MIN_V)
from .sensor import volts_to_nm
from .smc import boundary_layer_law, sgn_law, sliding_variable


def loop_params(cfg):
    """Pack the run-time parameters of a :class:`~piezo_rt.config.Config` into ``lp``."""
    c, s = cfg.controller, cfg.safety
    T = cfg.period_s
    lp = np.zeros(LP_SIZE)
    lp[LP_LAW] = LAWS[c.law]
    lp[LP_RHO1], lp[LP_RHO2], lp[LP_EPS] = c.rho1, c.rho2, c.eps
    lp[LP_KP], lp[LP_KI] = c.pi.kp_v_per_nm, c.pi.ki_v_per_nm_s
    lp[LP_T_S] = T
    lp[LP_BUMP_DECAY] = np.exp(-T / c.bump_time_s) if c.bump_time_s > 0 else 0.0
    lp[LP_U_MIN_V], lp[LP_U_MAX_V] = s.u_min_v, s.u_max_v
    lp[LP_SLEW_V] = s.slew_v_per_s * T
    lp[LP_SENSOR_MIN_V], lp[LP_SENSOR_MAX_V] = s.sensor_min_v, s.sensor_max_v
    lp[LP_NM_PER_V], lp[LP_OFFSET_NM] = cfg.sensor.nm_per_v, cfg.sensor.offset_nm
    lp[LP_MAX_LATE_ROW], lp[LP_MAX_LATE_PER_S] = s.max_late_in_row, s.max_late_per_s
    lp[LP_RAMP_SAMPLES] = s.ramp_down_s / T   # every exit ramps to 0 V over ramp_down_s
    lp[LP_LAMBDA_I] = c.lambda_i
    lp[LP_T_TAU] = T / c.time_unit_s
    return lp


def surface_lambdas(cfg):
    """``[λ_0, ..., λ_(r-2)]`` from the config's ``controller.lambdas`` (given λ_(r-2) first, as the paper)."""
    return np.asarray(cfg.controller.lambdas[::-1], dtype=float).copy()


def design_observer(cfg, time_unit_s=None):
    """Design the config's observer (eqs. 16-17) at its sample period."""
    o, c = cfg.observer, cfg.controller
    return obs.design(c.r, o.delta, o.mu, o.xi, time_unit_s or c.time_unit_s, cfg.period_s,
                      alpha=o.alpha, method=o.method)


def new_state():
    """A fresh controller state (observer at rest, no integral, no bump)."""
    return np.zeros(CS_SIZE)


@kernel
def law_value(lp, cs, sigma, e):
    """Output of the law for σ̂ and e without the bump and without updating state, V."""
    law = int(lp[LP_LAW])
    if law == LAW_BOUNDARY_LAYER:
        return boundary_layer_law(sigma, lp[LP_RHO1], lp[LP_RHO2], lp[LP_EPS])
    if law == LAW_SGN:
        return sgn_law(sigma, lp[LP_RHO1], lp[LP_RHO2])
    return -(lp[LP_KP] * e + cs[CS_PI_I])


@kernel
def control_step(lp, od, cs, ai_v, yr_nm, u_prev):
    """One sample of the data path from sensor volts to the raw command.

    sensor volts → nm (:func:`~piezo_rt.control.sensor.volts_to_nm`) → e = y - y_r →
    observer (eq. 16) → σ̂ (eq. 19) → law (eq. 27, 20, or PI) + fading bump.

    Parameters
    ----------
    lp : ndarray
        Loop parameters (``LP_*``).
    od : ndarray
        Packed observer design and surface (:func:`piezo_rt.control.observer.pack`).
    cs : ndarray
        Controller state (``CS_*``; the estimates Ê at ``CS_EHAT``, nm/τ^k).
    ai_v : float
        Sensor sample, V.
    yr_nm : float
        Reference, nm.
    u_prev : float
        Command applied over this sample (the observer's α·u term), V.

    Returns
    -------
    y_nm, e_nm, u_v : float
        Position, error and raw command (before the safety chain).
    """
    y = volts_to_nm(ai_v, lp[LP_NM_PER_V], lp[LP_OFFSET_NM])
    e = y - yr_nm
    obs.observer_step(od, cs, CS_OBS, e, u_prev)
    sigma = sliding_variable(od, cs, CS_EHAT, e)
    if lp[LP_LAMBDA_I] != 0.0:
        # integral sliding surface (an extension, not in the paper): σ_I = σ̂ + λ_I ∫e dt, integrating
        # only inside the boundary layer (no wind-up while the law is saturated)
        if abs(sigma + lp[LP_LAMBDA_I] * cs[CS_INT_E]) < lp[LP_EPS]:
            cs[CS_INT_E] += e * lp[LP_T_TAU]
        sigma += lp[LP_LAMBDA_I] * cs[CS_INT_E]
    cs[CS_SIGMA] = sigma
    if int(lp[LP_LAW]) == LAW_PI:
        u, cs[CS_PI_I] = pi_step(cs[CS_PI_I], e, lp[LP_KP], lp[LP_KI], lp[LP_T_S], lp[LP_U_MIN_V], lp[LP_U_MAX_V])
    else:
        u = law_value(lp, cs, sigma, e)
    u += cs[CS_BUMP_V]
    cs[CS_BUMP_V] *= lp[LP_BUMP_DECAY]
    return y, e, u


@kernel
def bumpless_apply(lp, new_lp, cs, e_last, n):
    """Switch to the parameters ``new_lp`` (first ``n`` entries) without an output step.

    Bumpless transfer: the law's output at the last σ̂ and e is computed with
    the old and the new parameters; for PI the integral absorbs the difference,
    for the SMC laws it goes into a bump term that fades with ``bump_time_s``.
    """
    sigma = cs[CS_SIGMA]
    u_old = law_value(lp, cs, sigma, e_last)
    for i in range(n):
        lp[i] = new_lp[i]
    if int(lp[LP_LAW]) == LAW_PI:
        cs[CS_PI_I] = -u_old - lp[LP_KP] * e_last
    else:
        cs[CS_BUMP_V] += u_old - law_value(lp, cs, sigma, e_last)
