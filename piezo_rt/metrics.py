"""How a run is judged: e_rms over a window, e_percent of the span (one home for each figure).

Pure NumPy on recorded signals; the experiments, the tuning, the benchmarks and
the daemon's ``status`` all use these functions.
"""

from __future__ import annotations

import warnings

import numpy as np

#: the paper's span: e_percent = e_rms / 625 nm (eq. 25: 312.5 ± 312.5 nm)
SPAN_NM = 625.0
#: above this the command is noise to the stage: the quiet-command rule and the oscillation trip watch it (Hz)
U_HF_HZ = 1000.0
#: the oscillation trip on the error judges it from this frequency up (Hz), and the following-error envelope
#: holds a peak for half its period (docs/safety.md)
E_HF_HZ = 100.0
#: the most a loop that keeps the tuner's bound on the sensitivity (12 dB) makes of the reference's own content
#: above E_HF_HZ: the error's content up to this many times the reference's is its tracking error, explained
E_HF_REFERENCE_GAIN = 4.0
#: chatter: the command's rms above U_HF_HZ (the oscillation trip's signal) above this fraction of
#: safety.max_u_hf_rms_v ...
CHATTER_FRACTION = 0.5
#: ... for longer than this (s): reported in status and the summary (``chatter``)
CHATTER_S = 0.5


def e_rms(e):
    """Root mean square of the error samples ``e`` (nm); NaN for no samples."""
    e = np.asarray(e, dtype=float)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def e_percent(e_rms_nm, span_nm=SPAN_NM):
    """e_rms as a percentage of the span (the paper's e_percent)."""
    return 100.0 * e_rms_nm / span_nm


def window(t_s, t0_s, t1_s=np.inf):
    """Boolean mask of the samples with ``t0_s <= t_s < t1_s``."""
    t_s = np.asarray(t_s)
    return (t_s >= t0_s) & (t_s < t1_s)


# ---- what e_rms hides: slew limiting, the command's high-frequency content, the error's spectrum, limit cycles
#: the limit-cycle rule (docs/safety.md, "What e_rms hides"): a line of the error that the reference does not explain,
#: this large (amplitude, nm), or this fraction of the reference's span if that is larger (the creep and the
#: hysteresis let a large motion's error drift from one period to the next) ...
LC_LINE_NM = 5.0
LC_LINE_FRACTION = 1e-3
#: ... above this frequency (Hz; below it creep and drift) ...
LC_MIN_HZ = 10.0
#: ... and standing this many times above the median of its neighbourhood (a line, not the bump of a
#: lightly damped mode that the sensor's noise drives)
LC_PEAK_RATIO = 10.0
_LC_NEIGHBOURS = 30
#: ... or this fraction of the samples slew-limited
LC_SLEW_FRACTION = 0.01
#: the transient after missed samples is not a limit cycle: this long after each is left out of the verdict (s)
LC_SETTLE_AFTER_LATE_S = 0.02
#: ... and with less than this fraction of the window left to judge, there is no verdict (limit_cycle None)
LC_MIN_JUDGED_FRACTION = 0.5
#: a harmonic of the reference is its own (synchronous) only if it repeats from period to period: the power of
#: its mean over the periods at least this fraction of its mean power (a line 0.1 Hz off the harmonic of a
#: 1 Hz reference turns 36° a period: 0.905 over two periods; a harmonic whose amplitude changes 20 % from one
#: period to the next: 0.992)
LC_COHERENCE = 0.95


def after(mask, period_s, hold_s=LC_SETTLE_AFTER_LATE_S):
    """``mask`` extended ``hold_s`` forward: the samples within ``hold_s`` after any marked one."""
    mask = np.asarray(mask, dtype=bool)
    n = int(round(hold_s / period_s))
    if n <= 0 or not mask.any():
        return mask.copy()
    c = np.cumsum(mask.astype(np.int64))
    shifted = np.concatenate([np.zeros(n, dtype=np.int64), c[:-n]]) if n < c.size else np.zeros_like(c)
    return (c - shifted) > 0


