"""Gain tuning on the simulated stage: least steady-state e_rms on a reference.

How the presets' gains were found (``piezo-rt tune pi|smc CONFIG``): a coarse
log-spaced grid, then Nelder-Mead (scipy) in log-parameters from the grid's
best point, each candidate scored by the e_rms of a closed-loop run on the
simulated stage of the same config, over the experiment's steady-state window.
A run that trips (sensor out of range, NaN) scores infinity; so does a candidate
whose command carries more than ``U_HF_MAX_V`` rms above ``U_HF_HZ`` or hits the
slew limit in steady state (noise the amplifier would pass to the piezo), and
one without a gain margin of ``GAIN_MARGIN`` (6 dB): with the law's gains
doubled (PI: K_P and K_I; SMC: ρ1 and ρ2/ε) the loop must still run without a
trip and with an e_rms below ``MARGIN_E_RMS_FACTOR`` times the nominal one. A
loop tuned to the edge of instability rings and does not survive a few late
samples on a real PC; the same rule applies to the PI baseline and the SMC.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy import optimize

from .. import config as C
from ..control.observer import ObserverDesignError
from ..runtime.offline import Simulation
from .experiments import steady_window

#: parameters searched for each law, with the grid (per decade of τ-units where relevant)
PI_KEYS = ("controller.pi.kp_v_per_nm", "controller.pi.ki_v_per_nm_s")
SMC_KEYS = ("controller.time_unit_s", "observer.alpha", "controller.eps", "observer.xi")


GAIN_MARGIN = 2.0          #: the margin a preset must have (checked by the tests)
U_HF_HZ = 1000.0           #: above this the command is noise to the stage (resonance 700 Hz) ...
U_HF_MAX_V = 0.01          #: ... and may carry at most this rms (100 mV at the piezo), never slew-limited
TUNING_MARGIN = GAIN_MARGIN
MARGIN_E_RMS_FACTOR = 2.0


def gain_scaled(cfg, g):
    """Overrides that multiply the law's loop gain by ``g`` (PI: K_P, K_I; SMC: ρ1 and ρ2/ε)."""
    c = cfg.controller
    if c.law == "pi":
        return {"controller.pi.kp_v_per_nm": c.pi.kp_v_per_nm * g, "controller.pi.ki_v_per_nm_s": c.pi.ki_v_per_nm_s * g}
    return {"controller.rho1": c.rho1 * g, "controller.eps": c.eps / g}


def command_noise_v(u, period_s):
    """rms (V) of the command samples ``u`` above ``U_HF_HZ``."""
    U = np.fft.rfft(u - u.mean())
    f = np.fft.rfftfreq(len(u), period_s)
    return float(np.sqrt(2.0 * np.sum(np.abs(U[f > U_HF_HZ]) ** 2)) / len(u))


def _e_rms(c, duration_s, t0_s, effort=False):
    r = Simulation(c).run(duration_s)
    if r.trip:
        return math.inf
    v = r.e_rms_nm(t0_s)
    if effort:
        u = r.u_v[r.window(t0_s)]
        slewed = np.any(np.abs(np.diff(u)) >= 0.999 * c.safety.slew_v_per_s * c.period_s)
        if command_noise_v(u, c.period_s) > U_HF_MAX_V or slewed:
            return math.inf
    return v if math.isfinite(v) else math.inf


def score(cfg, overrides, duration_s, t0_s, margin=GAIN_MARGIN):
    """e_rms (nm) over ``[t0_s, duration_s)`` of ``cfg`` with ``overrides``.

    Infinity on a trip, an invalid value, or a gain margin below ``margin``.
    """
    try:
        c = C.replace(cfg, **overrides)
        v = _e_rms(c, duration_s, t0_s, effort=True)
        if math.isfinite(v) and margin:
            vm = _e_rms(C.replace(c, **gain_scaled(c, margin)), duration_s, t0_s)
            if not vm <= MARGIN_E_RMS_FACTOR * v:
                return math.inf
    except (C.ConfigError, ObserverDesignError):
        return math.inf
    return v


def tune(cfg, keys, grid, log=print, maxiter=60):
    """Grid then Nelder-Mead over ``keys`` (positive parameters, searched in log).

    Returns
    -------
    best : dict
        The best overrides found.
    e_rms : float
        Their score, nm.
    """
    t0, t1 = steady_window(cfg)
    best, best_v = None, math.inf
    for point in itertools.product(*grid):
        ov = dict(zip(keys, point))
        v = score(cfg, ov, t1, t0, margin=TUNING_MARGIN)
        if v < best_v:
            best, best_v = ov, v
            log(f"grid  {best_v:9.2f} nm  {ov}")
    if best is None:
        raise RuntimeError("every grid point tripped or was invalid")
    x0 = np.log([best[k] for k in keys])

    def f(x):
        return score(cfg, dict(zip(keys, np.exp(x))), t1, t0, margin=TUNING_MARGIN)

    res = optimize.minimize(f, x0, method="Nelder-Mead",
                            options=dict(maxiter=maxiter, xatol=0.02, fatol=0.05, initial_simplex=None))
    if res.fun < best_v:
        best, best_v = dict(zip(keys, np.exp(res.x))), float(res.fun)
    log(f"final {best_v:9.2f} nm  {best}")
    return best, best_v


def tune_pi(cfg, log=print):
    """Tune the PI baseline (K_P, K_I) for least e_rms on the config's reference."""
    cfg = C.replace(cfg, **{"controller.law": "pi"})
    grid = (list(np.logspace(-7, -4, 4)), list(np.logspace(-3, -0.5, 11)))
    return tune(cfg, PI_KEYS, grid, log)


def tune_smc(cfg, log=print, integral=False):
    """Tune τ, α, ε, ξ of the boundary-layer SMC (ρ2 fixed) for least e_rms; with ``integral``, also λ_I."""
    cfg = C.replace(cfg, **{"controller.law": "boundary_layer"})
    rho2 = cfg.controller.rho2
    grid = [[2e-4, 2.5e-4, 3.2e-4], [1e3, 4e3], [rho2 / k for k in (2e-6, 6.4e-6)], [1e7, 1e8, 3e8]]
    keys = SMC_KEYS
    if integral:
        keys = SMC_KEYS + ("controller.lambda_i",)
        grid.append([0.3, 1.0, 3.0])
    # α and ε are given in τ-units; the grid above is for τ near 0.25 ms
    return tune(cfg, keys, grid, log)
