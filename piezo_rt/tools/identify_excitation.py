"""The excitation of ``piezo-rt identify`` (docs/identify.md): the multi-sine, ramps, triangles, the two
command sequences, and the checks against the safety limits before anything runs."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .. import metrics
from ..control import filters
from ..errors import ConfigError

#: the excitation stays inside these fractions of the safety limits
SLEW_FRACTION = 0.4             #: of safety.slew_v_per_s, the command's largest step per sample
HF_FRACTION = 0.3               #: of safety.max_u_hf_rms_v, the command's rms above 1 kHz (the trip's own filter)
SENSOR_FRACTION = 0.9           #: of the sensor's range above its offset: the large loop's predicted top
GAIN_MARGIN = 1.3               #: the large-signal gain may exceed the secant gain at the operating point by this
RAMP_V_PER_S = 10.0             #: ramps between the parts (raised cosine, peak slope)
MIN_LINES = 50                  #: the multi-sine needs at least this many distinct lines
CREST_ITERATIONS = 300          #: clipping iterations that lower the multi-sine's crest factor below Schroeder's


def line_grid(section, key, f_min_hz, f_max_fraction, lines, sample_rate_hz, min_lines):
    """``lines`` log-spaced lines from ``f_min_hz`` to ``f_max_fraction`` x the sample rate, rounded to multiples
    of ``f_min_hz`` (the spacing: one period is ``1 / f_min_hz``), unique: ``(harmonics, period_samples)``.

    ``section`` names the config section in the errors (``identify``, ``verify``), ``key`` what needs the lines.

    Raises
    ------
    ConfigError
        If fewer than ``min_lines`` distinct lines remain, or the period is not a whole number of samples.
    """
    fs = sample_rate_hz
    n_per = fs / f_min_hz
    if abs(n_per - round(n_per)) > 1e-9 * n_per:
        raise ConfigError(f"{section}.f_min_hz: {f_min_hz} is not allowed: the sample rate ({fs:g} Hz) must be a "
                          "whole multiple of it (one period of the multi-sine is 1 / f_min_hz)")
    n_per = int(round(n_per))
    top = f_max_fraction * fs
    h = np.unique(np.round(np.geomspace(f_min_hz, top, lines) / f_min_hz).astype(np.int64))
    h = h[(h >= 1) & (h < n_per / 2)]
    if len(h) < min_lines:
        raise ConfigError(f"{section}.lines: {lines} is not allowed: {len(h)} distinct lines remain from "
                          f"{f_min_hz:g} to {top:g} Hz in steps of {f_min_hz:g} Hz; {key} needs at least "
                          f"{min_lines} (raise {section}.lines or {section}.f_max_fraction, or lower f_min_hz)")
    return h, n_per


def multisine_lines(cfg):
    """The identification multi-sine's lines (:func:`line_grid` of ``identify:``, at least :data:`MIN_LINES`)."""
    idf = cfg.identify
    return line_grid("identify", "the fit", idf.f_min_hz, idf.f_max_fraction, idf.lines, cfg.daq.sample_rate_hz,
                     MIN_LINES)


