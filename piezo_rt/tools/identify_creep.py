"""Creep and noise from the hold of ``piezo-rt identify`` (docs/identify.md), and the creep applied to or
taken out of a record."""

from __future__ import annotations

import math

import numpy as np

from ..jit import kernel

SETTLE_S = 0.02                 #: after a ramp, before the hold's samples are used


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


def creep_lags(cfg, x):
    """``Σ_j L_j[x]`` over the config's creep time constants (the simulator's creep model), from rest."""
    taus = np.asarray(cfg.stage.piezo.creep.time_constants_s, dtype=float)
    out = np.zeros(len(x))
    lag_sum(np.ascontiguousarray(x, dtype=float), np.exp(-cfg.period_s / taus), out)
    return out


def fit_creep(cfg, y_nm, hold):
    """The creep factor γ from the hold at the operating point, and the sensor noise from what is left.

    The stage's creep is ``y = y_0 + γ Σ_j L_j[y_0]`` (lags with ``stage.piezo.creep.time_constants_s``, one γ
    for all, :mod:`piezo_rt.plant.stage`), ``y_0`` the creep-free output, constant on the hold. Linear least
    squares of ``y = Y_0 + γ Σ_j L_j[y_0]`` on the hold, ``y_0 = y - γ Σ_j L_j[y_0]`` updated from the last
    γ (it starts as ``y``; three rounds converge, γ ~ 0.01). The noise is the residual's rms without the AI
    quantisation's ``LSB²/12``.

    Returns
    -------
    dict
        ``gamma``, ``y_hold_nm`` (Y_0), ``residual_rms_nm``, ``noise_nm_rms``.
    """
    a, b = hold
    a += int(round(SETTLE_S / cfg.period_s))
    y0 = np.asarray(y_nm, dtype=float)[:b]
    y = y0.copy()
    for _ in range(4):
        lag = creep_lags(cfg, y0)
        x = lag[a:b]
        xm, ym = x.mean(), y[a:b].mean()
        gamma = float(np.sum((x - xm) * (y[a:b] - ym)) / np.sum((x - xm) ** 2))
        y_hold = ym - gamma * xm
        y0 = y - gamma * lag
    res = y[a:b] - y_hold - gamma * x
    rms = float(np.sqrt(np.mean(res ** 2)))
    d = cfg.daq
    lsb_nm = (d.ai_max_v - d.ai_min_v) / 2 ** d.ai_bits * cfg.sensor.nm_per_v if d.ai_bits else 0.0
    noise = math.sqrt(max(rms ** 2 - lsb_nm ** 2 / 12.0, 0.0))
    return {"gamma": max(gamma, 0.0), "gamma_fitted": gamma, "y_hold_nm": float(y_hold),
            "residual_rms_nm": rms, "noise_nm_rms": noise, "ai_lsb_nm": lsb_nm}


def with_creep(cfg, gamma, x):
    """``x + γ Σ_j L_j[x]``: the creep applied to a creep-free output."""
    return x + gamma * creep_lags(cfg, x) if gamma > 0 else x


def remove_creep(cfg, y_nm, gamma, rounds=3):
    """``y_0`` with ``y = y_0 + γ Σ_j L_j[y_0]`` (the fitted creep taken out of a record from rest)."""
    y = np.asarray(y_nm, dtype=float)
    y0 = y
    for _ in range(rounds):
        y0 = y - gamma * creep_lags(cfg, y0)
    return y0