def amplitude_spectrum(x, period_s):
    """``(f_hz, amplitude)`` of ``x`` with its mean removed: Hann window, scaled so a sine's line is its amplitude."""
    x = np.asarray(x, dtype=float)
    if x.size < 4:
        return np.zeros(0), np.zeros(0)
    w = np.hanning(x.size)
    X = np.fft.rfft((x - x.mean()) * w)
    return np.fft.rfftfreq(x.size, period_s), 2.0 * np.abs(X) / w.sum()


def slew_limited_fraction(slewed):
    """Fraction of the samples whose command was slew-limited (``slewed``: one bool per sample)."""
    slewed = np.asarray(slewed, dtype=bool)
    return float(np.mean(slewed)) if slewed.size else 0.0


def u_hf_rms(u, period_s, f_hz=U_HF_HZ):
    """rms (V) of the command's content above ``f_hz`` (default :data:`U_HF_HZ`)."""
    u = np.asarray(u, dtype=float)
    if u.size < 4:
        return 0.0
    U = np.fft.rfft(u - u.mean())
    f = np.fft.rfftfreq(u.size, period_s)
    return float(np.sqrt(2.0 * np.sum(np.abs(U[f > f_hz]) ** 2)) / u.size)


def peak_line(x, period_s, f_min_hz=0.0, peak_ratio=0.0):
    """``(f_hz, amplitude)`` of the largest line of ``x`` above ``f_min_hz``.

    With ``peak_ratio``, only a bin that stands that many times above the median of its
    neighbourhood (``±30`` bins, the window's main lobe left out) counts as a line.
    """
    f, a = amplitude_spectrum(x, period_s)
    m = f > f_min_hz
    if peak_ratio and a.size:
        pad = np.pad(a, _LC_NEIGHBOURS, mode="edge")
        w = np.lib.stride_tricks.sliding_window_view(pad, 2 * _LC_NEIGHBOURS + 1)
        side = np.concatenate([w[:, :_LC_NEIGHBOURS - 2], w[:, _LC_NEIGHBOURS + 3:]], axis=1)
        m &= a >= peak_ratio * np.median(side, axis=1)
    if not np.any(m):
        return 0.0, 0.0
    i = int(np.argmax(np.where(m, a, -1.0)))
    return float(f[i]), float(a[i])


def non_synchronous(e, period_s, reference_period_s, edge=None):
    """The part of the error that does not repeat with the reference.

    The window's whole reference periods are folded, and each harmonic of
    the reference (a line of the per-period spectra) is subtracted where it
    repeats: where the power of its mean over the periods is at least
    :data:`LC_COHERENCE` of its mean power (the tracking error, hysteresis
    harmonics included, changes little from one period to the next). A line
    near a harmonic turns from one period to the next and is kept: 0.1 Hz off
    a harmonic of a 1 Hz reference reads at full amplitude over two periods,
    where subtracting the periods' mean left 31 % of it. Only a line within
    about a twentieth of the reference's frequency of a harmonic, over two
    periods, is taken for the reference's own. The linear trend is removed
    before and after. For a reference without a period or fewer than two periods in the window,
    the error minus its mean and trend. ``edge``: the sample-clock edge of each
    sample (integers; missed edges leave gaps): the periods are folded on the
    clock, and the result lies on the clock's grid with 0 at the missed edges.
    """
    e = np.asarray(e, dtype=float)
    if edge is not None and e.size:
        edge = np.asarray(edge, dtype=np.int64) - int(edge[0])
        grid = np.full(int(edge[-1]) + 1, np.nan)
        grid[edge] = e
        e = grid
    e = _detrend(e)                              # the creep's drift is not a change of the harmonics
    seg = e
    if reference_period_s:
        n_per = int(round(reference_period_s / period_s))
        m = e.size // n_per if n_per > 0 else 0
        if m >= 2:
            seg = e[e.size - m * n_per:].reshape(m, n_per)
            gaps = np.isnan(seg)
            if gaps.any():                       # a missed phase takes the other periods' mean there
                with warnings.catch_warnings():  # a phase missed in every period: NaN, 0 below
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean = np.nan_to_num(np.nanmean(seg, axis=0))
                seg = np.where(gaps, mean, seg)
            X = np.fft.rfft(seg, axis=1)
            P = X.mean(axis=0)
            power = np.mean(np.abs(X) ** 2, axis=0)
            own = np.abs(P) ** 2 >= LC_COHERENCE * power
            own[0] = True                        # each period's mean: the creep's, subtracted
            seg = seg - np.fft.irfft(np.where(own, P, 0.0), n_per)
            seg = np.where(gaps, np.nan, seg).ravel()
    seg = _detrend(seg)
    return np.where(np.isfinite(seg), seg, 0.0)


