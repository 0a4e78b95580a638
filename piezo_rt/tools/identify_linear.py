"""The linear fit of ``piezo-rt identify`` (docs/identify.md): the structure chosen on held-out lines, then its
parameters with their uncertainties.

The model is :func:`piezo_rt.plant.model.linear_model` of a stage with static gain ``K``, 0, 1 or 2 lightly
damped modes in parallel (``(1 - g) M_1 + g M_2``: a second mode, with an anti-resonance between them when
``0 < g < 1``), 0-2 first-order lags and 0-:data:`MAX_DELAY` samples of extra AO delay. A structure is the
triple ``(modes, lags, delay)``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import optimize

from ..errors import ConfigError
from ..plant import model as pm
from . import identify_stats as st

COHERENCE_MIN = 0.9             #: lines used by the fit (magnitude-squared coherence)
MAX_DELAY = 3                   #: extra AO delay samples the fit tries
MAX_MODES = 2                   #: lightly damped modes the fit tries
MAX_LAGS = 2                    #: first-order lags the fit tries
#: a richer structure is chosen only if its held-out rms error is below this fraction of the simpler one's
HOLDOUT_GAIN = 0.8
MAX_DAMPING = 1.0               #: the first mode's damping ratio bound
MAX_DAMPING_2 = 0.2             #: the second mode's: above it, it is not a lightly damped mode
MODE_SEPARATION = 0.15          #: the second mode at least this far (log ratio) from the first
LAG_MIN_HZ, LAG_MAX_HZ = 50.0, 1e6      #: a lag's bandwidth bounds
DELAY_COST = 4.0                #: delays whose one-mode, two-lag fit costs more than this x the best are not searched


def _names(structure):
    """The fitted parameters of a structure, in order (positive ones fitted in logarithms)."""
    m, n_lags, _ = structure
    names = ["gain_nm_per_v"]
    if m >= 1:
        names += ["resonance_hz", "damping_ratio"]
    if m >= 2:
        names += ["second_resonance_hz", "second_damping_ratio", "second_gain_fraction"]
    names += [f"lag{i}_hz" for i in range(n_lags)]
    return names + ["hysteresis_phase_rad"]


def _is_log(name):
    return name not in ("second_gain_fraction", "hysteresis_phase_rad")


def unpack(x, structure):
    """The parameters of a structure from the fit's vector ``x``: a dict with ``gain_nm_per_v``,
    ``resonance_hz`` (None: no mode), ``damping_ratio``, ``second_resonance_hz`` (None), ``second_damping_ratio``,
    ``second_gain_fraction``, ``amplifier_bandwidth_hz`` (the lower lag; None: none), ``sensor_bandwidth_hz``
    (the higher; None: none), ``extra_delay_samples``, ``hysteresis_phase_rad`` (the constant phase lag of the
    hysteresis at the excitation's amplitude: a nuisance of the fit, not part of the linear stage)."""
    v = {n: (math.exp(xi) if _is_log(n) else float(xi)) for n, xi in zip(_names(structure), x)}
    lags = sorted(v.pop(f"lag{i}_hz") for i in range(structure[1]))
    p = {"gain_nm_per_v": v["gain_nm_per_v"], "resonance_hz": v.get("resonance_hz"),
         "damping_ratio": v.get("damping_ratio"), "second_resonance_hz": v.get("second_resonance_hz"),
         "second_damping_ratio": v.get("second_damping_ratio"),
         "second_gain_fraction": v.get("second_gain_fraction", 0.0),
         "amplifier_bandwidth_hz": lags[0] if lags else None, "sensor_bandwidth_hz": lags[1] if len(lags) > 1 else None,
         "extra_delay_samples": int(structure[2]), "hysteresis_phase_rad": v["hysteresis_phase_rad"]}
    return p


def trial_config(cfg, p):
    """``cfg`` with a linear stage of the parameters ``p`` (:func:`unpack`; hysteresis ``none``, sensor = the
    calibration), for :func:`~piezo_rt.plant.model.linear_model` (unvalidated: a fit's trial point)."""
    st = cfg.stage
    r = dataclasses.replace
    m = st.mechanics
    mech = r(m, resonance_hz=p["resonance_hz"], damping_ratio=p["damping_ratio"] or m.damping_ratio,
             second_resonance_hz=p["second_resonance_hz"],
             second_damping_ratio=p["second_damping_ratio"] or m.second_damping_ratio,
             second_gain_fraction=float(p["second_gain_fraction"] if p["second_resonance_hz"] is not None else 0.0))
    stage = r(st, extra_delay_samples=int(p["extra_delay_samples"]),
              amplifier=r(st.amplifier, bandwidth_hz=p["amplifier_bandwidth_hz"]),
              piezo=r(st.piezo, nm_per_v=float(p["gain_nm_per_v"]) / st.amplifier.gain,
                      hysteresis=r(st.piezo.hysteresis, model="none")),
              mechanics=mech,
              sensor=r(st.sensor, nm_per_v=cfg.sensor.nm_per_v, offset_v=-cfg.sensor.offset_nm / cfg.sensor.nm_per_v,
                       bandwidth_hz=p["sensor_bandwidth_hz"]))
    return r(cfg, stage=stage)


def model_response(cfg, p, f_hz):
    """``linear_model`` of the parameters ``p`` at ``f_hz`` (complex, nm/V)."""
    return pm.linear_model(trial_config(cfg, p)).frequency_response(np.asarray(f_hz, dtype=float))


def _with_phase(cfg, p, f_hz):
    """:func:`model_response` with the hysteresis' constant phase lag (what the fit compares with the lines)."""
    return model_response(cfg, p, f_hz) * np.exp(-1j * p["hysteresis_phase_rad"])


def _mode(s, fn, z):
    wn = 2 * np.pi * fn
    return wn * wn / (wn * wn + s * s + 2 * z * wn * s)


def _surrogate(f_hz, x, structure, period_s):
    """The structure in continuous time: ZOH, ``1 + delay`` samples, the lags, the modes (fast: the searches'
    model; corrected to :func:`~piezo_rt.plant.model.linear_model` by its ratio at the start)."""
    p = unpack(x, structure)
    s = 2j * np.pi * f_hz
    zoh = (1.0 - np.exp(-s * period_s)) / (s * period_s)
    H = p["gain_nm_per_v"] * np.exp(-s * (1 + structure[2]) * period_s) * zoh * np.exp(-1j * p["hysteresis_phase_rad"])
    for fb in (p["amplifier_bandwidth_hz"], p["sensor_bandwidth_hz"]):
        if fb is not None:
            H = H / (1 + s / (2 * np.pi * fb))
    if p["resonance_hz"] is not None:
        m1 = _mode(s, p["resonance_hz"], p["damping_ratio"])
        if p["second_resonance_hz"] is not None:
            g = p["second_gain_fraction"]
            m1 = (1 - g) * m1 + g * _mode(s, p["second_resonance_hz"], p["second_damping_ratio"])
        H = H * m1
    return H


def _log_residual(Hm, H):
    r = np.log(Hm / H)
    return np.concatenate([r.real, np.angle(np.exp(1j * r.imag))])


class _Problem:
    """The measured lines, the bounds and the fits of one identification."""

    def __init__(self, cfg, f, H, K0):
        self.cfg, self.f, self.H, self.T = cfg, f, H, cfg.period_s
        self.K0 = K0
        self.fits = {}

    def bounds(self, structure):
        lo, hi = [], []
        for n in _names(structure):
            b = {"gain_nm_per_v": (self.K0 / 20, self.K0 * 20), "resonance_hz": (self.f[0], 0.5 / self.T),
                 "damping_ratio": (1e-3, MAX_DAMPING), "second_resonance_hz": (self.f[0], 0.5 / self.T),
                 "second_damping_ratio": (1e-3, MAX_DAMPING_2), "second_gain_fraction": (-0.9, 0.9),
                 "hysteresis_phase_rad": (-0.2, 0.2)}.get(
                n, (LAG_MIN_HZ, LAG_MAX_HZ))
            lo.append(math.log(b[0]) if _is_log(n) else b[0])
            hi.append(math.log(b[1]) if _is_log(n) else b[1])
        return np.array(lo), np.array(hi)

    def clip(self, x, structure):
        lo, hi = self.bounds(structure)
        return np.clip(x, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

    def correction(self, x, structure):
        """``linear_model / surrogate`` at ``x``, at every line (the discretisation: nearly constant)."""
        return _with_phase(self.cfg, unpack(x, structure), self.f) / _surrogate(self.f, x, structure, self.T)

    def fit(self, x0, structure, idx=None, corr=None, max_nfev=150):
        """Surrogate least squares on the lines ``idx`` (all: None) from ``x0``."""
        x0 = self.clip(np.asarray(x0, dtype=float), structure)
        corr = self.correction(x0, structure) if corr is None else corr
        idx = np.arange(len(self.f)) if idx is None else idx
        f, H, c = self.f[idx], self.H[idx], corr[idx]
        return optimize.least_squares(lambda x: _log_residual(_surrogate(f, x, structure, self.T) * c, H), x0,
                                      bounds=self.bounds(structure), method="trf", max_nfev=max_nfev)

    def best(self, starts, structure):
        """The best of surrogate fits from ``starts``, corrected again at its optimum."""
        r = min((self.fit(x0, structure) for x0 in starts), key=lambda r: r.cost)
        r = self.fit(r.x, structure)
        self.fits[structure] = r
        return r


def _lag_starts(T, n):
    return [math.log(b) for b in (0.1 / T, 0.3 / T)[:n]]


def _searches(pb, peak_hz):
    """Fits of every structure on all lines, each from starts derived from the simpler ones."""
    T, K0 = pb.T, pb.K0
    grid = sorted(set(np.round(np.geomspace(max(2 * pb.f[0], 50.0), 0.3 / T, 8), 1)) | {round(peak_hz, 1)})
    # one mode, two lags, no delay: multi-start over the resonance and the damping
    one = pb.best([[math.log(K0), math.log(fn), math.log(z), *_lag_starts(T, 2), 0.0] for fn in grid
                   for z in (0.03, 0.3)], (1, 2, 0))
    for d in range(1, MAX_DELAY + 1):
        pb.best([one.x], (1, 2, d))
    # the delays worth a search: one mode and two lags fit them within DELAY_COST x the best one's cost
    best_cost = min(pb.fits[(1, 2, d)].cost for d in range(MAX_DELAY + 1))
    for d in range(MAX_DELAY + 1):
        base = pb.fits[(1, 2, d)]
        if base.cost > DELAY_COST * best_cost:
            continue
        for n_lags in range(MAX_LAGS + 1):
            ph = base.x[-1]
            lags = sorted(base.x[3:-1])[:n_lags]
            if (1, n_lags, d) not in pb.fits:
                pb.best([[*base.x[:3], *lags, ph], [*base.x[:3], *_lag_starts(T, n_lags), ph]], (1, n_lags, d))
            r1 = pb.fits[(1, n_lags, d)]
            # no mode: from the one-mode fit's gain and lags, and from lags alone
            pb.best([[r1.x[0], *r1.x[3:]], [math.log(K0), *_lag_starts(T, n_lags), ph]], (0, n_lags, d))
            # a second mode: where the one-mode fit misses most, either sign of its share
            res = np.abs(np.log(_surrogate(pb.f, r1.x, (1, n_lags, d), T) * pb.correction(r1.x, (1, n_lags, d))
                                / pb.H))
            fn1 = math.exp(r1.x[1])
            far = np.abs(np.log(pb.f / fn1)) > 0.15
            cand = pb.f[far][np.argsort(res[far])[::-1][:3]] if np.any(far) else [2 * fn1]
            pb.best([[*r1.x[:3], math.log(f2), math.log(0.03), g, *r1.x[3:]] for f2 in cand for g in (0.05, -0.05)],
                    (2, n_lags, d))


def offered(pb, structure):
    """Whether the fit of ``structure`` is what it claims: every mode strictly inside its bounds (a damping at
    its bound is a lag, not a lightly damped mode; a resonance at the band's edge is not seen), a second mode
    at least :data:`MODE_SEPARATION` (log ratio) from the first with a share of at least 0.5 %."""
    x = pb.fits[structure].x
    lo, hi = pb.bounds(structure)
    names = _names(structure)
    edge = 1e-3 * (hi - lo)
    for i, n in enumerate(names):
        if n in ("resonance_hz", "damping_ratio", "second_resonance_hz", "second_damping_ratio") and \
                not (lo[i] + edge[i] < x[i] < hi[i] - edge[i]):
            return False
    if structure[0] >= 1 and not (pb.f[0] < math.exp(x[1]) < pb.f[-1]):
        return False
    if structure[0] == 2:
        if abs(x[3] - x[1]) < MODE_SEPARATION or abs(x[5]) < 0.005 or not (pb.f[0] < math.exp(x[3]) < pb.f[-1]):
            return False
    return True


def _holdout_rms(pb, structure):
    """The rms log error (nepers and radians) on lines the fit did not see: two folds, every other line."""
    r = pb.fits[structure]
    corr = pb.correction(r.x, structure)
    n = len(pb.f)
    err = []
    for k in (0, 1):
        fit_idx, test_idx = np.arange(k, n, 2), np.arange(1 - k, n, 2)
        rf = pb.fit(r.x, structure, fit_idx, corr, max_nfev=60)
        err.append(_log_residual(_surrogate(pb.f[test_idx], rf.x, structure, pb.T) * corr[test_idx], pb.H[test_idx]))
    e = np.concatenate(err)
    return float(np.sqrt(np.mean(e ** 2)))


def choose_structure(scores):
    """The structure kept: starting from the simplest (no mode, no lag, no delay), a richer one replaces the
    kept one only when its held-out rms error is below :data:`HOLDOUT_GAIN` x the kept one's. Structures are
    visited by the number of modes, then of lags; among the delays, the least held-out error counts. Only the
    structures :func:`offered` are scored."""
    kept = None
    for m in range(MAX_MODES + 1):
        for n_lags in range(MAX_LAGS + 1):
            cands = [s for s in scores if s[0] == m and s[1] == n_lags]
            if not cands:
                continue
            s = min(cands, key=lambda k: scores[k])
            if kept is None or scores[s] < HOLDOUT_GAIN * scores[kept]:
                kept = s
    # the kept (modes, lags): its best delay by the held-out error
    return min((s for s in scores if s[:2] == kept[:2]), key=lambda k: scores[k])


def _sigmas(r, structure):
    """1-σ of the parameters from the fit's Jacobian and its residuals: ``cov = s² (JᵀJ)⁻¹ τ``,
    ``s² = Σ r² / (n - p)``, ``τ`` the residual's correlation length along the lines
    (:func:`~piezo_rt.tools.identify_stats.correlation_time`); log parameters' σ scaled to the value."""
    J = r.jac
    n, k = J.shape
    s2 = 2 * r.cost / max(n - k, 1)
    half = len(r.fun) // 2           # magnitude residuals along the lines, then the phase's
    tau = max(st.correlation_time(r.fun[:half]), st.correlation_time(r.fun[half:]))
    cov = np.linalg.pinv(J.T @ J) * s2 * tau
    names = _names(structure)
    out, lag_vals, lag_sd = {}, [], []
    for i, name in enumerate(names):
        sd = float(math.sqrt(max(cov[i, i], 0.0)))
        val = math.exp(r.x[i]) if _is_log(name) else float(r.x[i])
        if name == "hysteresis_phase_rad":
            out[name] = sd
        elif name.startswith("lag"):
            lag_vals.append(val)
            lag_sd.append(val * sd)
        else:
            out[name] = val * sd if _is_log(name) else sd
    for key, i in zip(("amplifier_bandwidth_hz", "sensor_bandwidth_hz"), np.argsort(lag_vals)):
        out[key] = lag_sd[i]
    return out


def fit_linear(cfg, f_hz, H, coherence):
    """Fit the stage's linear part to the measured response, its structure chosen on held-out lines.

    Complex log-error least squares, ``Σ |log H_model - log H|²`` over the lines with coherence >=
    :data:`COHERENCE_MIN` (magnitude in nepers and phase in radians weigh alike). Every structure (0-2 modes,
    0-2 lags, 0-:data:`MAX_DELAY` delay samples; the delays whose one-mode, two-lag fit costs within
    :data:`DELAY_COST` x the best) is fitted on a fast continuous-time form of the model corrected to
    ``linear_model`` at the start, with a constant phase lag of the hysteresis as a nuisance; each is scored
    by its rms error on lines it did not see (two folds, every other line, :func:`_holdout_rms`), the structure
    kept by :func:`choose_structure`; it is refined on ``linear_model`` itself over all the lines. The amplifier
    and the sensor lag are interchangeable in the response: the lower bandwidth is the amplifier's.

    Returns
    -------
    dict
        The parameters (:func:`unpack`), ``structure`` (``modes``, ``lags``, ``extra_delay_samples``),
        ``sigma`` (1-σ of each fitted parameter), ``holdout_rms`` (per structure ``"m,l,d"``), ``lines_used``,
        ``fit_error_db`` (rms of ``20 log10 |H_model / H|``), ``phase_error_deg`` (rms, with the hysteresis'
        constant phase lag), ``coherence_min``,
        ``model_response`` (at ``f_hz``).
    """
    f = np.asarray(f_hz, dtype=float)
    use = np.asarray(coherence) >= COHERENCE_MIN
    if np.count_nonzero(use) < 8:
        raise ConfigError(f"identify: only {np.count_nonzero(use)} lines reached coherence {COHERENCE_MIN}: raise "
                          "identify.amplitude_v or identify.periods, or check the stage and the sensor")
    fu, Hu = f[use], np.asarray(H)[use]
    K0 = float(np.median(np.abs(Hu[:max(3, len(Hu) // 20)])))
    pb = _Problem(cfg, fu, Hu, K0)
    _searches(pb, float(fu[np.argmax(np.abs(Hu))]))
    scores = {s: _holdout_rms(pb, s) for s in pb.fits if offered(pb, s)}
    structure = choose_structure(scores)
    p = _refined(cfg, pb, structure, pb.fits[structure].x, f, H, coherence, use)
    p.update(holdout_rms={f"{k[0]},{k[1]},{k[2]}": v for k, v in sorted(scores.items())},
             holdout_rule=f"a richer structure only below {HOLDOUT_GAIN:g} x the simpler one's held-out rms")
    return p


def refit(cfg, f_hz, H, coherence, start):
    """The structure of the fit ``start`` (a :func:`fit_linear` result) fitted again to the response ``H``, from
    ``start``'s parameters, on ``linear_model`` itself over the lines where ``coherence`` >= :data:`COHERENCE_MIN`
    (pass the measurement's: the same lines as ``start``): :func:`fit_linear`'s last step alone, without the
    structure search (the bias's refit, :mod:`piezo_rt.tools.identify_bias`).

    Returns
    -------
    dict
        As :func:`fit_linear`, without ``holdout_rms`` and ``holdout_rule``.
    """
    f = np.asarray(f_hz, dtype=float)
    use = np.asarray(coherence) >= COHERENCE_MIN
    s = start["structure"]
    structure = (s["modes"], s["lags"], s["extra_delay_samples"])
    pb = _Problem(cfg, f[use], np.asarray(H)[use], start["gain_nm_per_v"])
    return _refined(cfg, pb, structure, pack(start, structure), f, H, coherence, use)


def pack(p, structure):
    """The fit's vector of the parameters ``p`` of ``structure`` (:func:`unpack`'s inverse; the lags ascending)."""
    v = dict(p)
    lags = [b for b in (p["amplifier_bandwidth_hz"], p["sensor_bandwidth_hz"]) if b is not None]
    v.update({f"lag{i}_hz": b for i, b in enumerate(lags)})
    return np.array([math.log(v[n]) if _is_log(n) else float(v[n]) for n in _names(structure)])


def _refined(cfg, pb, structure, x0, f, H, coherence, use):
    """The structure refined on ``linear_model`` from ``x0`` over the lines of ``pb``: the parameters, their σ
    and the fit's figures (:func:`figures`), the lower mode first."""
    lo, hi = pb.bounds(structure)
    r = optimize.least_squares(lambda x: _log_residual(_with_phase(cfg, unpack(x, structure), pb.f), pb.H),
                               pb.clip(x0, structure), bounds=(lo, hi), method="trf", max_nfev=60, diff_step=1e-6)
    p = unpack(r.x, structure)
    sigma = _sigmas(r, structure)
    m = p["resonance_hz"]
    if p["second_resonance_hz"] is not None and p["second_resonance_hz"] < m and 0 < 1 - p["second_gain_fraction"] < 1:
        # the lower mode first
        p["resonance_hz"], p["second_resonance_hz"] = p["second_resonance_hz"], m
        p["damping_ratio"], p["second_damping_ratio"] = p["second_damping_ratio"], p["damping_ratio"]
        p["second_gain_fraction"] = 1 - p["second_gain_fraction"]
        for a, b in (("resonance_hz", "second_resonance_hz"), ("damping_ratio", "second_damping_ratio")):
            sigma[a], sigma[b] = sigma[b], sigma[a]
    p.update(structure={"modes": structure[0], "lags": structure[1], "extra_delay_samples": structure[2]},
             sigma=sigma, lines_used=int(np.count_nonzero(use)), **figures(cfg, p, f, H, coherence))
    return p


def figures(cfg, p, f_hz, H, coherence):
    """How the linear part ``p`` (:func:`unpack`) matches the response ``H`` over the lines with ``coherence`` >=
    :data:`COHERENCE_MIN`: ``fit_error_db`` (rms of ``20 log10 |H_model / H|``), ``phase_error_deg`` (rms, with
    ``p``'s hysteresis phase lag, as fitted), ``coherence_min``, ``model_response`` (at every line)."""
    use = np.asarray(coherence) >= COHERENCE_MIN
    Hm = model_response(cfg, p, f_hz)
    return {**error_figures(Hm * np.exp(-1j * p["hysteresis_phase_rad"]), H, coherence),
            "coherence_min": float(np.min(np.asarray(coherence)[use])), "model_response": Hm}


def error_figures(H_model, H, coherence):
    """``fit_error_db`` (rms of ``20 log10 |H_model / H|``) and ``phase_error_deg`` (rms of the phase of
    ``H_model / H``) over the lines with ``coherence`` >= :data:`COHERENCE_MIN`."""
    use = np.asarray(coherence) >= COHERENCE_MIN
    err = np.log(np.asarray(H_model)[use] / np.asarray(H)[use])
    return {"fit_error_db": float(20 / math.log(10) * np.sqrt(np.mean(err.real ** 2))),
            "phase_error_deg": float(np.degrees(np.sqrt(np.mean(np.angle(np.exp(1j * err.imag)) ** 2))))}


def group_delay_samples(cfg, linear):
    """The fitted linear part's delay at low frequency, in samples (aligns the slow triangles' input)."""
    f = np.array([0.5, 1.0])
    H = model_response(cfg, linear, f)
    dphi = np.angle(H[1] / H[0])
    return float(-dphi / (2 * np.pi * (f[1] - f[0]) * cfg.period_s))
