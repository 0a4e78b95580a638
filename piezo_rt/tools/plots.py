"""PNG figures of the paper's experiments (``piezo-rt experiment NAME --plot DIR``).

:func:`plot` draws, from the result of :mod:`piezo_rt.tools.experiments`:

* ``derivatives``: Fig. 7 (low-pass q = 20π + backward differences) and Fig. 8
  (LTR observer), e, ė, ë, e⃛ over the e_rms window, estimate against the
  band-limited truth the experiment scores against
  (:func:`~piezo_rt.tools.experiments.band_limited_derivatives`);
* ``table1``: Fig. 9, y and y_r over the last two periods (at least 50 ms) of
  the window at 1, 10, 50 and 100 Hz;
* ``table2``: Fig. 10, y and y_m over the window's first second, (a) LTR+SMC,
  (b) PI.

Table 1 and 2 results carry no time series: their closed loops are run again
(deterministic: the same config and seed give the same run and e_rms).

Needs matplotlib (``pip install 'piezo_rt[plot]'``); renders with Agg, never
opens a window.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from .. import config as C
from .. import metrics
from ..control.layout import LAW_LABELS
from ..runtime.offline import Simulation
from . import experiments as E
from . import identify_yaml as iy

MAX_POINTS = 20000          # per plotted line
TRUTH_CLIP = 4.0            # y axis at most this × the truth's peak (an estimate beyond it is noted)
DPI = 120

_DERIV_LABELS = (r"$e$ (nm)", r"$\dot{e}$ (nm/s)", r"$\ddot{e}$ (nm/s$^2$)", r"$\dddot{e}$ (nm/s$^3$)")
_DERIV_NAMES = (r"$e$", r"$\dot{e}$", r"$\ddot{e}$", r"$\dddot{e}$")
_DERIV_UNITS = ("nm", "nm/s", "nm/s²", "nm/s³")


def plot(name, cfg, res, out_dir):
    """Write the figures of experiment ``name`` into ``out_dir`` (created if missing).

    Parameters
    ----------
    name : {"table1", "table2", "derivatives"}
    cfg : piezo_rt.config.Config
        The config the experiment ran with.
    res : dict
        The experiment's result (:func:`piezo_rt.tools.experiments.table1` etc.).
    out_dir : path-like

    Returns
    -------
    list of str
        Paths of the PNG files written.
    """
    _use_agg()
    fn = {"derivatives": _plot_derivatives, "table1": _plot_table1, "table2": _plot_table2}.get(name)
    if fn is None:
        raise ValueError(f"no figures for experiment {name!r}: table1, table2 or derivatives")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [str(p) for p in fn(cfg, res, out)]


# ------------------------------------------------------------------ helpers
def _use_agg():
    import matplotlib
    # Figures are drawn on matplotlib.figure.Figure with the Agg canvas, never
    # through pyplot. Select Agg unless pyplot is already in use (switching
    # then would close the caller's figures).
    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")


def _figure(**kw):
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    fig.savefig(path, dpi=DPI)
    return path


def decimate(t, y, max_points=MAX_POINTS):
    """``(t, y)`` reduced to at most ``max_points`` samples keeping each bucket's min and max.

    The envelope of a noisy line survives (a plain stride would drop its peaks).
    """
    t = np.asarray(t)
    y = np.asarray(y)
    n = len(y)
    if n <= max_points:
        return t, y
    per = math.ceil(n / max(max_points // 2, 1))
    nb = n // per
    head = y[:nb * per].reshape(nb, per)
    base = np.arange(nb) * per
    lo = base + np.argmin(head, axis=1)
    hi = base + np.argmax(head, axis=1)
    idx = np.sort(np.concatenate([lo, hi, np.arange(nb * per, n)]))
    return t[idx], y[idx]


def _line(ax, t, y, **kw):
    td, yd = decimate(t, y)
    return ax.plot(td, yd, **kw)


def _fmt_rms(e):
    return "tripped" if not math.isfinite(e) else f"{e:.1f} nm"


def _law_label(law):
    return LAW_LABELS.get(law, law)


# ------------------------------------------------------------------ Figs. 7-8
def _plot_derivatives(cfg, res, out):
    s = res["_series"]
    t0, t1 = res["window_s"]
    t = np.asarray(s["t_s"])
    m = (t >= t0) & (t < t1)
    truth = E.band_limited_derivatives(np.asarray(s["e_clean_nm"])[m], cfg.period_s,
                                       cfg.experiment.derivatives_band_hz)
    band = cfg.experiment.derivatives_band_hz
    tw = t[m]
    paths = []
    for key, fname, title, color in (
            ("lpf", "fig7_lowpass.png",
             "Fig. 7 — low-pass (q = 20π rad/s) + backward differences", "tab:orange"),
            ("ltr", "fig8_ltr.png",
             f"Fig. 8 — LTR observer (time unit {res.get('observer_time_unit_s', cfg.experiment.derivatives_time_unit_s):g} s)",
             "tab:blue")):
        est = np.asarray(s[key])[m]
        fig = _figure(figsize=(9, 10), layout="constrained")
        axes = fig.subplots(4, 1, sharex=True)
        fig.suptitle(f"{title}\nnoisy 1 Hz tracking error (rms {metrics.e_rms(np.asarray(s['e_nm'])[m]):.1f} nm), "
                     f"truth: noise-free error below {band:g} Hz")
        for k, ax in enumerate(axes):
            err = metrics.e_rms(est[:, k] - truth[:, k])
            _line(ax, tw, est[:, k], color=color, lw=0.7, label=f"estimate (rms error {err:.3g} {_DERIV_UNITS[k]})")
            _line(ax, tw, truth[:, k], color="k", lw=1.2, ls="--", label=f"truth (< {band:g} Hz)")
            ax.set_ylabel(_DERIV_LABELS[k])
            ax.grid(True, alpha=0.3)
            _clip_to_truth(ax, est[:, k], truth[:, k], _DERIV_NAMES[k])
            ax.legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("t (s)")
        axes[-1].set_xlim(t0, t1)
        paths.append(_save(fig, out / fname))
    return paths


def _clip_to_truth(ax, est, truth, name):
    """Keep the truth readable: limit the y axis when the estimate is far larger, and say so."""
    tpk = float(np.max(np.abs(truth))) if len(truth) else 0.0
    epk = float(np.max(np.abs(est))) if len(est) else 0.0
    if tpk > 0 and epk > TRUTH_CLIP * tpk:
        lim = TRUTH_CLIP * tpk
        ax.set_ylim(-lim, lim)
        ax.text(0.01, 0.04, f"axis clipped: estimate {name} reaches |{epk:.3g}|",
                transform=ax.transAxes, fontsize=8, color="tab:red",
                bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"))


# ------------------------------------------------------------------ Fig. 9
def _plot_table1(cfg, res, out):
    t0, t1 = res.get("window_s", E.steady_window(cfg))
    fig = _figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(2, 2).ravel()
    fig.suptitle(f"Fig. 9 — tracking of eq. (25), {_law_label(cfg.controller.law)}, end of the e_rms window")
    amp = res.get("amplitude_nm", 312.5)
    for ax, f in zip(axes, E.PAPER_TABLE1):
        c = E.sine_config(cfg, [f], amp)
        r = Simulation(c).run(E.run_duration(c))
        e = r.e_rms_nm(t0, t1)
        span = min(max(2.0 / f, 0.05), t1 - t0)
        m = r.window(t1 - span, t1)
        _line(ax, r.t_s[m], r.yr_nm[m], color="k", lw=1.2, ls="--", label="$y_r$")
        _line(ax, r.t_s[m], r.y_nm[m], color="tab:blue", lw=0.8, label="$y$")
        ax.set_title(f"{f:g} Hz: $e_{{rms}}$ = {_fmt_rms(e)} "
                     f"(paper {E.PAPER_TABLE1[f]:g} nm)")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("position (nm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    return [_save(fig, out / (f"fig9_tracking_{amp:g}nm.png" if amp != 312.5 else "fig9_tracking.png"))]


# ------------------------------------------------------------------ Fig. 10
def _plot_table2(cfg, res, out):
    t0, t1 = res.get("window_s", E.steady_window(cfg))
    c = E.sine_config(cfg, E.MULTISINE_HZ)
    smc_law = res.get("law", cfg.controller.law)
    fig = _figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    fig.suptitle(f"Fig. 10 — multi-sine $y_m$ ({', '.join(f'{f:g}' for f in E.MULTISINE_HZ)} Hz), "
                 f"first second of the e_rms window")
    te = min(t0 + 1.0, t1)
    for ax, tag, law in zip(axes, ("(a)", "(b)"), (smc_law, "pi")):
        over = {"controller.law": law}
        if law == "pi":
            over["controller.feedforward.enabled"] = False      # the paper's baseline, as table2 runs it
        r = Simulation(C.replace(c, **over)).run(E.run_duration(c))
        e = r.e_rms_nm(t0, t1)
        m = r.window(t0, te)
        _line(ax, r.t_s[m], r.yr_nm[m], color="k", lw=1.2, ls="--", label="$y_m$")
        _line(ax, r.t_s[m], r.y_nm[m], color="tab:blue" if law != "pi" else "tab:red", lw=0.8, label="$y$")
        ax.set_title(f"{tag} {_law_label(law)}: $e_{{rms}}$ = {_fmt_rms(e)} over [{t0:g}, {t1:g}) s")
        ax.set_ylabel("position (nm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    axes[-1].set_xlim(t0, te)
    return [_save(fig, out / "fig10_multisine.png")]


# ------------------------------------------------------------------ piezo-rt identify
def plot_identification(res, out_dir):
    """The figures of ``piezo-rt identify``: ``identify_bode.png`` (measured response and the fitted linear
    part: magnitude, phase, coherence) and ``identify_hysteresis.png`` (the minor and the large loop,
    measured and the fitted model's), into ``out_dir``.

    Parameters
    ----------
    res : dict
        The result of :func:`piezo_rt.tools.identify.identify` (its ``_series``).
    out_dir : path-like

    Returns
    -------
    list of str
    """
    _use_agg()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = res["_series"]
    f, H, coh = np.asarray(s["freqs_hz"]), np.asarray(s["H"]), np.asarray(s["coherence"])
    used = coh >= 0.9
    fd, Hd = np.asarray(s["f_dense_hz"]), np.asarray(s["H_dense"])
    fig = _figure(figsize=(9, 9), layout="constrained")
    ax_m, ax_p, ax_c = fig.subplots(3, 1, sharex=True)
    fig.suptitle(f"identify: {res['backend']} backend, {len(f)} lines, {res['excitation']['amplitude_v_rms']:g} V rms "
                 f"around {res['excitation']['operating_point_v']:g} V\nfit: {iy.modes_text(res)}, "
                 f"small-signal gain {res['small_signal_gain_nm_per_v']:.4g} nm/V, "
                 f"{res['fit_error_db']:.2f} dB / {res['phase_error_deg']:.2f}° rms over {res['lines_used']} lines")
    ax_m.loglog(fd, np.abs(Hd), color="k", lw=1.2, label="model (plant.model.linear_model)")
    ax_m.loglog(f[used], np.abs(H[used]), "o", ms=3.5, color="tab:blue", label="measured, coherence ≥ 0.9")
    ax_m.loglog(f[~used], np.abs(H[~used]), "x", ms=4, color="tab:gray", label="measured, coherence < 0.9")
    ax_m.set_ylabel("|Y/U| (nm/V)")
    ax_m.legend(loc="lower left", fontsize=8)
    ph = np.asarray(s["phase_deg"])
    ax_p.semilogx(fd, np.degrees(np.unwrap(np.angle(Hd))), color="k", lw=1.2)
    ax_p.semilogx(f[used], ph[used], "o", ms=3.5, color="tab:blue")
    ax_p.semilogx(f[~used], ph[~used], "x", ms=4, color="tab:gray")
    ax_p.set_ylabel("phase (°)")
    ax_c.semilogx(f, coh, "o-", ms=3, lw=0.8, color="tab:blue")
    ax_c.axhline(0.9, color="tab:red", lw=0.8, ls="--", label="0.9: used by the fit")
    ax_c.set_ylim(-0.05, 1.05)
    ax_c.set_ylabel("coherence")
    ax_c.set_xlabel("f (Hz)")
    ax_c.legend(loc="lower left", fontsize=8)
    for ax in (ax_m, ax_p, ax_c):
        ax.grid(True, which="both", alpha=0.3)
    paths = [_save(fig, out / "identify_bode.png")]
    fig = _figure(figsize=(11, 5), layout="constrained")
    axes = fig.subplots(1, 2)
    fig.suptitle(f"identify: hysteresis at {res['excitation']['triangle_hz']:g} Hz, model {res['hysteresis_model']} "
                 f"(static gain {res['dc_gain_nm_per_v']:.5g} nm/V)")
    for ax, key, name in ((axes[0], "minor", "minor loop"), (axes[1], "large", "large loop")):
        m, mm = s[key], s[key + "_model"]
        for branch, color in (("down_nm", "tab:blue"), ("up_nm", "tab:orange")):
            ax.plot(m["grid_v"], m[branch], ".", ms=3, color=color, label=f"measured, {branch[:-3]}")
            ax.plot(mm["grid_v"], mm[branch], "-", lw=1.0, color="k")
        ax.plot([], [], "-", color="k", label="model")
        ax.set_title(f"{name}: {m['hysteresis_percent']:.2f} % of {m['span_nm']:.4g} nm "
                     f"(model {mm['hysteresis_percent']:.2f} %)")
        ax.set_xlabel("command (V)")
        ax.set_ylabel("position (nm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    paths.append(_save(fig, out / "identify_hysteresis.png"))
    return [str(p) for p in paths]
