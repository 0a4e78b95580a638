"""``piezo-rt identify``: measure the stage in open loop and fit a ``stage:`` model to it (docs/identify.md).

Two runs of the hard loop (:mod:`piezo_rt.runtime.loop`) on the configured
backend, law ``open_loop`` (the reference is the command), the whole safety
chain active:

1. ramp to ``identify.operating_point_v``, hold ``creep_s`` (creep), a
   periodic multi-sine around the operating point (frequency response and
   coherence), ramp to 0 V;
2. ramp to the operating point, two minor triangles of ``minor_span_nm``
   (sized by the small-signal gain of run 1), two large triangles from
   ``large_min_v`` to ``large_max_v`` (hysteresis), ramp to 0 V.

Fits, in the config's own ``stage:`` schema: the linear part with
:func:`piezo_rt.plant.model.linear_model` as the model (complex log-error
least squares), the hysteresis (Prandtl-Ishlinskii by NNLS and Bouc-Wen, the
better kept), the creep factor γ and the sensor noise. :func:`identify` returns
everything; :func:`model_yaml` writes the config fragment.
"""

from __future__ import annotations

import dataclasses
import math
import time
import typing
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from .. import config as C
from .. import metrics
from .. import yamlio
from ..control import controller as ctl_
from ..control import filters
from ..control import layout as cl
from ..control import reference as ref
from ..control import safety
from ..errors import ConfigError, SafetyTrip
from ..hysteresis import play
from ..jit import kernel
from ..plant import model as pm
from ..runtime import layout as rl
from ..runtime import loop as L
from ..runtime.ring import Ring

#: the excitation stays inside these fractions of the safety limits
SLEW_FRACTION = 0.4             #: of safety.slew_v_per_s, the command's largest step per sample
HF_FRACTION = 0.3               #: of safety.max_u_hf_rms_v, the command's rms above 1 kHz (the trip's own filter)
SENSOR_FRACTION = 0.9           #: of the sensor's range above its offset: the large loop's predicted top
GAIN_MARGIN = 1.3               #: the large-signal gain may exceed the secant gain at the operating point by this
RAMP_V_PER_S = 10.0             #: ramps between the parts (raised cosine, peak slope)
SETTLE_S = 0.02                 #: after a ramp, before the hold's samples are used
MIN_LINES = 50                  #: the multi-sine needs at least this many distinct lines
COHERENCE_MIN = 0.9             #: lines used by the fit (magnitude-squared coherence)
MAX_DELAY = 3                   #: extra AO delay samples the fit tries
PLAY_OPERATORS = 16             #: thresholds of the Prandtl-Ishlinskii grid (plus the linear operator)
FIT_EVERY = 4                   #: the hysteresis fits' residuals on every 4th sample (the triangles are slow)
CREST_ITERATIONS = 300          #: clipping iterations that lower the multi-sine's crest factor below Schroeder's


# ====================================================================== excitation
def multisine_lines(cfg):
    """The multi-sine's lines: ``lines`` log-spaced from ``f_min_hz`` to ``f_max_fraction`` x the sample rate,
    rounded to multiples of ``f_min_hz`` (the spacing: one period is ``1 / f_min_hz``), unique.

    Returns
    -------
    harmonics : ndarray of int
        Line numbers (multiples of ``f_min_hz``).
    period_samples : int

    Raises
    ------
    ConfigError
        If fewer than :data:`MIN_LINES` distinct lines remain, or the period is not a whole number of samples.
    """
    idf = cfg.identify
    fs = cfg.daq.sample_rate_hz
    n_per = fs / idf.f_min_hz
    if abs(n_per - round(n_per)) > 1e-9 * n_per:
        raise ConfigError(f"identify.f_min_hz: {idf.f_min_hz} is not allowed: the sample rate ({fs:g} Hz) must be a "
                          "whole multiple of it (one period of the multi-sine is 1 / f_min_hz)")
    n_per = int(round(n_per))
    top = idf.f_max_fraction * fs
    h = np.unique(np.round(np.geomspace(idf.f_min_hz, top, idf.lines) / idf.f_min_hz).astype(np.int64))
    h = h[(h >= 1) & (h < n_per / 2)]
    if len(h) < MIN_LINES:
        raise ConfigError(f"identify.lines: {idf.lines} is not allowed: {len(h)} distinct lines remain from "
                          f"{idf.f_min_hz:g} to {top:g} Hz in steps of {idf.f_min_hz:g} Hz; the fit needs at least "
                          f"{MIN_LINES} (raise identify.lines or identify.f_max_fraction, or lower f_min_hz)")
    return h, n_per


