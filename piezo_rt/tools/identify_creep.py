"""Creep and noise from the hold of ``piezo-rt identify`` (docs/identify.md), and the creep applied to or
taken out of a record.

The stage's creep is ``y = y_0 + γ Σ_j L_j[y_0]`` (first-order lags ``L_j`` of time constants ``τ_j``, one γ
for all: :mod:`piezo_rt.plant.stage`), ``y_0`` the creep-free output. The number of lags (0-:data:`MAX_LAGS`)
and their time constants are measured on the hold; a creep model is the dict :func:`fit_creep` returns
(``gamma``, ``time_constants_s``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize

from ..jit import kernel
from . import identify_stats as st

SETTLE_S = 0.02                 #: after a ramp, before the hold's samples are used
MAX_LAGS = 2                    #: creep lags the fit tries
FIT_FRACTION = 0.6              #: the structure is chosen on the hold's last 40 %, fitted on its first 60 %
HOLDOUT_GAIN = 0.9              #: one more lag only if the held-out rms falls below this fraction
TAU_MIN_S = 0.01                #: the time constants' lower bound; the upper is TAU_MAX_HOLDS x the hold
TAU_MAX_HOLDS = 20.0
ROUNDS = 4                      #: updates of y_0 (it starts as y)


@kernel
def lag_sum(x, decays, out):
    """``out = Σ_j L_j[x]``: the creep's first-order lags (``c_j ← a_j c_j + (1 - a_j) x``), from rest."""
    for k in range(x.shape[0]):
        out[k] = 0.0
    for j in range(decays.shape[0]):        # lag by lag: out[k] sums them in the same order, for any number
        a = decays[j]
        c = 0.0
        for k in range(x.shape[0]):
            c = a * c + (1.0 - a) * x[k]
            out[k] += c


def creep_lags(taus_s, period_s, x):
    """``Σ_j L_j[x]`` over the time constants ``taus_s`` (the simulator's creep model), from rest."""
    out = np.zeros(len(x))
    taus = np.asarray(taus_s, dtype=float)
    if len(taus):
        lag_sum(np.ascontiguousarray(x, dtype=float), np.exp(-period_s / taus), out)
    return out


def _project(x, y):
    """``y ≈ Y_0 + γ x`` by linear least squares: ``(Y_0, γ)``."""
    if x is None:
        return float(np.mean(y)), 0.0
    xm, ym = x.mean(), y.mean()
    sxx = float(np.sum((x - xm) ** 2))
    gamma = float(np.sum((x - xm) * (y - ym)) / sxx) if sxx > 0 else 0.0
    return float(ym - gamma * xm), gamma


def _fit_lags(y, a, c, n, period_s, hold_s, y0=None):
    """``n`` lags on the samples ``[a, c)`` of ``y``: time constants by bounded least squares with ``Y_0, γ``
    solved linearly inside; ``y_0`` updated :data:`ROUNDS` times. Returns ``(taus, Y_0, γ, y_0)``."""
    y0 = y.copy() if y0 is None else y0
    if n == 0:
        Y0, g = _project(None, y[a:c])
        return np.zeros(0), Y0, g, y0
    lo, hi = math.log(TAU_MIN_S), math.log(TAU_MAX_HOLDS * hold_s)
    starts = [[math.log(t)] for t in (0.05, 0.3, 1.5, 8.0)] if n == 1 else \
        [[math.log(t1), math.log(t2)] for t1, t2 in ((0.05, 1.0), (0.2, 3.0), (0.5, 10.0))]
    taus = None
    for _ in range(ROUNDS):
        def res(lt):
            x = creep_lags(np.exp(lt), period_s, y0[:c])[a:c]
            Y0, g = _project(x, y[a:c])
            return y[a:c] - Y0 - g * x
        best = min((optimize.least_squares(res, np.clip(s, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), method="trf",
                                           max_nfev=60) for s in ([np.log(taus)] if taus is not None else starts)),
                   key=lambda r: r.cost)
        taus = np.exp(best.x)
        lag = creep_lags(taus, period_s, y0[:c])
        Y0, g = _project(lag[a:c], y[a:c])
        y0 = y.copy()
        y0[:c] = y[:c] - g * lag
    return np.sort(taus), Y0, g, y0