def _detrend(x):
    """``x`` minus its linear trend, fitted over its finite samples (NaN stays NaN)."""
    ok = np.isfinite(x)
    t = np.arange(x.size)
    if ok.sum() >= 2:
        x = x - np.polyval(np.polyfit(t[ok], x[ok], 1), t)
    return x


def judge(e_nm, u_v, slewed, period_s, reference_period_s=None, disturbed=None, span_nm=0.0, t_s=None):
    """The figures a loop is judged by over a steady-state window (every experiment row and run summary).

    ``disturbed`` marks samples that follow missed clock edges (:func:`after`):
    the verdict leaves them out, the other figures do not. ``span_nm``: the
    reference's peak-to-peak span over the window. ``t_s``: the sample-clock
    time of each sample; with it the reference's periods are folded on the
    clock, so missed edges do not shift them (:func:`non_synchronous`).

    Returns
    -------
    dict
        ``e_rms_nm``, ``e_mean_nm``, ``slew_limited_fraction``, ``u_hf_rms_v``,
        ``error_peak_hz``/``error_peak_nm`` (the error's dominant line),
        ``oscillation_hz``/``oscillation_nm`` (the dominant line of its
        non-synchronous part, :func:`non_synchronous`, standing
        :data:`LC_PEAK_RATIO` above its neighbourhood), and ``limit_cycle``:
        true when more than :data:`LC_SLEW_FRACTION` of the samples are
        slew-limited or the oscillation line exceeds :data:`LC_LINE_NM` or
        :data:`LC_LINE_FRACTION` of ``span_nm``, whichever is larger; None,
        with ``limit_cycle_reason``, when missed edges and what follows them
        leave less than :data:`LC_MIN_JUDGED_FRACTION` of the window's clock
        edges judged (``judged_fraction``).
    """
    e = np.asarray(e_nm, dtype=float)
    slewed = np.asarray(slewed, dtype=bool)
    quiet = np.ones(e.size, dtype=bool) if disturbed is None else ~np.asarray(disturbed, dtype=bool)
    slew = slew_limited_fraction(slewed)
    f_pk, a_pk = peak_line(e, period_s)
    edge = None
    if t_s is not None and len(t_s):
        edge = np.rint((np.asarray(t_s, dtype=float) - t_s[0]) / period_s).astype(np.int64)
    rem = non_synchronous(e, period_s, reference_period_s, edge)
    on_grid = quiet
    if edge is not None and edge.size:            # on the clock's grid: the missed edges are disturbed too
        on_grid = np.zeros(int(edge[-1] - edge[0]) + 1, dtype=bool)
        on_grid[edge - edge[0]] = quiet
    rem = rem * on_grid[on_grid.size - rem.size:]
    f_os, a_os = peak_line(rem, period_s, LC_MIN_HZ, LC_PEAK_RATIO)
    slew_quiet = slew_limited_fraction(slewed[quiet])
    judged = float(np.mean(on_grid)) if on_grid.size else 0.0
    verdict, reason = bool(slew_quiet > LC_SLEW_FRACTION or a_os > max(LC_LINE_NM, LC_LINE_FRACTION * span_nm)), None
    if judged < LC_MIN_JUDGED_FRACTION:
        verdict = None
        reason = (f"missed clock edges and the {LC_SETTLE_AFTER_LATE_S * 1e3:g} ms after each left {100 * judged:.1f} "
                  f"% of the window judged (at least {100 * LC_MIN_JUDGED_FRACTION:g} % needed)")
    return {"e_rms_nm": e_rms(e), "e_mean_nm": float(np.mean(e)) if e.size else float("nan"),
            "slew_limited_fraction": slew, "u_hf_rms_v": u_hf_rms(u_v, period_s),
            "error_peak_hz": f_pk, "error_peak_nm": a_pk, "oscillation_hz": f_os, "oscillation_nm": a_os,
            "limit_cycle": verdict, "limit_cycle_reason": reason, "judged_fraction": judged}
