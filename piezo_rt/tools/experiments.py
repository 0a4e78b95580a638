"""The paper's experiments on the simulated stage: Table 1, Table 2 and the
derivative estimates of Figs. 7-8, with the figures of the stage they ran on.

Every e_rms is taken in steady state: over ``[settle_s, settle_s + window_s)``
of the run (``experiment:`` section; 1 s to 3 s by default, two whole periods
of 1 Hz and whole periods of 10, 50 and 100 Hz).
"""

from __future__ import annotations

import math

import numpy as np

from .. import config as C
from .. import metrics
from ..control import observer as obs
from ..control.baselines import lowpass_difference_step, lowpass_differentiator_design
from ..jit import kernel
from ..plant import stage as stg
from ..runtime.offline import Simulation, clean_position

PAPER_TABLE1 = {1.0: 14.7, 10.0: 25.7, 50.0: 56.8, 100.0: 92.8}   # e_rms, nm (Table 1)
PAPER_TABLE2 = {"smc_e_rms_nm": 97.8, "pi_e_rms_nm": 149.3, "ratio": 0.6579}  # Table 2
MULTISINE_HZ = (1.0, 10.0, 50.0, 100.0)
LPF_Q_RAD_S = 20 * math.pi  # eq. 26: q = 20π


def steady_window(cfg):
    """``(t0, t1)``: the steady-state window of every e_rms, ``[settle_s, settle_s + window_s)`` (s)."""
    t0 = cfg.experiment.settle_s
    return t0, t0 + cfg.experiment.window_s


def run_duration(cfg):
    """Length of an experiment's run: the settling time and the window (s)."""
    return cfg.experiment.settle_s + cfg.experiment.window_s


# ----------------------------------------------------------------- stage figures
def open_loop_response(cfg, u_v, noise=False):
    """AI volts of the simulated stage driven open loop by the command samples ``u_v``."""
    c = cfg if noise else C.replace(cfg, **{"stage.sensor.noise_nm_rms": 0.0})
    model = stg.build(c.stage, c.daq, c.period_s)
    p, s = model.params, model.new_state(c.stage.seed)
    out = np.zeros(len(u_v))
    _drive(p, s, np.ascontiguousarray(u_v, dtype=float), out)
    return out


@kernel
def _drive(p, s, u, out):
    for k in range(u.shape[0]):
        out[k] = stg.stage_clock_edge(p, s)
        stg.stage_write(p, s, u[k])
        stg.stage_advance(p, s)


def hysteresis_percent(cfg, span_nm, freq_hz=1.0):
    """Open-loop hysteresis of the simulated stage, % of the output span.

    Drives the amplifier input with a sine from 0 to the nominal input for
    ``span_nm`` (at ``freq_hz``, noise off), and returns the largest vertical width
    of the last cycle's loop over its output span.
    """
    a = cfg.stage
    nm_per_input_v = a.piezo.nm_per_v * a.amplifier.gain
    u_span = span_nm / nm_per_input_v
    T = cfg.period_s
    n_per = int(round(1.0 / (freq_hz * T)))
    t = np.arange(3 * n_per) * T
    u = 0.5 * u_span * (1 - np.cos(2 * np.pi * freq_hz * t))
    y = open_loop_response(cfg, u) * a.sensor.nm_per_v
    # the response appears two samples later (AO delay + AI edge): align
    u_l, y_l = u[-n_per - 2:-2], y[-n_per:]
    half = n_per // 2
    up_u, up_y = u_l[:half], y_l[:half]
    dn_u, dn_y = u_l[half:][::-1], y_l[half:][::-1]
    grid = np.linspace(u_span * 0.02, u_span * 0.98, 200)
    width = np.max(np.abs(np.interp(grid, up_u, up_y) - np.interp(grid, dn_u, dn_y)))
    return float(100.0 * width / (y_l.max() - y_l.min()))


