"""Frequency response and the linear fit of ``piezo-rt identify`` (docs/identify.md)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import optimize

from ..errors import ConfigError
from ..plant import model as pm

COHERENCE_MIN = 0.9             #: lines used by the fit (magnitude-squared coherence)
MAX_DELAY = 3                   #: extra AO delay samples the fit tries


def frequency_response(u_v, y_nm, ms, first, periods):
    """The response from the command to the reading at the multi-sine's lines, averaged over ``periods``.

    The slow creep is removed first: a cubic in time (up to ``periods - 1``), fitted to the means of the
    periods (the periodic response has the same mean in each), is subtracted. Then per period ``U_p``, ``Y_p`` (DFT at the lines),
    ``H = Σ Y_p U_p* / Σ |U_p|²`` and the magnitude-squared coherence
    ``|Σ Y_p U_p*|² / (Σ |U_p|² Σ |Y_p|²)`` (the H1 estimate, Pintelon & Schoukens 2012, ch. 2).

    Returns
    -------
    H : ndarray of complex
        nm/V at ``ms.freqs_hz``.
    coherence : ndarray
    """
    N = len(ms.u_v)
    u = np.asarray(u_v[first:first + periods * N], dtype=float)
    y = np.asarray(y_nm[first:first + periods * N], dtype=float)
    # the periodic response has the same mean in every period: the period means follow the creep alone
    centre = (np.arange(periods) + 0.5) * N
    means = y.reshape(periods, N).mean(axis=1)
    trend = np.polyval(np.polyfit(centre, means, min(3, periods - 1)), np.arange(len(y)))
    y = y - trend
    U = np.fft.rfft(u.reshape(periods, N), axis=1)[:, ms.harmonics]
    Y = np.fft.rfft(y.reshape(periods, N), axis=1)[:, ms.harmonics]
    syu = np.sum(Y * U.conj(), axis=0)
    suu = np.sum(np.abs(U) ** 2, axis=0)
    syy = np.sum(np.abs(Y) ** 2, axis=0)
    return syu / suu, np.abs(syu) ** 2 / (suu * syy)


# ====================================================================== linear fit
#: the linear part's parameters, fitted in logarithms
LINEAR_PARAMS = ("gain_nm_per_v", "resonance_hz", "damping_ratio", "amplifier_bandwidth_hz", "sensor_bandwidth_hz")


def trial_config(cfg, gain_nm_per_v, resonance_hz, damping_ratio, amplifier_bandwidth_hz, sensor_bandwidth_hz,
                 extra_delay_samples):
    """``cfg`` with a linear stage of these parameters (hysteresis ``none``, sensor = the calibration), for
    :func:`~piezo_rt.plant.model.linear_model` (unvalidated: a fit's trial point)."""
    st = cfg.stage
    r = dataclasses.replace
    stage = r(st, extra_delay_samples=int(extra_delay_samples),
              amplifier=r(st.amplifier, bandwidth_hz=float(amplifier_bandwidth_hz)),
              piezo=r(st.piezo, nm_per_v=float(gain_nm_per_v) / st.amplifier.gain,
                      hysteresis=r(st.piezo.hysteresis, model="none")),
              mechanics=r(st.mechanics, resonance_hz=float(resonance_hz), damping_ratio=float(damping_ratio)),
              sensor=r(st.sensor, nm_per_v=cfg.sensor.nm_per_v, offset_v=-cfg.sensor.offset_nm / cfg.sensor.nm_per_v,
                       bandwidth_hz=float(sensor_bandwidth_hz)))
    return r(cfg, stage=stage)


def _surrogate(f_hz, x, delay, period_s):
    """The linear part in continuous time: ZOH, ``1 + delay`` samples, two lags, the resonance (fast: the
    multi-start's model; :func:`fit_linear` corrects it to :func:`~piezo_rt.plant.model.linear_model`)."""
    K, fn, z, fa, fs = np.exp(x)
    s = 2j * np.pi * f_hz
    wn = 2 * np.pi * fn
    zoh = (1.0 - np.exp(-s * period_s)) / (s * period_s)
    return (K * np.exp(-s * (1 + delay) * period_s) * zoh / (1 + s / (2 * np.pi * fa)) / (1 + s / (2 * np.pi * fs))
            * wn * wn / (wn * wn + s * s + 2 * z * wn * s))


def _log_residual(Hm, H):
    r = np.log(Hm / H)
    return np.concatenate([r.real, np.angle(np.exp(1j * r.imag))])


def fit_linear(cfg, f_hz, H, coherence):
    """Fit the stage's linear part to the measured response: :func:`~piezo_rt.plant.model.linear_model` of a
    stage with gain, resonance, damping, amplifier and sensor bandwidth and an integer extra AO delay.

    Complex log-error least squares, ``Σ |log H_model - log H|²`` over the lines with coherence >=
    :data:`COHERENCE_MIN` (magnitude in nepers and phase in radians weigh alike). Multi-start over the
    resonance (a log grid and the measured peak) and two dampings at delay 0, and from its two best for each
    delay 1..:data:`MAX_DELAY`, on a fast continuous-time form of the model corrected to ``linear_model`` at
    the start; the best of each delay is then refined on ``linear_model`` itself and the delay with the least
    error kept. The amplifier and the sensor lag are interchangeable in the response: the lower bandwidth is
    assigned to the amplifier.

    Returns
    -------
    dict
        The parameters (:data:`LINEAR_PARAMS`, ``extra_delay_samples``), ``lines_used``, ``cost_per_delay``,
        ``fit_error_db`` (rms of ``20 log10 |H_model / H|``), ``phase_error_deg`` (rms), ``coherence_min``,
        ``model_response`` (at ``f_hz``).
    """
    T = cfg.period_s
    f = np.asarray(f_hz, dtype=float)
    use = np.asarray(coherence) >= COHERENCE_MIN
    if np.count_nonzero(use) < 8:
        raise ConfigError(f"identify: only {np.count_nonzero(use)} lines reached coherence {COHERENCE_MIN}: raise "
                          "identify.amplitude_v or identify.periods, or check the stage and the sensor")
    fu, Hu = f[use], np.asarray(H)[use]
    K0 = float(np.median(np.abs(Hu[:max(3, len(Hu) // 20)])))
    lo = np.log([K0 / 20, f[0], 1e-3, 50.0, 50.0])
    hi = np.log([K0 * 20, 0.5 / T, 5.0, 1e6, 1e6])
    peak = float(fu[np.argmax(np.abs(Hu))])
    starts_fn = sorted(set(np.round(np.geomspace(max(2 * f[0], 50.0), 0.3 / T, 8), 1)) | {round(peak, 1)})

    def model(x, d):
        return pm.linear_model(trial_config(cfg, *np.exp(x), d)).frequency_response(fu)

    def surrogate_fit(x0, d):
        corr = model(x0, d) / _surrogate(fu, x0, d, T)         # the discretisation, nearly constant
        return optimize.least_squares(lambda x: _log_residual(_surrogate(fu, x, d, T) * corr, Hu), x0,
                                      bounds=(lo, hi), method="trf", max_nfev=300)

    # multi-start at delay 0; the other delays start from its two best
    first = sorted((surrogate_fit(np.clip(np.log([K0, fn0, z0, 0.1 / T, 0.3 / T]), lo + 1e-9, hi - 1e-9), 0)
                    for fn0 in starts_fn for z0 in (0.03, 0.3)), key=lambda r: r.cost)
    results = {}
    for d in range(MAX_DELAY + 1):
        best = first[0] if d == 0 else min((surrogate_fit(r.x, d) for r in first[:2]), key=lambda r: r.cost)
        r = surrogate_fit(best.x, d)                          # corrected again at the optimum
        results[d] = optimize.least_squares(lambda x: _log_residual(model(x, d), Hu), r.x, bounds=(lo, hi),
                                            method="trf", max_nfev=60, diff_step=1e-6)
    d = min(results, key=lambda k: results[k].cost)
    x = np.exp(results[d].x)
    p = dict(zip(LINEAR_PARAMS, map(float, x)))
    if p["amplifier_bandwidth_hz"] > p["sensor_bandwidth_hz"]:
        p["amplifier_bandwidth_hz"], p["sensor_bandwidth_hz"] = p["sensor_bandwidth_hz"], p["amplifier_bandwidth_hz"]
    p["extra_delay_samples"] = int(d)
    Hm = pm.linear_model(trial_config(cfg, **p)).frequency_response(f)
    err = np.log(Hm[use] / Hu)
    p.update(lines_used=int(np.count_nonzero(use)),
             cost_per_delay={int(k): float(v.cost) for k, v in results.items()},
             fit_error_db=float(20 / math.log(10) * np.sqrt(np.mean(err.real ** 2))),
             phase_error_deg=float(np.degrees(np.sqrt(np.mean(np.angle(np.exp(1j * err.imag)) ** 2)))),
             coherence_min=float(np.min(np.asarray(coherence)[use])), model_response=Hm)
    return p


# ====================================================================== hysteresis (the triangles)
def group_delay_samples(cfg, linear):
    """The fitted linear part's delay at low frequency, in samples (aligns the slow triangles' input)."""
    f = np.array([0.5, 1.0])
    H = pm.linear_model(trial_config(cfg, **{k: linear[k] for k in (*LINEAR_PARAMS, "extra_delay_samples")})) \
        .frequency_response(f)
    dphi = np.angle(H[1] / H[0])
    return float(-dphi / (2 * np.pi * (f[1] - f[0]) * cfg.period_s))


def phase_on_model_deg(H, H_model):
    """The measured phase unwrapped along the model's: ``∠H_model + wrap(∠(H / H_model))`` (degrees)."""
    ref_ph = np.unwrap(np.angle(H_model))
    return np.degrees(ref_ph + np.angle(H / H_model))