def _schroeder(harmonics, amplitudes, n_per):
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
    from scipy import signal
    T = cfg.period_s
    b0, b1, b2, a1, a2 = filters.highpass(metrics.U_HF_HZ, T)
    hp = signal.lfilter([b0, b1, b2], [1.0, a1, a2], u_v)
    a = math.exp(-T / cfg.safety.u_hf_window_s)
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

    Raises
    ------
    ConfigError
        When no corner down to ``f_min_hz`` meets both (``identify.amplitude_v`` too large).
    """
    idf, s = cfg.identify, cfg.safety
    h, n_per = multisine_lines(cfg)
    f = h * idf.f_min_hz
    step_max = SLEW_FRACTION * s.slew_v_per_s * cfg.period_s
    hf_max = HF_FRACTION * s.max_u_hf_rms_v

    def design(fc):
        a = 1.0 / np.sqrt(1.0 + (f / fc) ** 2)
        u = _schroeder(h, a, n_per)
        scale = idf.amplitude_v / np.sqrt(np.mean(u ** 2))
        u, a = u * scale, a * scale
        step = float(np.max(np.abs(np.diff(np.concatenate([u, u[:1]])))))
        return fc, u, a, step, hf_rms_peak(cfg, np.tile(u, 3))

    def ok(d):
        return d[3] <= step_max and d[4] <= hf_max

    # the highest corner that meets both limits: bisection in log f_c (both grow with f_c)
    lo, hi = math.log(idf.f_min_hz), math.log(4.0 * f[-1])
    best = design(math.exp(hi))
    if not ok(best):
        best = design(math.exp(lo))
        if not ok(best):
            raise ConfigError(f"identify.amplitude_v: {idf.amplitude_v} is not allowed: no multi-sine of that rms "
                              f"keeps its steps within {SLEW_FRACTION:g} x safety.slew_v_per_s and its rms above "
                              f"1 kHz within {HF_FRACTION:g} x safety.max_u_hf_rms_v (V)")
        for _ in range(8):
            d = design(math.exp(0.5 * (lo + hi)))
            lo, hi, best = (0.5 * (lo + hi), hi, d) if ok(d) else (lo, 0.5 * (lo + hi), best)
    fc, u, a, step, hf = best
    u = np.roll(u, -int(np.argmin(np.abs(u))))      # start where the multi-sine is nearest 0 V: no step from the hold
    return Multisine(u_v=u, harmonics=h, freqs_hz=f, amplitudes_v=a, corner_hz=float(fc), max_step_v=step,
                     hf_rms_v=hf, crest_factor=float(np.max(np.abs(u)) / idf.amplitude_v))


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


# ====================================================================== running
def open_loop_config(cfg):
    """``cfg`` set up to play a command sequence: law ``open_loop``, reference ``file`` at the sample rate
    (amplitude 1, offset 0: the samples are the command in V), no feedforward; the safety chain as configured."""
    return C.replace(cfg, **{
        "controller.law": "open_loop", "controller.feedforward.enabled": False,
        "reference.kind": "file", "reference.file": "identify", "reference.file_rate_hz": cfg.daq.sample_rate_hz,
        "reference.amplitude_nm": 1.0, "reference.offset_nm": 0.0, "reference.slew_nm_s": 1e12})


@dataclass
class Recording:
    """What the hard loop recorded while playing a sequence, on the clock's sample grid.

    Attributes
    ----------
    u_v, y_nm : ndarray
        The command written (after the safety chain) and the calibrated sensor reading, one per clock edge
        (edges the loop missed: command held, reading interpolated).
    flags : ndarray of int
        Telemetry flags per edge.
    figures : dict
        The run's figures: ``trip`` (None: none), ``samples``, ``late``, ``missed``, ``slew_limited``,
        ``clamped``, ``u_hf_rms_max_v`` (the oscillation trip's largest), ``duration_s``.
    """

    u_v: np.ndarray
    y_nm: np.ndarray
    flags: np.ndarray
    figures: dict


def _on_grid(rows, n, period_s):
    """Telemetry rows onto the clock's edge grid of ``n`` edges."""
    edge = np.rint(rows[:, rl.F_T_S] / period_s).astype(np.int64)
    keep = (edge >= 0) & (edge < n)
    edge, rows = edge[keep], rows[keep]
    u = np.zeros(n)
    y = np.full(n, np.nan)
    flags = np.zeros(n, dtype=np.int64)
    u[edge], y[edge] = rows[:, rl.F_U_V], rows[:, rl.F_Y_NM]
    flags[edge] = rows[:, rl.F_FLAGS].astype(np.int64)
    have = np.zeros(n, dtype=bool)
    have[edge] = True
    if not have.all():
        idx = np.maximum.accumulate(np.where(have, np.arange(n), 0))
        u = u[idx]
        ok = have & np.isfinite(y)
        y = np.interp(np.arange(n), np.nonzero(ok)[0], y[ok])
    return u, y, flags


def _figures(ctl, st, flags, period_s):
    trip = int(ctl[rl.C_TRIP])
    return {"trip": None if trip in cl.TRIPS_NORMAL else cl.TRIP_NAMES.get(trip, f"trip {trip}"),
            "trip_code": trip, "samples": int(ctl[rl.C_SAMPLES]), "late": int(ctl[rl.C_LATE]),
            "missed": int(ctl[rl.C_MISSED]), "slew_limited": int(np.count_nonzero(flags & cl.FLAG_SLEW)),
            "clamped": int(np.count_nonzero(flags & cl.FLAG_CLAMPED)),
            "u_hf_rms_max_v": float(st[rl.T_UHF_MAX_V]), "duration_s": int(ctl[rl.C_EDGES]) * period_s}


def play_sequence(cfg, u_v):
    """Play the command sequence ``u_v`` (V, one per sample) through the hard loop on the configured backend.

    ``daq.backend: sim``: :class:`~piezo_rt.runtime.loop.SimulatedRun` on the virtual clock (a fresh stage at
    rest). ``daqmx``: :func:`~piezo_rt.runtime.loop.make_backend` and :func:`~piezo_rt.runtime.loop.run` with a
    telemetry ring for the whole sequence, the backend closed in any case; the caller holds the device lock
    (:class:`DeviceLockFor`) and SIGINT/SIGTERM ramp the output to 0 V. The loop ramps to 0 V at the end
    (the sequence already ends there) and on a trip.

    Returns
    -------
    Recording

    Raises
    ------
    SafetyTrip
        When the safety chain stopped the run (the output ramped to 0 V).
    """
    c = open_loop_config(cfg)
    T = c.period_s
    n = len(u_v)
    samples = np.ascontiguousarray(u_v, dtype=float)
    cap = n + int(c.safety.ramp_down_s / T) + 1024
    ring = Ring(cap)
    if c.daq.backend == "sim":
        run = L.SimulatedRun(C.replace(c, **{"daq.clock": "virtual"}), n, ring=ring, samples=samples)
        run.ctl[rl.C_BACKPRESSURE] = 0
        run()
        ctl, st = run.ctl, run.st
    else:
        ctl, st = _run_daqmx(c, n, samples, ring)
    rows = ring.data[:int(ring.idx[rl.I_WRITTEN])]
    u, y, flags = _on_grid(rows, n, T)
    fig = _figures(ctl, st, flags, T)
    if fig["trip"] is not None:
        raise SafetyTrip(f"identify: the safety chain tripped ({fig['trip']}) at t = "
                         f"{int(ctl[rl.C_RAMP_START]) * T:.4f} s of a {n * T:.3f} s sequence; the output ramped "
                         "to 0 V")
    return Recording(u_v=u, y_nm=y, flags=flags, figures=fig)


class DeviceLockFor:
    """The device lock for the configured backend, as the daemon takes it (a no-op for the sim backend, whose
    virtual-clock stage is private to this process)."""

    def __init__(self, cfg):
        self.lock = None
        if cfg.daq.backend == "daqmx":
            from ..daemon.lock import device_lock
            self.lock = device_lock(cfg.daq)          # the daemon's: machine-wide, by the device's identity

    def __enter__(self):
        if self.lock is not None:
            self.lock.acquire()
        return self

    def __exit__(self, *exc):
        if self.lock is not None:
            self.lock.release()


def _run_in_thread(ctl, fn):
    """Run the compiled loop ``fn`` in a thread (it holds no GIL) while this one waits: SIGINT and SIGTERM
    then ask the loop to ramp to 0 V (``C_STOP``, as the daemon does) instead of leaving the output where
    it is. Exceptions of ``fn`` are raised here."""
    import signal
    import threading
    box = []

    def target():
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread
            box.append(exc)

    def on_signal(signum, frame):
        if ctl[rl.C_STOP] == 0:
            ctl[rl.C_STOP] = cl.TRIP_SIGNAL

    main = threading.current_thread() is threading.main_thread()
    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        t = threading.Thread(target=target, name="piezo-rt-identify-loop", daemon=True)
        t.start()
        while t.is_alive():
            t.join(0.05)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if box:
        raise box[0]


def _run_daqmx(c, n, samples, ring):
    """The hard loop on the NI-DAQmx backend (the caller holds the device lock: :class:`DeviceLockFor`)."""
    from ..errors import DriverError
    backend = None
    try:
        od = ctl_.design_vector(c)
        lp = ctl_.loop_params(c)
        rp, rs, smp = ref.arrays(c.reference, c.period_s, samples=samples)
        cs, ss = ctl_.new_state(), safety.new_state(lp)
        ctl, st, hist, tbuf = L.new_control()
        ctl[rl.C_MAX_SAMPLES] = n
        ctl[rl.C_TELEMETRY] = 1
        backend = L.make_backend(c)
        kind, bi, bf = backend.open()
        backend.start_clock()
        _run_in_thread(ctl, lambda: L.run(kind, bi, bf, lp, od, rp, rs, smp, cs, ss, ctl, st, lp.copy(), rp.copy(),
                                          ring.data, ring.idx, hist, tbuf))
        if int(ctl[rl.C_TRIP]) == cl.TRIP_SIGNAL:
            raise KeyboardInterrupt("identify: stopped by a signal; the output ramped to 0 V")
        if int(ctl[rl.C_TRIP]) == cl.TRIP_DAQ:
            from ..runtime.daqmx import describe_status
            raise DriverError(f"identify: {describe_status(int(ctl[rl.C_TRIP_STATUS]))}")
        if ctl[rl.C_STATE] != rl.STATE_STOPPED or st[rl.T_U_V] != 0.0 or not ctl[rl.C_LAST_WRITE_OK]:
            backend.write_zero_on_demand()
        return ctl, st
    except BaseException:
        if backend is not None:
            try:
                backend.write_zero_on_demand()
            except Exception:  # noqa: BLE001 - the first error is the one to report
                pass
        raise
    finally:
        if backend is not None:
            backend.close()


# ====================================================================== creep and noise (the hold)
@kernel
def _lags(x, decays, out):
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
    _lags(np.ascontiguousarray(x, dtype=float), np.exp(-cfg.period_s / taus), out)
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


# ====================================================================== frequency response (the multi-sine)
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


def piezo_volts(cfg, u_v, delay_samples):
    """The piezo voltage the command ``u_v`` makes: ``amplifier.gain x u``, delayed by ``delay_samples``."""
    k = np.arange(len(u_v), dtype=float)
    return cfg.stage.amplifier.gain * np.interp(k - delay_samples, k, u_v, left=0.0)


@kernel
def _plays(v, thresholds, out):
    """Play operators of ``thresholds`` on ``v`` from rest (0), one column each."""
    m = thresholds.shape[0]
    for j in range(m):
        y = 0.0
        r = thresholds[j]
        for k in range(v.shape[0]):
            y = play(v[k], y, r)
            out[k, j] = y


@kernel
def _bouc_wen(v, alpha, b, g, out):
    """``v - h'`` of Bouc-Wen, ``dh' = α dv - B |dv| h' - Γ dv |h'|`` (``h' = h / d_p``, ``α = A / d_p``), from
    rest (the creep is applied after, :func:`_lags`)."""
    h = 0.0
    prev = 0.0
    for k in range(v.shape[0]):
        dv = v[k] - prev
        prev = v[k]
        h += alpha * dv - b * abs(dv) * h - g * dv * abs(h)
        out[k] = v[k] - h


def threshold_grid(v_minor_span, v_large_span, n=PLAY_OPERATORS):
    """The Prandtl-Ishlinskii thresholds tried (piezo V): log-spaced from a twentieth of the minor loop's span to
    the large loop's half span, and one beyond (its operator only moves on the virgin rise)."""
    lo = max(v_minor_span / 20.0, 1e-3)
    hi = max(0.5 * v_large_span, 2 * lo)
    return np.concatenate([np.geomspace(lo, hi, n - 1), [1.5 * hi]])


def _with_creep(cfg, gamma, x):
    """``x + γ Σ_j L_j[x]``: the creep applied to a creep-free output."""
    return x + gamma * creep_lags(cfg, x) if gamma > 0 else x


def _wrms(weights, r):
    return float(np.sqrt(np.sum(weights * r * r) / np.sum(weights)))


def fit_prandtl_ishlinskii(cfg, v, y_nm, weights, gamma, thresholds, every=FIT_EVERY):
    """Prandtl-Ishlinskii weights by non-negative least squares: ``y = Σ θ_i (1 + γ S)[play_{r_i}(v)]``
    (``r_0 = 0``: the linear operator; ``S`` the creep lags), on every ``every``-th sample.

    Returns
    -------
    dict
        ``nm_per_v`` (``Σ θ``: the slope with every operator moving, nm per piezo V), ``linear_weight`` and
        ``weights`` (``θ / Σ θ``), ``thresholds_v``, ``fit_nm`` (the model's output), ``residual_rms_nm``
        (weighted as the fit).
    """
    r = np.concatenate([[0.0], thresholds])
    P = np.zeros((len(v), len(r)))
    _plays(np.ascontiguousarray(v), r, P)
    Q = np.column_stack([_with_creep(cfg, gamma, P[:, j]) for j in range(len(r))])
    sw = np.sqrt(weights[::every])
    scale = np.max(np.abs(Q), axis=0) + 1e-300
    theta, _ = optimize.nnls((Q[::every] / scale) * sw[:, None], y_nm[::every] * sw, maxiter=50 * len(r))
    theta = theta / scale
    fit = np.sum(Q * theta, axis=1)
    total = float(np.sum(theta))
    keep = theta[1:] > 1e-9 * total
    return {"model": "prandtl_ishlinskii", "nm_per_v": total, "linear_weight": float(theta[0] / total),
            "thresholds_v": [float(x) for x in thresholds[keep]],
            "weights": [float(x) for x in theta[1:][keep] / total], "fit_nm": fit,
            "residual_rms_nm": _wrms(weights, y_nm - fit)}


def fit_bouc_wen(cfg, v, y_nm, weights, gamma, every=FIT_EVERY):
    """Bouc-Wen (n = 1) with ``d_p`` fixed at the config's: ``y = c (1 + γ S)[v - h/d_p]``. The output depends
    on A only through ``A/d_p`` (h scales with A), so ``c`` (nm per piezo V), ``A/d_p``, B and Γ are fitted:
    ``c`` by linear least squares inside, the others by bounded nonlinear least squares from the best two
    points of a grid (the model runs on every sample, the residual on every ``every``-th).

    Returns
    -------
    dict
        ``nm_per_v`` (c), ``bw_a`` (``A/d_p x d_p``), ``bw_b``, ``bw_gamma``, ``bw_dp``, ``fit_nm``,
        ``residual_rms_nm``.
    """
    v = np.ascontiguousarray(v, dtype=float)
    taus = np.asarray(cfg.stage.piezo.creep.time_constants_s, dtype=float)
    decays = np.exp(-cfg.period_s / taus)
    w = weights[::every]
    yd = y_nm[::every]
    x = np.zeros(len(v))
    lags = np.zeros(len(v))

    def shape(p):
        """``(1 + γ S)[v - h']``: Bouc-Wen, then the creep lags ``S``."""
        _bouc_wen(v, float(p[0]), float(p[1]), float(p[2]), x)
        _lags(x, decays, lags)
        return x + gamma * lags

    def scaled(p):
        s = shape(p)[::every]
        return float(np.sum(w * s * yd) / np.sum(w * s * s)) * s

    def res(p):
        return np.sqrt(w) * (scaled(p) - yd)

    lo, hi = np.array([0.0, 0.0, -1.0]), np.array([0.99, 1.0, 1.0])
    grid = [(a, b, g * b) for a in (0.1, 0.25, 0.4, 0.55, 0.7) for b in (0.001, 0.003, 0.01, 0.03, 0.1)
            for g in (-0.8, 0.0, 0.8)]
    ranked = sorted(grid, key=lambda p: float(np.sum(res(p) ** 2)))
    best = None
    for p0 in ranked[:2]:
        r = optimize.least_squares(res, p0, bounds=(lo, hi), method="trf", x_scale=[0.1, 0.01, 0.01],
                                   max_nfev=100)
        if best is None or r.cost < best.cost:
            best = r
    a, b, g = best.x
    s = shape(best.x).copy()
    c = float(np.sum(weights * s * y_nm) / np.sum(weights * s * s))
    fit = c * s
    dp = cfg.stage.piezo.hysteresis.bw_dp
    return {"model": "bouc_wen", "nm_per_v": c, "bw_a": float(a * dp), "bw_b": float(b), "bw_gamma": float(g),
            "bw_dp": float(dp), "fit_nm": fit, "residual_rms_nm": _wrms(weights, y_nm - fit)}


def remove_creep(cfg, y_nm, gamma, rounds=3):
    """``y_0`` with ``y = y_0 + γ Σ_j L_j[y_0]`` (the fitted creep taken out of a record from rest)."""
    y = np.asarray(y_nm, dtype=float)
    y0 = y
    for _ in range(rounds):
        y0 = y - gamma * creep_lags(cfg, y0)
    return y0


def loop_branches(u_v, y_nm, first, n, bins=200):
    """One triangle period ``[first, first + n)`` (down, then up) as two branches binned on the input.

    Returns ``(grid_v, down_nm, up_nm)``: bin centres over the period's input span and the mean output of
    each branch in each bin (the noise averages out; NaN where a branch has no sample).
    """
    u = np.asarray(u_v[first:first + n])
    y = np.asarray(y_nm[first:first + n], dtype=float)
    half = n // 2
    lo, hi = float(np.min(u)), float(np.max(u))
    edges = np.linspace(lo, hi, bins + 1)
    grid = 0.5 * (edges[1:] + edges[:-1])
    out = []
    for seg in (slice(0, half), slice(half, n)):
        idx = np.clip(np.searchsorted(edges, u[seg], side="right") - 1, 0, bins - 1)
        s = np.bincount(idx, weights=y[seg], minlength=bins)
        c = np.bincount(idx, minlength=bins)
        out.append(np.where(c > 0, s / np.maximum(c, 1), np.nan))
    return grid, out[0], out[1]


def hysteresis_width_percent(grid_v, down_nm, up_nm):
    """The loop's largest vertical width over 2-98 % of its input span / its output span, in %
    (:func:`piezo_rt.tools.experiments.hysteresis_percent`'s figure)."""
    lo, hi = grid_v[0], grid_v[-1]
    inner = (grid_v >= lo + 0.02 * (hi - lo)) & (grid_v <= hi - 0.02 * (hi - lo))
    ok = np.isfinite(down_nm) & np.isfinite(up_nm)
    width = float(np.max(np.abs(down_nm - up_nm)[inner & ok]))
    both = np.concatenate([down_nm[ok], up_nm[ok]])
    return 100.0 * width / float(np.max(both) - np.min(both))


# ====================================================================== the whole identification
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


def _loop_figures(u_al, y, first, n):
    grid, down, up = loop_branches(u_al, y, first, n)
    return {"grid_v": grid, "down_nm": down, "up_nm": up,
            "hysteresis_percent": hysteresis_width_percent(grid, down, up),
            "span_nm": float(np.nanmax(np.concatenate([down, up])) - np.nanmin(np.concatenate([down, up])))}


def fitted_stage(cfg, linear, hyst, creep):
    """The ``stage:`` section (a plain dict) of the fitted model, in the config's schema."""
    st, sens = cfg.stage, cfg.sensor
    h = C.to_dict(st.piezo.hysteresis)
    h["rate_s_per_v"] = 0.0
    if hyst["model"] == "prandtl_ishlinskii":
        h.update(model="prandtl_ishlinskii", linear_weight=hyst["linear_weight"], thresholds_v=hyst["thresholds_v"],
                 weights=hyst["weights"])
    else:
        h.update(model="bouc_wen", bw_a=hyst["bw_a"], bw_b=hyst["bw_b"], bw_gamma=hyst["bw_gamma"],
                 bw_dp=hyst["bw_dp"])
    return {
        "substeps": st.substeps, "seed": st.seed, "extra_delay_samples": int(linear["extra_delay_samples"]),
        "amplifier": {"gain": st.amplifier.gain, "output_min_v": st.amplifier.output_min_v,
                      "output_max_v": st.amplifier.output_max_v, "bandwidth_hz": linear["amplifier_bandwidth_hz"]},
        "piezo": {"nm_per_v": hyst["nm_per_v"], "hysteresis": h,
                  "creep": {"gamma": creep["gamma"], "time_constants_s": list(st.piezo.creep.time_constants_s)}},
        "mechanics": {"resonance_hz": linear["resonance_hz"], "damping_ratio": linear["damping_ratio"]},
        "sensor": {"nm_per_v": sens.nm_per_v, "offset_v": -sens.offset_nm / sens.nm_per_v + 0.0,
                   "bandwidth_hz": linear["sensor_bandwidth_hz"], "noise_nm_rms": creep["noise_nm_rms"]},
    }


def phase_on_model_deg(H, H_model):
    """The measured phase unwrapped along the model's: ``∠H_model + wrap(∠(H / H_model))`` (degrees)."""
    ref_ph = np.unwrap(np.angle(H_model))
    return np.degrees(ref_ph + np.angle(H / H_model))


def identify(cfg, log=None):
    """Identify the stage behind ``cfg``'s backend (the procedure of docs/identify.md).

    Parameters
    ----------
    cfg : Config
        Backend, safety chain, ``identify:`` (the excitation), ``sensor:`` (the calibration) and, for the
        sim backend and the fake driver, ``stage:`` (the truth). The fitted model keeps the config's
        ``amplifier.gain`` (datasheet) and creep time constants.
    log : callable, optional
        Progress messages.

    Returns
    -------
    dict
        ``stage`` (the fitted ``stage:`` section), ``identified`` (the measured response), the figures
        (``resonance_hz``, ``damping_ratio``, ``dc_gain_nm_per_v``, ``fit_error_db``, ``coherence_min``,
        ``hysteresis_percent``, ...), ``excitation`` and ``runs`` (each run's figures), and under ``_series``
        the data for the plots.

    Raises
    ------
    ConfigError
        An excitation the safety limits or the sensor range do not allow.
    SafetyTrip, DriverError
        From the runs (the output ramped to 0 V).
    """
    log = log or (lambda msg: None)
    idf, T = cfg.identify, cfg.period_s
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    ms = multisine(cfg)
    check_excitation(cfg, ms)
    seq1 = first_sequence(cfg, ms)
    N = len(ms.u_v)
    with DeviceLockFor(cfg):
        log(f"run 1: ramp to {idf.operating_point_v:g} V, hold {idf.creep_s:g} s, multi-sine {len(ms.freqs_hz)} lines "
            f"{ms.freqs_hz[0]:g}-{ms.freqs_hz[-1]:g} Hz, {idf.amplitude_v:g} V rms, {idf.periods} + 1 periods")
        rec1 = play_sequence(cfg, seq1.u_v)
        creep = fit_creep(cfg, rec1.y_nm, seq1.parts["hold"])
        H, coh = frequency_response(rec1.u_v, rec1.y_nm, ms, seq1.parts["multisine"][0] + N, idf.periods)
        lin = fit_linear(cfg, ms.freqs_hz, H, coh)
        K = lin["gain_nm_per_v"]
        minor_v = idf.minor_span_nm / K
        top = large_loop_top(cfg, creep, K)
        seq2 = second_sequence(cfg, minor_v, top)
        log(f"run 2: minor loop {minor_v:.4g} V around {idf.operating_point_v:g} V, large loop "
            f"{idf.large_min_v:g}-{top:.4g} V, {idf.triangle_hz:g} Hz")
        rec2 = play_sequence(cfg, seq2.u_v)
    G = cfg.stage.amplifier.gain
    tau = group_delay_samples(cfg, lin)
    v = piezo_volts(cfg, rec2.u_v, tau)
    u_al = v / G
    y2 = rec2.y_nm
    n_tri = int(round(1.0 / (idf.triangle_hz * T)))
    m0, m1 = seq2.parts["minor"]
    l0 = seq2.parts["large"][0]
    end = seq2.parts["ramp_down"][0]
    weights = np.ones(end)
    weights[m0:m1] = max(1.0, (top - idf.large_min_v) / minor_v)      # both loops' relative errors count
    grid = threshold_grid(G * minor_v, G * (top - idf.large_min_v))
    pi = fit_prandtl_ishlinskii(cfg, v[:end], y2[:end], weights, creep["gamma"], grid)
    bw = fit_bouc_wen(cfg, v[:end], y2[:end], weights, creep["gamma"])
    hyst = pi if pi["residual_rms_nm"] <= bw["residual_rms_nm"] else bw
    # the loops without the creep: at the operating point it drifts by tens of nm/s, as wide as the minor loop
    y2_0 = remove_creep(cfg, y2, creep["gamma"])
    fit_0 = remove_creep(cfg, hyst["fit_nm"], creep["gamma"])
    minor = _loop_figures(u_al, y2_0, m0 + n_tri, n_tri)
    large = _loop_figures(u_al, y2_0, l0 + n_tri, n_tri)
    minor_model = _loop_figures(u_al[:end], fit_0, m0 + n_tri, n_tri)
    large_model = _loop_figures(u_al[:end], fit_0, l0 + n_tri, n_tri)
    stage = fitted_stage(cfg, lin, hyst, creep)
    phase = phase_on_model_deg(H, lin["model_response"])
    identified = {
        "freqs_hz": [float(x) for x in ms.freqs_hz], "magnitude_nm_per_v": [float(x) for x in np.abs(H)],
        "phase_deg": [float(x) for x in phase], "coherence": [float(min(max(x, 0.0), 1.0)) for x in coh],
        "operating_point_v": idf.operating_point_v, "amplitude_v": idf.amplitude_v,
        "small_signal_gain_nm_per_v": K, "fit_error_db": lin["fit_error_db"],
        "hysteresis_percent": minor["hysteresis_percent"]}
    f_dense = np.geomspace(0.5 * ms.freqs_hz[0], 0.499 / T, 600)
    H_dense = pm.linear_model(trial_config(cfg, **{k: lin[k] for k in (*LINEAR_PARAMS, "extra_delay_samples")})) \
        .frequency_response(f_dense)
    data = C.to_dict(cfg)
    data["stage"], data["identified"] = stage, identified
    fitted_cfg = C.from_dict(data)            # the fragment validates in the config it came from
    dc = pm.static_gain_nm_per_v(fitted_cfg)
    res = {
        "started": started, "backend": cfg.daq.backend, "sample_rate_hz": cfg.daq.sample_rate_hz,
        "resonance_hz": lin["resonance_hz"], "damping_ratio": lin["damping_ratio"], "dc_gain_nm_per_v": dc,
        "fit_error_db": lin["fit_error_db"], "phase_error_deg": lin["phase_error_deg"],
        "coherence_min": lin["coherence_min"], "lines_used": lin["lines_used"],
        "hysteresis_percent": minor["hysteresis_percent"],
        "hysteresis_percent_model": minor_model["hysteresis_percent"],
        "hysteresis_percent_with_creep": _loop_figures(u_al, y2, m0 + n_tri, n_tri)["hysteresis_percent"],
        "large_loop_hysteresis_percent": large["hysteresis_percent"],
        "large_loop_hysteresis_percent_model": large_model["hysteresis_percent"],
        "minor_span_nm": minor["span_nm"], "large_span_nm": large["span_nm"],
        "small_signal_gain_nm_per_v": K,
        "amplifier_bandwidth_hz": lin["amplifier_bandwidth_hz"], "sensor_bandwidth_hz": lin["sensor_bandwidth_hz"],
        "extra_delay_samples": lin["extra_delay_samples"], "linear_cost_per_delay": lin["cost_per_delay"],
        "hysteresis_model": hyst["model"], "piezo_nm_per_v": hyst["nm_per_v"],
        "hysteresis_residual_rms_nm": {"prandtl_ishlinskii": pi["residual_rms_nm"], "bouc_wen": bw["residual_rms_nm"]},
        "creep_gamma": creep["gamma"], "noise_nm_rms": creep["noise_nm_rms"],
        "hold_residual_rms_nm": creep["residual_rms_nm"],
        "excitation": {
            "operating_point_v": idf.operating_point_v, "lines": len(ms.freqs_hz),
            "f_min_hz": float(ms.freqs_hz[0]), "f_max_hz": float(ms.freqs_hz[-1]), "amplitude_v_rms": idf.amplitude_v,
            "corner_hz": ms.corner_hz, "crest_factor": ms.crest_factor, "max_step_v": ms.max_step_v,
            "slew_step_limit_v": cfg.safety.slew_v_per_s * T, "hf_rms_v": ms.hf_rms_v,
            "hf_rms_limit_v": cfg.safety.max_u_hf_rms_v, "period_s": N * T, "periods": idf.periods,
            "minor_loop_v": minor_v, "large_loop_v": [idf.large_min_v, top], "triangle_hz": idf.triangle_hz,
            "duration_s": (len(seq1.u_v) + len(seq2.u_v)) * T},
        "runs": [rec1.figures, rec2.figures],
        "trip": None,
        "stage": stage, "identified": identified,
        "_series": {"H": H, "H_model": lin["model_response"], "coherence": coh, "freqs_hz": ms.freqs_hz,
                    "phase_deg": phase, "f_dense_hz": f_dense, "H_dense": H_dense,
                    "minor": minor, "large": large, "minor_model": minor_model, "large_model": large_model,
                    "pi": {k: v for k, v in pi.items() if k != "fit_nm"}, "bw": {k: v for k, v in bw.items()
                                                                                 if k != "fit_nm"}},
    }
    return res


# ====================================================================== MODEL.yaml
#: where each value of the written ``stage:`` comes from (dotted keys under ``stage``)
PROVENANCE = {
    "substeps": "the config's (simulator detail)", "seed": "the config's (simulator detail)",
    "extra_delay_samples": "fitted (0..3)",
    "amplifier.gain": "the config's (E-503 datasheet; not identifiable apart from piezo.nm_per_v)",
    "amplifier.output_min_v": "the config's (datasheet)", "amplifier.output_max_v": "the config's (datasheet)",
    "amplifier.bandwidth_hz": "fitted: the lower of the two lags (interchangeable with the sensor's)",
    "piezo.nm_per_v": "fitted: the slope with every operator moving",
    "piezo.hysteresis.model": "the better of the two fits",
    "piezo.hysteresis.rate_s_per_v": "not identified (one triangle rate)",
    "piezo.creep.gamma": "fitted on the hold", "piezo.creep.time_constants_s": "the config's",
    "mechanics.resonance_hz": "fitted", "mechanics.damping_ratio": "fitted",
    "sensor.nm_per_v": "the config's sensor: calibration (identification sees calibrated nm)",
    "sensor.offset_v": "from the config's sensor: calibration",
    "sensor.bandwidth_hz": "fitted: the higher of the two lags",
    "sensor.noise_nm_rms": "fitted: the hold's residual without the AI quantisation",
}


def _yaml_value(v, indent, width=110):
    if isinstance(v, str):
        return yamlio.scalar(v)
    if isinstance(v, (list, tuple)):
        items = [yamlio.number(x) for x in v]
        lines, cur = [], "["
        for i, it in enumerate(items):
            piece = it + (", " if i < len(items) - 1 else "")
            if len(cur) + len(piece) > width and cur.strip() not in ("[", ""):
                lines.append(cur.rstrip())
                cur = " "
            cur += piece
        lines.append(cur + "]")
        return "\n".join(lines)
    return yamlio.number(v)


def _field_meta(cls, path):
    """``(unit, doc)`` of the dotted ``path`` in the dataclass ``cls``."""
    for name in path[:-1]:
        cls = _hints(cls)[name]
    f = {f.name: f for f in dataclasses.fields(cls)}.get(path[-1])
    return (f.metadata.get("unit", ""), f.metadata.get("doc", "")) if f is not None else ("", "")


def _hints(cls):
    return typing.get_type_hints(cls)


def _emit(lines, data, cls, prefix, indent, provenance):
    for key, v in data.items():
        path = (*prefix, key)
        pad = " " * indent
        if isinstance(v, dict):
            lines.append(f"{pad}{key}:")
            _emit(lines, v, _hints(cls)[key], path, indent + 2, provenance)
            continue
        unit, doc = _field_meta(cls, (key,))
        note = provenance.get(".".join(path), "") if provenance is not None else ""
        comment = ", ".join(x for x in (unit, note or doc) if x)
        text = _yaml_value(v, indent + 2)
        if "\n" in text:                    # a long list: the key and its comment, then the list below it
            lines.append(f"{pad}{key}:".ljust(40) + (f" # {comment}" if comment else ""))
            lines.extend(f"{pad}  {t.strip()}" if i == 0 else f"{pad}   {t.strip()}"
                         for i, t in enumerate(text.split("\n")))
        else:
            line = f"{pad}{key}: {text}"
            lines.append(f"{line:<40} # {comment}" if comment else line)


def _provenance(stage):
    out = dict(PROVENANCE)
    model = stage["piezo"]["hysteresis"]["model"]
    fitted = ("linear_weight", "thresholds_v", "weights") if model == "prandtl_ishlinskii" else \
        ("bw_a", "bw_b", "bw_gamma")
    unused = ("bw_a", "bw_b", "bw_gamma", "bw_dp") if model == "prandtl_ishlinskii" else \
        ("linear_weight", "thresholds_v", "weights")
    for k in unused:
        out[f"piezo.hysteresis.{k}"] = f"the config's (unused: the model is {model})"
    for k in fitted:
        out[f"piezo.hysteresis.{k}"] = "fitted on the triangles" + (" (NNLS, thresholds on a grid)"
                                                                    if model == "prandtl_ishlinskii" else "")
    if model == "bouc_wen":
        out["piezo.hysteresis.bw_dp"] = "the config's (fixed: only A/d_p is identifiable)"
    return out


def model_yaml(res, config_path=None):
    """MODEL.yaml: a config fragment with the fitted ``stage:`` and the measured ``identified:`` sections,
    comments at the top (what was measured, when, with which config), units in comments, numbers at full
    precision. Drops into any config as it is."""
    ex, s = res["excitation"], res["hysteresis_residual_rms_nm"]
    runs = res["runs"]
    slew = sum(r["slew_limited"] for r in runs)
    uhf = max(r["u_hf_rms_max_v"] for r in runs)
    head = [
        "# piezo_rt stage model, identified by `piezo-rt identify` (piezo_rt/tools/identify.py; procedure: "
        "docs/identify.md)",
        f"# measured: {res['started']} on the {res['backend']} backend at {res['sample_rate_hz']:g} Hz, config "
        f"{config_path or '(in memory)'}",
        f"# excitation (open loop, safety chain active): ramp to {ex['operating_point_v']:g} V, hold (creep); "
        f"multi-sine of {ex['lines']} lines",
        f"#   {ex['f_min_hz']:g}-{ex['f_max_hz']:g} Hz, {ex['amplitude_v_rms']:g} V rms (1/f above {ex['corner_hz']:.4g} Hz, "
        f"crest factor {ex['crest_factor']:.3g}), {ex['periods']} + 1 periods of {ex['period_s']:g} s;",
        f"#   triangles at {ex['triangle_hz']:g} Hz: minor {ex['minor_loop_v']:.4g} V around the operating point, "
        f"large {ex['large_loop_v'][0]:g}-{ex['large_loop_v'][1]:.4g} V; {ex['duration_s']:.2f} s in all",
        f"#   trip: none; slew-limited samples: {slew}; largest step {ex['max_step_v']:.4g} V "
        f"(limit {ex['slew_step_limit_v']:.4g} V); rms above 1 kHz {uhf:.4g} V (trip {ex['hf_rms_limit_v']:g} V)",
        f"# fit: resonance {res['resonance_hz']:.6g} Hz, damping {res['damping_ratio']:.4g}, static gain "
        f"{res['dc_gain_nm_per_v']:.6g} nm/V (sensor nm per AO V),",
        f"#   small-signal gain {res['small_signal_gain_nm_per_v']:.6g} nm/V; {res['fit_error_db']:.3g} dB and "
        f"{res['phase_error_deg']:.3g} deg rms over {res['lines_used']} lines with coherence >= {COHERENCE_MIN:g} "
        f"(min {res['coherence_min']:.3f});",
        f"#   hysteresis {res['hysteresis_model']} (residual {s['prandtl_ishlinskii']:.4g} nm rms Prandtl-Ishlinskii, "
        f"{s['bouc_wen']:.4g} nm Bouc-Wen);",
        f"#   minor loop {res['hysteresis_percent']:.3g} % of its {res['minor_span_nm']:.4g} nm span (model "
        f"{res['hysteresis_percent_model']:.3g} %)",
        "# the amplifier and the sensor lag are interchangeable in the response: the lower bandwidth is the "
        "amplifier's.",
        f"# feedforward: controller.feedforward.gain_nm_per_v: {yamlio.number(res['dc_gain_nm_per_v'])}",
    ]
    lines = head + ["", "stage:"]
    _emit(lines, res["stage"], C.StageConfig, (), 2, _provenance(res["stage"]))
    lines += ["", "identified:                             # what was measured (the controller ignores it)"]
    _emit(lines, res["identified"], C.IdentifiedConfig, (), 2, None)
    return "\n".join(lines) + "\n"