def stage_figures(cfg):
    """The figures of the simulated stage an experiment ran on (JSON ``stage``)."""
    a = cfg.stage
    d = cfg.daq
    stroke_um = a.piezo.nm_per_v * a.amplifier.gain * cfg.safety.u_max_v / 1000.0
    ai_lsb_nm = (d.ai_max_v - d.ai_min_v) / 2**d.ai_bits * a.sensor.nm_per_v if d.ai_bits else 0.0
    return {
        "hysteresis_percent": round(hysteresis_percent(cfg, metrics.SPAN_NM), 3),
        "hysteresis_full_stroke_percent": round(hysteresis_percent(cfg, stroke_um * 1000.0), 3),
        "noise_nm_rms": a.sensor.noise_nm_rms,
        "ai_lsb_nm": round(ai_lsb_nm, 4),
        "stroke_um": round(stroke_um, 3),
        "resonance_hz": a.mechanics.resonance_hz,
        "damping_ratio": a.mechanics.damping_ratio,
        "amplifier_bandwidth_hz": a.amplifier.bandwidth_hz,
        "sensor_bandwidth_hz": a.sensor.bandwidth_hz,
        "hysteresis_model": a.piezo.hysteresis.model,
        "creep_gamma": a.piezo.creep.gamma,
        "sample_rate_hz": d.sample_rate_hz,
    }


def sine_config(cfg, freqs, amplitude_nm=312.5, **extra):
    """``cfg`` with the eq. (25) reference at ``freqs`` (one: sine, several: the multi-sine y_m).

    ``y_r = A + A sin(2π f t + 1.5π)`` with ``A = amplitude_nm`` (eq. 25: 312.5 nm): offset = amplitude.
    """
    kind = "sine" if len(freqs) == 1 else "multisine"
    return C.replace(cfg, **{"reference.kind": kind, "reference.freqs_hz": list(freqs),
                             "reference.offset_nm": amplitude_nm, "reference.amplitude_nm": amplitude_nm,
                             "reference.phase_rad": 1.5 * math.pi}, **extra)


def run_row(cfg, span_nm):
    """Run ``cfg`` for the experiment's duration; its figures over the steady-state window (one table row)."""
    r = Simulation(cfg).run(run_duration(cfg))
    t0, t1 = steady_window(cfg)
    row = r.judge(t0, t1)
    row["e_percent"] = metrics.e_percent(row["e_rms_nm"], span_nm)
    return r, {k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v) for k, v in row.items()}


# ----------------------------------------------------------------- Table 1
def table1(cfg, amplitude_nm=312.5):
    """e_rms and e_percent of the eq. (25) sine at 1, 10, 50, 100 Hz (Table 1), scaled to ``amplitude_nm``.

    e_percent is e_rms over the span ``2 A`` (the paper's 625 nm at ``A = 312.5``),
    compared with the paper's e_percent at each frequency.
    """
    span = 2.0 * amplitude_nm
    rows = []
    for f, paper in PAPER_TABLE1.items():
        _, row = run_row(sine_config(cfg, [f], amplitude_nm), span)
        row.update(f_hz=f, paper_e_rms_nm=paper, paper_e_percent=round(metrics.e_percent(paper), 2))
        rows.append(row)
    t0, t1 = steady_window(cfg)
    return {"experiment": "table1", "law": cfg.controller.law, "amplitude_nm": amplitude_nm, "span_nm": span,
            "window_s": [t0, t1], "rows": rows,
            "at_or_below_paper": bool(all(x["e_percent"] <= x["paper_e_percent"] for x in rows)),
            "limit_cycle": bool(any(x["limit_cycle"] for x in rows)),
            "stage": stage_figures(cfg)}