def fit_creep(cfg, y_nm, hold):
    """The creep (γ and the time constants) from the hold at the operating point, and the sensor noise from what
    is left.

    On the hold ``y_0`` is constant: least squares of ``y = Y_0 + γ Σ_j L_j[y_0]``, ``y_0 = y - γ Σ_j L_j[y_0]``
    updated from the last fit. The number of lags, 0-:data:`MAX_LAGS`, is chosen on data it was not fitted on:
    each is fitted on the hold's first :data:`FIT_FRACTION` and predicts the rest; one more lag is kept only if
    it lowers that prediction's rms below :data:`HOLDOUT_GAIN` x. The kept number is refitted on the whole hold;
    1-σ of ``Y_0``, γ and the ``τ_j`` from the Jacobian and the residuals (their correlation time counted:
    :func:`~piezo_rt.tools.identify_stats.covariance`). The noise is the residual's rms
    without the AI quantisation's ``LSB²/12``.

    Returns
    -------
    dict
        ``gamma``, ``time_constants_s``, ``lags``, ``sigma`` (``gamma``, ``time_constants_s``, ``noise_nm_rms``),
        ``holdout_rms_nm`` per number of lags, ``y_hold_nm`` (Y_0), ``residual_rms_nm``, ``noise_nm_rms``.
    """
    T = cfg.period_s
    a, b = hold
    a += int(round(SETTLE_S / T))
    y = np.asarray(y_nm, dtype=float)[:b].copy()
    hold_s = (b - a) * T
    c = a + int(FIT_FRACTION * (b - a))
    holdout, kept = {}, None
    for n in range(MAX_LAGS + 1):
        taus, Y0, g, y0 = _fit_lags(y, a, c, n, T, hold_s)
        pred = Y0 + g * creep_lags(taus, T, y0[:b])[c:b] if n else np.full(b - c, Y0)
        holdout[n] = float(np.sqrt(np.mean((y[c:b] - pred) ** 2)))
        if kept is None or holdout[n] < HOLDOUT_GAIN * holdout[kept]:
            kept = n
    taus, Y0, g, y0 = _fit_lags(y, a, b, kept, T, hold_s)
    sig = {"gamma": 0.0, "time_constants_s": []}
    if kept:
        def full(p):
            return y[a:b] - p[0] - p[1] * creep_lags(np.exp(p[2:]), T, y0)[a:b]
        r = optimize.least_squares(full, np.concatenate([[Y0, g], np.log(taus)]), method="trf", max_nfev=20,
                                   x_scale=np.concatenate([[max(abs(Y0), 1.0), 0.01], np.ones(kept)]))
        Y0, g, taus = float(r.x[0]), float(r.x[1]), np.exp(r.x[2:])
        cov = st.covariance(r.jac, r.fun)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        order = np.argsort(taus)
        taus = taus[order]
        sig = {"gamma": float(sd[1]), "time_constants_s": [float(t * s) for t, s in zip(taus, sd[2:][order])]}
        resid = r.fun
    else:
        resid = y[a:b] - Y0
    rms = float(np.sqrt(np.mean(resid ** 2)))
    d = cfg.daq
    lsb_nm = (d.ai_max_v - d.ai_min_v) / 2 ** d.ai_bits * cfg.sensor.nm_per_v if d.ai_bits else 0.0
    noise = math.sqrt(max(rms ** 2 - lsb_nm ** 2 / 12.0, 0.0))
    sig["noise_nm_rms"] = noise / math.sqrt(2 * (b - a))
    good = kept > 0 and g > 0
    return {"gamma": float(g) if good else 0.0, "gamma_fitted": float(g),
            "time_constants_s": [float(t) for t in taus] if good else [], "lags": kept if good else 0,
            "sigma": sig, "holdout_rms_nm": holdout, "y_hold_nm": float(Y0), "residual_rms_nm": rms,
            "noise_nm_rms": noise, "ai_lsb_nm": lsb_nm}


def with_creep(creep, period_s, x):
    """``x + γ Σ_j L_j[x]``: the creep model ``creep`` (:func:`fit_creep`) applied to a creep-free output."""
    g = creep["gamma"]
    return x + g * creep_lags(creep["time_constants_s"], period_s, x) if g > 0 else x


def remove_creep(creep, period_s, y_nm, rounds=3):
    """``y_0`` with ``y = y_0 + γ Σ_j L_j[y_0]`` (the creep model ``creep`` taken out of a record from rest)."""
    y = np.asarray(y_nm, dtype=float)
    y0 = y
    if creep["gamma"] <= 0:
        return y0
    for _ in range(rounds):
        y0 = y - creep["gamma"] * creep_lags(creep["time_constants_s"], period_s, y0)
    return y0