def schroeder(harmonics, amplitudes, n_per):
    """One period of ``Σ a_k cos(2π n_k k/N + φ_k)`` with Schroeder's phases for an arbitrary power spectrum,
    ``φ_k = -2π Σ_{l<k} (n_k - n_l) p_l`` (``p`` the power fractions; Schroeder 1970), then clipping
    iterations that keep the amplitudes and lower the crest factor further (Van der Ouderaa et al. 1988)."""
    p = amplitudes ** 2 / np.sum(amplitudes ** 2)
    cum = np.cumsum(p)
    ph = np.zeros(len(harmonics))
    ph[1:] = -2 * np.pi * np.cumsum(np.diff(harmonics) * cum[:-1])
    X = np.zeros(n_per // 2 + 1, dtype=complex)
    X[harmonics] = amplitudes * np.exp(1j * ph)
    u = np.fft.irfft(X, n_per)
    best, best_peak = u, np.max(np.abs(u))
    for _ in range(CREST_ITERATIONS):
        peak = np.max(np.abs(u))
        if peak < best_peak:
            best, best_peak = u, peak
        V = np.fft.rfft(np.clip(u, -0.9 * peak, 0.9 * peak))
        X[harmonics] = amplitudes * np.exp(1j * np.angle(V[harmonics]))
        u = np.fft.irfft(X, n_per)
    return best


def hf_rms_peak(cfg, u_v):
    """The largest rms above 1 kHz the oscillation trip would see on the command ``u_v`` (V).

    The trip's own filter (:func:`piezo_rt.control.filters.highpass` at
    :data:`~piezo_rt.metrics.U_HF_HZ`, exponential window ``safety.u_hf_window_s``).
    """
    return _hf_rms_peak(cfg.period_s, cfg.safety.u_hf_window_s, u_v)


def _hf_rms_peak(period_s, window_s, u_v):
    from scipy import signal
    T = period_s
    b0, b1, b2, a1, a2 = filters.highpass(metrics.U_HF_HZ, T)
    hp = signal.lfilter([b0, b1, b2], [1.0, a1, a2], u_v)
    a = math.exp(-T / window_s)
    ms = signal.lfilter([1.0 - a], [1.0, -a], hp * hp)
    return float(np.sqrt(np.max(ms)))


@dataclass(frozen=True)
class Multisine:
    """One period of the multi-sine (zero mean, V) and its design.

    Attributes
    ----------
    u_v : ndarray
        One period, ``period_samples`` long, rms ``identify.amplitude_v``, starting near 0 V.
    harmonics : ndarray of int
        Its lines as multiples of ``f_min_hz``.
    freqs_hz, amplitudes_v : ndarray
        Line frequencies and amplitudes.
    corner_hz : float
        Above it the line amplitudes fall as 1/f (first order).
    max_step_v, hf_rms_v, crest_factor : float
        Its largest step per sample, the largest rms above 1 kHz the trip sees, peak / rms.
    """

    u_v: np.ndarray
    harmonics: np.ndarray
    freqs_hz: np.ndarray
    amplitudes_v: np.ndarray
    corner_hz: float
    max_step_v: float
    hf_rms_v: float
    crest_factor: float


def multisine(cfg):
    """The multi-sine of ``identify:``: lines (:func:`multisine_lines`), Schroeder phases, total rms
    ``amplitude_v``, line amplitudes ``∝ 1/sqrt(1 + (f/f_c)²)`` with the highest corner ``f_c`` that keeps the
    command's step per sample within :data:`SLEW_FRACTION` of the slew limit and its rms above 1 kHz within
    :data:`HF_FRACTION` of ``safety.max_u_hf_rms_v``.

    The design depends on :func:`design_inputs` only and is cached on them (:func:`design_multisine`): one
    process that identifies again (tests, ``piezo-rt tune``'s procedures) designs it once. Its arrays are
    read-only (shared by every caller).

    Raises
    ------
    ConfigError
        When no corner down to ``f_min_hz`` meets both (``identify.amplitude_v`` too large).
    """
    return design_multisine(*design_inputs(cfg))


def design_inputs(cfg):
    """What :func:`multisine` depends on, as a hashable tuple: ``identify.f_min_hz``, ``f_max_fraction``,
    ``lines``, ``amplitude_v``, ``daq.sample_rate_hz``, ``safety.slew_v_per_s``, ``max_u_hf_rms_v``,
    ``u_hf_window_s``."""
    idf, s = cfg.identify, cfg.safety
    return (float(idf.f_min_hz), float(idf.f_max_fraction), int(idf.lines), float(idf.amplitude_v),
            float(cfg.daq.sample_rate_hz), float(s.slew_v_per_s), float(s.max_u_hf_rms_v), float(s.u_hf_window_s))


@functools.lru_cache(maxsize=16)
def design_multisine(f_min_hz, f_max_fraction, lines, amplitude_v, sample_rate_hz, slew_v_per_s, max_u_hf_rms_v,
                     u_hf_window_s):
    """:func:`multisine` of its inputs (:func:`design_inputs`), cached (``design_multisine.__wrapped__``: not)."""
    h, n_per = line_grid("identify", "the fit", f_min_hz, f_max_fraction, lines, sample_rate_hz, MIN_LINES)
    f = h * f_min_hz
    period_s = 1.0 / sample_rate_hz             # as cfg.period_s
    step_max = SLEW_FRACTION * slew_v_per_s * period_s
    hf_max = HF_FRACTION * max_u_hf_rms_v

    def design(fc):
        a = 1.0 / np.sqrt(1.0 + (f / fc) ** 2)
        u = schroeder(h, a, n_per)
        scale = amplitude_v / np.sqrt(np.mean(u ** 2))
        u, a = u * scale, a * scale
        step = float(np.max(np.abs(np.diff(np.concatenate([u, u[:1]])))))
        return fc, u, a, step, _hf_rms_peak(period_s, u_hf_window_s, np.tile(u, 3))

    def ok(d):
        return d[3] <= step_max and d[4] <= hf_max

    # the highest corner that meets both limits: bisection in log f_c (both grow with f_c)
    lo, hi = math.log(f_min_hz), math.log(4.0 * f[-1])
    best = design(math.exp(hi))
    if not ok(best):
        best = design(math.exp(lo))
        if not ok(best):
            raise ConfigError(f"identify.amplitude_v: {amplitude_v} is not allowed: no multi-sine of that rms "
                              f"keeps its steps within {SLEW_FRACTION:g} x safety.slew_v_per_s and its rms above "
                              f"1 kHz within {HF_FRACTION:g} x safety.max_u_hf_rms_v (V)")
        for _ in range(8):
            d = design(math.exp(0.5 * (lo + hi)))
            lo, hi, best = (0.5 * (lo + hi), hi, d) if ok(d) else (lo, 0.5 * (lo + hi), best)
    fc, u, a, step, hf = best
    u = np.roll(u, -int(np.argmin(np.abs(u))))      # start where the multi-sine is nearest 0 V: no step from the hold
    for x in (u, h, f, a):
        x.setflags(write=False)                     # cached: shared by every caller
    return Multisine(u_v=u, harmonics=h, freqs_hz=f, amplitudes_v=a, corner_hz=float(fc), max_step_v=step,
                     hf_rms_v=hf, crest_factor=float(np.max(np.abs(u)) / amplitude_v))


def ramp(u0_v, u1_v, period_s, rate_v_per_s=RAMP_V_PER_S, min_s=0.05):
    """A raised-cosine move from ``u0_v`` to ``u1_v`` (excluding ``u0_v``, ending on ``u1_v``), peak slope
    ``rate_v_per_s``."""
    d = max(min_s, 0.5 * math.pi * abs(u1_v - u0_v) / rate_v_per_s)
    n = max(2, int(math.ceil(d / period_s)))
    x = np.arange(1, n + 1) / n
    return u0_v + (u1_v - u0_v) * 0.5 * (1.0 - np.cos(np.pi * x))


def triangle(lo_v, hi_v, freq_hz, periods, period_s):
    """``periods`` triangles from ``hi_v`` down to ``lo_v`` and back (starting after ``hi_v``, ending on it)."""
    n = int(round(1.0 / (freq_hz * period_s)))
    half = n // 2
    down = hi_v + (lo_v - hi_v) * np.arange(1, half + 1) / half
    up = lo_v + (hi_v - lo_v) * np.arange(1, n - half + 1) / (n - half)
    return np.tile(np.concatenate([down, up]), periods), n


class Sequence:
    """A command sequence built part by part; ``parts[name] = (first, stop)`` sample indices."""

    def __init__(self):
        self.chunks = [np.zeros(1)]
        self.n = 1
        self.parts = {}

    @property
    def last_v(self):
        return float(self.chunks[-1][-1])

    def add(self, name, u):
        u = np.asarray(u, dtype=float)
        self.parts[name] = (self.n, self.n + len(u))
        self.chunks.append(u)
        self.n += len(u)

    @property
    def u_v(self):
        return np.concatenate(self.chunks)


def first_sequence(cfg, ms):
    """Run 1: ramp to the operating point, hold ``creep_s``, ``periods + 1`` multi-sine periods, ramp to 0 V."""
    idf, T = cfg.identify, cfg.period_s
    seq = Sequence()
    op = idf.operating_point_v
    seq.add("ramp_up", ramp(0.0, op, T))
    seq.add("hold", np.full(int(round(idf.creep_s / T)), op))
    seq.add("multisine", np.tile(op + ms.u_v, idf.periods + 1))
    seq.add("ramp_down", ramp(seq.last_v, 0.0, T))
    return seq


def second_sequence(cfg, minor_v, large_max_v):
    """Run 2: ramp to the operating point, two minor triangles of ``minor_v`` (V) around it, two large ones from
    ``large_min_v`` to ``large_max_v``, ramp to 0 V."""
    idf, T = cfg.identify, cfg.period_s
    op = idf.operating_point_v
    seq = Sequence()
    seq.add("ramp_up", ramp(0.0, op, T))
    seq.add("to_minor", ramp(op, op + 0.5 * minor_v, T, min_s=0.1))
    tri, n = triangle(op - 0.5 * minor_v, op + 0.5 * minor_v, idf.triangle_hz, 2, T)
    seq.add("minor", tri)
    seq.add("to_large", ramp(seq.last_v, large_max_v, T))
    tri, n = triangle(idf.large_min_v, large_max_v, idf.triangle_hz, 2, T)
    seq.add("large", tri)
    seq.add("ramp_down", ramp(seq.last_v, 0.0, T))
    return seq


def check_excitation(cfg, ms):
    """Refuse an excitation outside the safety chain's output limits, before anything runs (ConfigError)."""
    idf, s = cfg.identify, cfg.safety
    op = idf.operating_point_v
    lo, hi = op + float(np.min(ms.u_v)), op + float(np.max(ms.u_v))
    if lo < s.u_min_v or hi > s.u_max_v:
        raise ConfigError(f"identify.operating_point_v/amplitude_v: the multi-sine spans [{lo:.4g}, {hi:.4g}] V, "
                          f"outside safety.u_min_v..u_max_v [{s.u_min_v}, {s.u_max_v}] V")
    if idf.large_min_v < s.u_min_v or idf.large_max_v > s.u_max_v:
        raise ConfigError(f"identify.large_min_v/large_max_v: [{idf.large_min_v}, {idf.large_max_v}] V is not "
                          f"allowed: must lie within safety.u_min_v..u_max_v [{s.u_min_v}, {s.u_max_v}] V")
    if op <= 0.0:
        raise ConfigError(f"identify.operating_point_v: {op} is not allowed: must be > 0 V (the stage's "
                          "positive stroke)")
    step = 2.0 * (idf.large_max_v - idf.large_min_v) * idf.triangle_hz * cfg.period_s
    if step > SLEW_FRACTION * s.slew_v_per_s * cfg.period_s:
        raise ConfigError(f"identify.triangle_hz: {idf.triangle_hz} is not allowed: the large triangle would move "
                          f"{step:.4g} V per sample, more than {SLEW_FRACTION:g} x safety.slew_v_per_s")


def large_loop_top(cfg, creep, small_signal_gain):
    """The large loop's top (V): ``identify.large_max_v``, lowered so that the output stays below
    :data:`SENSOR_FRACTION` of the sensor trip level when the stage's gain above the operating point is up to
    :data:`GAIN_MARGIN` x the larger of the measured secant (hold output / operating point) and the
    small-signal gain."""
    idf, s = cfg.identify, cfg.safety
    op = idf.operating_point_v
    y_op = creep["y_hold_nm"]
    g_up = GAIN_MARGIN * max(y_op / op, small_signal_gain)
    y_limit = cfg.sensor.offset_nm + SENSOR_FRACTION * s.sensor_max_v * cfg.sensor.nm_per_v
    top = min(idf.large_max_v, op + (y_limit - y_op) / g_up)
    if top < idf.large_min_v + 0.5 * (idf.large_max_v - idf.large_min_v) * 0.1 or top <= op:
        raise ConfigError(f"identify.large_max_v: the sensor range allows only {top:.4g} V (the stage reads "
                          f"{y_op:.6g} nm at the operating point {op} V): lower identify.operating_point_v and "
                          "identify.large_min_v")
    return float(top)