# ----------------------------------------------------------------- Table 2
def table2(cfg):
    """The config's law against the PI baseline on the multi-sine y_m (Table 2).

    The PI runs with the config's PI gains and notch filters and, as the paper's
    baseline, without feedforward; a second PI row gives it the config's
    feedforward too.
    """
    c = sine_config(cfg, MULTISINE_HZ)
    law = cfg.controller.law if cfg.controller.law not in ("pi", "open_loop") else "tracking_smc"
    _, smc = run_row(C.replace(c, **{"controller.law": law}), metrics.SPAN_NM)
    _, pi = run_row(C.replace(c, **{"controller.law": "pi", "controller.feedforward.enabled": False}),
                    metrics.SPAN_NM)
    pi_ff = None
    if cfg.controller.feedforward.enabled:
        _, pi_ff = run_row(C.replace(c, **{"controller.law": "pi"}), metrics.SPAN_NM)
    t0, t1 = steady_window(cfg)
    ratio = smc["e_rms_nm"] / pi["e_rms_nm"] if pi["e_rms_nm"] > 0 else math.inf
    return {"experiment": "table2", "law": law, "window_s": [t0, t1], "smc": smc, "pi": pi, "pi_feedforward": pi_ff,
            "smc_e_rms_nm": smc["e_rms_nm"], "pi_e_rms_nm": pi["e_rms_nm"], "ratio": round(ratio, 4),
            "ratio_pi_feedforward": round(smc["e_rms_nm"] / pi_ff["e_rms_nm"], 4) if pi_ff else None,
            "pi_gains": {"kp_v_per_nm": cfg.controller.pi.kp_v_per_nm,
                         "ki_v_per_nm_s": cfg.controller.pi.ki_v_per_nm_s},
            "paper": PAPER_TABLE2, "stage": stage_figures(cfg)}


# ----------------------------------------------------------------- Figs. 7-8
def estimate_derivatives(cfg, e_nm, time_unit_s, xi=None):
    """Estimates of e, ė, ë, e⃛ (nm/s^k) from the sampled error ``e_nm``.

    Returns
    -------
    ltr, lpf : ndarray, shape (n, 4)
        LTR observer (eqs. 16-17, α = 0, ξ = ``xi`` (default the experiment's
        ``derivatives_xi``), in time unit ``time_unit_s``) and the paper's low-pass
        (q = 20π) + backward differences (eq. 26).
    """
    o = cfg.observer
    T = cfg.period_s
    xi = cfg.experiment.derivatives_xi if xi is None else xi
    d = obs.design(4, o.delta, o.mu, xi, time_unit_s, T, alpha=0.0, method=o.method)
    od = obs.pack(d, np.zeros(3))
    b, a = lowpass_differentiator_design(LPF_Q_RAD_S, T, 3)
    ltr = np.zeros((len(e_nm), 4))
    lpf = np.zeros((len(e_nm), 4))
    _estimate(od, np.zeros(obs.ST_SIZE), b, a, np.zeros(len(a) - 1), np.zeros(4), np.zeros(4),
              np.ascontiguousarray(e_nm, dtype=float), T, ltr, lpf)
    ltr /= time_unit_s ** np.arange(4)   # nm/τ^k -> nm/s^k
    return ltr, lpf


@kernel
def _estimate(od, st, b, a, zi, prev, out, e, T, ltr, lpf):
    for k in range(e.shape[0]):
        obs.observer_step(od, st, 0, e[k], 0.0)
        for i in range(4):
            ltr[k, i] = st[obs.ST_EHAT + i]
        lowpass_difference_step(b, a, zi, prev, e[k], T, out)
        for i in range(4):
            lpf[k, i] = out[i]


def band_limited_derivatives(x, period_s, band_hz, orders=4):
    """Derivatives of the periodic signal ``x`` (whole periods) below ``band_hz``.

    Spectral differentiation: FFT, keep the bins below the band, multiply by
    ``(jω)^k``, inverse FFT. Exact for a band-limited periodic signal.

    Returns
    -------
    ndarray, shape (len(x), orders)
    """
    n = len(x)
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(n, period_s)
    X[f > band_hz] = 0.0
    w = 2j * np.pi * f
    return np.stack([np.fft.irfft(X * w**k, n) for k in range(orders)], axis=1)


#: the observer time units τ of the derivatives sweep (s); the config's
#: ``experiment.derivatives_time_unit_s`` is added to them
DERIVATIVES_SWEEP_TAU_S = (0.01, 0.03, 0.1, 0.2, 0.3, 0.5, 1.0, 3.0)


def _derivative_errors(cfg, e_nm, m, truth, tau, xi):
    """Rows of one τ: rms of each estimate's error against ``truth`` over the mask ``m``, and the estimates."""
    ltr, lpf = estimate_derivatives(cfg, e_nm, tau, xi)
    rows = []
    for k in range(4):
        true = truth[:, k]
        row = {"order": k, "true_rms": metrics.e_rms(true),
               "ltr_rms": metrics.e_rms(ltr[m, k] - true), "lpf_rms": metrics.e_rms(lpf[m, k] - true)}
        row["lpf_over_ltr"] = row["lpf_rms"] / row["ltr_rms"] if row["ltr_rms"] > 0 else math.inf
        rows.append(row)
    return rows, ltr, lpf


def derivatives(cfg, taus_s=DERIVATIVES_SWEEP_TAU_S):
    """Fig. 7 against Fig. 8: derivative estimates of the noisy 1 Hz tracking error, over a sweep of τ.

    The error is that of the 1 Hz tracking run (noise on) of the paper's law,
    eq. (27) alone (the config's observer and gains, law ``boundary_layer``,
    no feedforward), as the paper's figures show it. The truth is what
    the simulator knows: the noise-free error (before sensor noise and AI
    quantisation), and its derivatives of its deterministic, periodic part below
    ``experiment.derivatives_band_hz``, by spectral differentiation over the
    window's whole periods. Above that band the noise-free error holds the
    stage's noise-driven jitter and the ringing of each 3 nm AO step, whose
    third derivative (~1e12 nm/s³) no estimator of a 20 kHz sampled signal
    recovers and the control does not need; both estimators are scored against
    the same truth.

    The LTR observer (eqs. 16-17, the paper's δ, μ and ``experiment.derivatives_xi``)
    depends on its time unit τ (``docs/background.md#time-unit``): ``rows`` are
    at the config's ``experiment.derivatives_time_unit_s``, ``sweep`` gives, for
    every τ of ``taus_s`` and the config's, the error ratio low-pass / LTR of each
    derivative order (> 1: LTR is better). ``ltr_better_on_every_order_s`` lists
    the τ at which LTR wins on all four.
    """
    c = sine_config(C.replace(cfg, **{"controller.law": "boundary_layer", "controller.feedforward.enabled": False}),
                    [1.0])
    r = Simulation(c).run(run_duration(c))
    tau = cfg.experiment.derivatives_time_unit_s
    xi = cfg.experiment.derivatives_xi
    t0, t1 = steady_window(c)
    m = r.window(t0, t1)
    e_clean = clean_position(r) - r.yr_nm       # the simulator's noise-free error
    truth = band_limited_derivatives(e_clean[m], cfg.period_s, cfg.experiment.derivatives_band_hz)
    rows, ltr, lpf = _derivative_errors(cfg, r.e_nm, m, truth, tau, xi)
    sweep = []
    for t in sorted(set(taus_s) | {tau}):
        t_rows = rows if t == tau else _derivative_errors(cfg, r.e_nm, m, truth, t, xi)[0]
        d = obs.design(4, cfg.observer.delta, cfg.observer.mu, xi, t, cfg.period_s)
        sweep.append({"time_unit_s": t, "poles_hz": [round(float(np.min(d.poles_hz)), 3),
                                                     round(float(np.max(d.poles_hz)), 3)],
                      "ltr_rms": [x["ltr_rms"] for x in t_rows],
                      "lpf_over_ltr": [x["lpf_over_ltr"] for x in t_rows]})
    d = obs.design(4, cfg.observer.delta, cfg.observer.mu, xi, tau, cfg.period_s)
    return {"experiment": "derivatives", "units": "nm/s^k", "window_s": [t0, t1],
            "observer_time_unit_s": tau, "observer_xi": xi, "observer_poles_hz": sorted(set(np.round(d.poles_hz, 3).tolist())),
            "tracking_time_unit_s": cfg.controller.time_unit_s, "lpf_q_rad_s": LPF_Q_RAD_S,
            "error_rms_nm": metrics.e_rms(r.e_nm[m]), "truth_band_hz": cfg.experiment.derivatives_band_hz,
            "rows": rows, "sweep": sweep,
            "ltr_better_on_every_order_s": [s["time_unit_s"] for s in sweep if min(s["lpf_over_ltr"]) > 1.0],
            "_series": {"t_s": r.t_s, "e_nm": r.e_nm, "e_clean_nm": e_clean, "ltr": ltr, "lpf": lpf}}


# ----------------------------------------------------------------- the learned feedforward (controller.learning)
def synchronous_error(e_nm, samples_per_period):
    """The error averaged over its whole periods (sensor noise averages out): one period, nm."""
    n = int(samples_per_period)
    k = len(e_nm) // n * n
    return np.asarray(e_nm[:k]).reshape(-1, n).mean(axis=0)


def period_errors(record, period_s, t0_s=0.0):
    """RMS of the error of each whole period from ``t0_s`` on (a period of whole samples), nm."""
    n = int(round(period_s / record.cfg.period_s))
    e = record.e_nm[record.window(t0_s)]
    k = len(e) // n * n
    return np.sqrt((e[:k].reshape(-1, n) ** 2).mean(axis=1))


def learning_row(cfg, duration_s=6.0, last_s=1.0):
    """The same periodic run without and with ``controller.learning``: the last second's errors, and the periods.

    Returns the synchronous error's rms (:func:`synchronous_error`) and the raw e_rms of the last ``last_s`` of
    both runs, their ratio, and ``periods_to_settle``: the first whole period whose error has come 90 % of the way
    from the first period's to the final level (the median over the last ``last_s``; None if it did not fall).
    """
    from ..control import layout as cl
    from ..control import reference as ref
    period = ref.period_s(cfg.reference)
    n = int(round(period / cfg.period_s))
    out = {}
    for tag, on in (("without", False), ("with", True)):
        r = Simulation(C.replace(cfg, **{"controller.learning.enabled": on})).run(duration_s)
        m = r.window(duration_s - last_s, duration_s)
        sync = synchronous_error(r.e_nm[m], n)
        out[tag] = {"sync_e_rms_nm": round(float(np.sqrt(np.mean(sync ** 2))), 4),
                    "e_rms_nm": round(r.e_rms_nm(duration_s - last_s, duration_s), 4),
                    "trip": r.tripped, "slew_samples": int(((r.flags & cl.FLAG_SLEW) != 0).sum())}
        if on:
            pe = period_errors(r, period)
            final = float(np.median(pe[-max(1, int(last_s / period)):]))
            done = np.nonzero(pe <= final + 0.1 * (pe[0] - final))[0]
            out["periods_to_settle"] = int(done[0]) if len(done) and pe[0] > final else None
    w, wo = out["with"]["sync_e_rms_nm"], out["without"]["sync_e_rms_nm"]
    out["sync_ratio"] = round(w / wo, 4) if wo > 0 else None
    out["period_s"] = period
    return out


def learning_table(cfg, name, amplitude_nm=312.5, duration_s=6.0):
    """``table1`` (each of its frequencies at ``amplitude_nm``) or ``table2`` (the multi-sine y_m), each row a
    :func:`learning_row`: the last second's synchronous error and e_rms with and without learning."""
    if name == "table1":
        cases = [(f"{f:g} Hz", sine_config(cfg, [f], amplitude_nm)) for f in PAPER_TABLE1]
    else:
        law = cfg.controller.law if cfg.controller.law not in ("pi", "open_loop") else "tracking_smc"
        cases = [("y_m", C.replace(sine_config(cfg, MULTISINE_HZ), **{"controller.law": law}))]
    rows = [dict(learning_row(c, duration_s), label=label) for label, c in cases]
    lc = cfg.controller.learning
    return {"experiment": f"{name} --learning", "amplitude_nm": amplitude_nm if name == "table1" else None,
            "duration_s": duration_s, "window_s": [duration_s - 1.0, duration_s], "rows": rows,
            "learning": {"gain": lc.gain, "cutoff_hz": lc.cutoff_hz, "periods": lc.periods}}
