"""Reference trajectories: the eq. (25) sine, the multi-sine y_m, step,
triangle and sampled trajectories (a file, or uploaded at run time).

A reference is a parameter vector ``rp`` (changeable between two samples, see
:mod:`piezo_rt.runtime.loop`) and a state vector ``rs`` advanced by :func:`reference_step`.
Phase is accumulated, so a change of frequency is continuous; a change of
amplitude or offset is slewed at ``RP_SLEW_NM_S`` (bumpless), and so that ``y_r`` itself moves by at most
``RP_SLEW_NM_S · T`` a sample while they slew (both at once, a multi-sine's sum of lines), a change that
moves ``y_r`` other than continuously starts a running transition (below) in which ``y_r`` follows the
changed reference at that rate until it is on it.

Sampled trajectories live in one preallocated ``samples`` vector the loop receives
once; ``rp`` names the active window of it (``RP_SAMPLES_START``, ``RP_SAMPLES_N``:
the daemon keeps two banks there and writes a new trajectory into the bank not
playing). A new ``RP_GENERATION`` in the parameters :func:`reference_apply` takes
restarts the reference: its state goes back to t = 0 and, first, a transition
moves ``y_r`` from where the old reference was to the new one's start at
``RP_SLEW_NM_S`` (the new reference's time stands still meanwhile). Every transition, restart or running,
bounds ``|Δy_r|`` to ``RP_SLEW_NM_S · T`` per sample, whatever changed at once (:func:`reference_apply`).

Kind ``move`` (docs/motion.md) is generated here, sample by sample: from where ``y_r`` was and how fast it
moved (no transition: bumpless in position and speed), toward ``offset_nm`` with the speed and the
acceleration bounded, then a hold. Kind ``raster`` is lines at constant speed joined by constant-acceleration
turnarounds (triangle) or a cubic retrace (sawtooth), after a run-in from rest and, for a number of lines,
a run-out to rest. :func:`reference_track` times how long ``|e|`` has stayed within ``RP_ON_TARGET_NM``
while the reference holds (on target); :func:`reference_in_line` says whether a sample is in a line's usable part.
"""

from __future__ import annotations

import numpy as np

from ..config import REFERENCE_KINDS, MotionConfig
from ..errors import ConfigError
from ..jit import hot_kernel, kernel
from . import sensor

SINE, STEP, TRIANGLE, SAMPLES, MOVE, RASTER = 0, 1, 2, 3, 4, 5
#: the config's reference kinds (piezo_rt.config.REFERENCE_KINDS) and the shape each one is
KINDS = {"sine": SINE, "multisine": SINE, "step": STEP, "triangle": TRIANGLE, "file": SAMPLES, "move": MOVE,
         "raster": RASTER}
assert set(KINDS) == set(REFERENCE_KINDS)
MAX_FREQS = 8

# rp layout
RP_KIND, RP_OFFSET_NM, RP_AMPLITUDE_NM, RP_PHASE_RAD, RP_PERIOD_S, RP_SLEW_NM_S, \
    RP_STEP_TIME_S, RP_SAMPLE_RATE_HZ, RP_NFREQ, RP_STEP_SLEWED = range(10)
RP_FREQ0 = 10
#: kind file: the active trajectory is samples[start : start + n] (n = 0: the whole vector)
RP_SAMPLES_START = RP_FREQ0 + MAX_FREQS
RP_SAMPLES_N = RP_SAMPLES_START + 1
#: a value other than the state's restarts the reference through a transition (reference_apply)
RP_GENERATION = RP_SAMPLES_N + 1
#: kind move: speed and acceleration bounds (motion.*); every kind: the on-target window (motion.on_target_nm)
RP_MOVE_SPEED_NM_S, RP_MOVE_ACCEL_NM_S2, RP_ON_TARGET_NM = RP_GENERATION + 1, RP_GENERATION + 2, RP_GENERATION + 3
#: kind raster: usable fraction of a line, number of lines (0: continuous), 1 for a sawtooth
RP_RASTER_USABLE, RP_RASTER_LINES, RP_RASTER_SAW = RP_GENERATION + 4, RP_GENERATION + 5, RP_GENERATION + 6
#: every kind: how long |e| must stay in the window to be on target (motion.settle_s)
RP_SETTLE_S = RP_GENERATION + 7
RP_SIZE = 32
# rs layout
RS_T_S, RS_AMPLITUDE_NM, RS_OFFSET_NM, RS_INDEX, RS_STEP_NM = range(5)
RS_PHASE0 = 5
RS_K = RS_PHASE0 + MAX_FREQS     # sample counter: t = k T, not a sum of T (no drift)
RS_GENERATION = RS_K + 1         #: the rp generation this state belongs to
RS_TRANSITION = RS_K + 2         #: 0, or a transition: TRANSITION_RESTART, TRANSITION_RUNNING
RS_TRANSITION_NM = RS_K + 3      #: y_r of the transition, nm
RS_MOVE_NM = RS_K + 4            #: kind move: y_r, nm
RS_MOVE_V = RS_K + 5             #: kind move: its speed, nm/s
RS_ONT_S = RS_K + 6              #: time |e| has stayed within RP_ON_TARGET_NM while the reference holds, s
RS_SIZE = RS_K + 8
#: RS_TRANSITION: y_r moves from the previous reference to this one's start (its time stands still)
TRANSITION_RESTART = 1.0
#: RS_TRANSITION: y_r follows the reference, whose time runs on, to where it is (a change at the same generation)
TRANSITION_RUNNING = 2.0


def make_params(kind, offset_nm, amplitude_nm, freqs_hz, phase_rad, period_s,
                slew_nm_s=np.inf, step_time_s=0.0, sample_rate_hz=0.0, step_slewed=False,
                samples_start=0, samples_n=0, generation=0, motion=None, raster_usable=0.8, raster_lines=0,
                raster_saw=False):
    """Pack a reference into its parameter vector ``rp``.

    Parameters
    ----------
    kind : {'sine', 'multisine', 'step', 'triangle', 'file'}
    offset_nm, amplitude_nm : float
        ``y_r = offset + amplitude · shape(t)``.
    freqs_hz : sequence of float
        One frequency (sine, triangle) or several (multi-sine, summed).
    phase_rad : float
        Phase of every component at t = 0 (eq. 25: 1.5π, starting at the bottom).
    period_s : float
        Sample period.
    slew_nm_s : float
        Rate at which amplitude and offset changes are applied, and the bound on ``y_r``'s rate of change in a
        transition (a restart, or a change that moves ``y_r`` other than continuously).
    step_time_s : float
        Time of the step (kind 'step').
    sample_rate_hz : float
        Rate of the samples (kind 'file').
    step_slewed : bool
        Kind 'step': move at ``slew_nm_s`` instead of jumping.
    samples_start, samples_n : int
        Kind 'file': the trajectory is ``samples[samples_start : samples_start + samples_n]``
        (``samples_n = 0``: the whole samples vector).
    generation : int
        A change of it between two parameter sets restarts the reference (:func:`reference_apply`).
    motion : piezo_rt.config.MotionConfig, optional
        Kind move: speed and acceleration bounds; every kind: the on-target window (default: the defaults).
    raster_usable, raster_lines, raster_saw
        Kind raster: the fraction of a line at constant speed, the lines (0: continuous), sawtooth or triangle.
    """
    rp = np.zeros(RP_SIZE)
    rp[RP_KIND] = KINDS[kind]
    rp[RP_OFFSET_NM] = offset_nm
    rp[RP_AMPLITUDE_NM] = amplitude_nm
    rp[RP_PHASE_RAD] = phase_rad
    rp[RP_PERIOD_S] = period_s
    rp[RP_SLEW_NM_S] = slew_nm_s
    rp[RP_STEP_TIME_S] = step_time_s
    rp[RP_SAMPLE_RATE_HZ] = sample_rate_hz
    rp[RP_STEP_SLEWED] = 1.0 if step_slewed else 0.0
    rp[RP_SAMPLES_START] = samples_start
    rp[RP_SAMPLES_N] = samples_n
    rp[RP_GENERATION] = generation
    motion = motion or MotionConfig()
    rp[RP_MOVE_SPEED_NM_S] = min(motion.max_speed_nm_s, slew_nm_s)     # within the reference's slew limit
    rp[RP_MOVE_ACCEL_NM_S2] = motion.max_accel_nm_s2
    rp[RP_ON_TARGET_NM] = motion.on_target_nm
    rp[RP_SETTLE_S] = motion.settle_s
    rp[RP_RASTER_USABLE] = raster_usable
    rp[RP_RASTER_LINES] = raster_lines
    rp[RP_RASTER_SAW] = 1.0 if raster_saw else 0.0
    freqs = list(freqs_hz)
    if len(freqs) > MAX_FREQS:
        raise ValueError(f"at most {MAX_FREQS} frequencies, got {len(freqs)}")
    rp[RP_NFREQ] = len(freqs)
    rp[RP_FREQ0:RP_FREQ0 + len(freqs)] = freqs
    return rp


def params(rcfg, period_s, samples_start=0, samples_n=0, generation=0, motion=None):
    """``rp`` of a :class:`~piezo_rt.config.ReferenceConfig` at the sample period (no file is read)."""
    return make_params(rcfg.kind, rcfg.offset_nm, rcfg.amplitude_nm, rcfg.freqs_hz, rcfg.phase_rad,
                       period_s, slew_nm_s=rcfg.slew_nm_s, step_time_s=rcfg.step_time_s,
                       sample_rate_hz=rcfg.file_rate_hz, step_slewed=rcfg.step_slewed,
                       samples_start=samples_start, samples_n=samples_n, generation=generation, motion=motion,
                       raster_usable=rcfg.raster_usable, raster_lines=rcfg.raster_lines,
                       raster_saw=rcfg.raster_shape == "sawtooth")


def read_samples(path):
    """The samples of a trajectory file: one value per line (``np.loadtxt``), as a float vector.

    Raises
    ------
    ConfigError
        Naming ``reference.file`` when the file cannot be read or parsed.
    """
    try:
        return np.ascontiguousarray(np.loadtxt(path, dtype=float, ndmin=1), dtype=float)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"reference.file: {str(path)!r} is not allowed: cannot read its samples: "
                          f"{getattr(exc, 'strerror', None) or exc}") from None


def arrays(rcfg, period_s, samples=None, motion=None):
    """``(rp, rs, samples)`` for a :class:`~piezo_rt.config.ReferenceConfig` at the sample period.

    ``samples`` (kind ``file``) replaces reading ``reference.file``.
    """
    if samples is None:
        samples = read_samples(rcfg.file) if rcfg.kind == "file" else np.zeros(1)
    samples = np.ascontiguousarray(samples, dtype=float)
    rp = params(rcfg, period_s, samples_n=samples.shape[0] if rcfg.kind == "file" else 0, motion=motion)
    return rp, make_state(rp), samples


def period_s(rcfg):
    """The reference's period (s), or None for a step: 1 / gcd of its frequencies, a file's length / rate."""
    from fractions import Fraction
    from math import gcd
    if rcfg.kind in ("step", "move"):
        return None
    if rcfg.kind == "raster":
        f = rcfg.freqs_hz[0] if rcfg.freqs_hz else 0.0
        return (2.0 if rcfg.raster_shape == "triangle" else 1.0) / f if f > 0 else None
    if rcfg.kind == "file":
        return len(read_samples(rcfg.file)) / rcfg.file_rate_hz
    fr = [Fraction(f).limit_denominator(1000) for f in rcfg.freqs_hz if f > 0]
    if not fr:
        return None
    num = 0
    den = 1
    for f in fr:
        den = den * f.denominator // gcd(den, f.denominator)
    for f in fr:
        num = gcd(num, f.numerator * (den // f.denominator))
    return float(den / num)


def extent_nm(rcfg, samples=None, points_per_cycle=100, max_points=2_000_000):
    """``(lowest, highest)`` value of the reference once it runs (nm): what the daemon checks against the stroke.

    A step: its offset and offset + amplitude; a sine, multi-sine or triangle: over one common period
    (:func:`period_s`), ``points_per_cycle`` points per cycle of the fastest line (the peak of a sine read
    within 0.05 %); a file: its ``samples`` (read from ``reference.file`` when None), scaled.
    """
    o, a = rcfg.offset_nm, rcfg.amplitude_nm
    if rcfg.kind == "step":
        return min(o, o + a), max(o, o + a)
    if rcfg.kind == "move":
        return o, o
    if rcfg.kind == "raster":
        y = raster_figures(rcfg)["y_nm"]
        return float(y.min()), float(y.max())
    if rcfg.kind == "file":
        y = o + a * (read_samples(rcfg.file) if samples is None else np.asarray(samples, dtype=float))
        return float(y.min()), float(y.max())
    if rcfg.kind == "triangle":
        return o - abs(a), o + abs(a)
    freqs = np.asarray(rcfg.freqs_hz, dtype=float)
    period = period_s(rcfg)
    if period is None or freqs.size == 0:
        y = np.array([o + a * freqs.size * np.sin(rcfg.phase_rad)])
    else:
        n = int(min(max(period * freqs.max() * points_per_cycle, points_per_cycle), max_points))
        t = np.arange(n) * (period / n)
        y = o + a * np.sin(rcfg.phase_rad + 2.0 * np.pi * np.outer(t, freqs)).sum(axis=1)
    return float(y.min()), float(y.max())


def stroke_nm(cfg):
    """``(lo, hi)``: the positions the sensor reads (``safety.sensor_min_v..sensor_max_v`` through the calibration), nm."""
    to_nm = sensor.volts_to_nm.py_func                  # the conversion itself, without compiling it here
    return tuple(sorted(to_nm(v, *sensor.calibration(cfg)) for v in (cfg.safety.sensor_min_v, cfg.safety.sensor_max_v)))


def check_within_stroke(cfg, y_min_nm, y_max_nm, key):
    """Refuse positions ``[y_min_nm, y_max_nm]`` that leave the stroke of ``cfg`` (:func:`stroke_nm`).

    Raises
    ------
    ConfigError
        Naming ``key``, the extent and the stroke.
    """
    lo, hi = stroke_nm(cfg)
    if y_min_nm < lo or y_max_nm > hi:
        raise ConfigError(f"{key}: the reference spans [{y_min_nm:g}, {y_max_nm:g}] nm, is not allowed: it must lie "
                          f"within the stroke [{lo:g}, {hi:g}] nm (safety.sensor_min_v..sensor_max_v through "
                          "sensor.nm_per_v and offset_nm)")


def check_reach(cfg, key="reference.offset_nm", samples=None):
    """Refuse a reference of ``cfg`` that leaves the stroke (:func:`check_within_stroke`); ``(lowest, highest)`` if
    it stays. Not checked for ``open_loop`` (identification: the reference is the command, in volts).
    """
    if cfg.controller.law == "open_loop":
        return None
    check_raster(cfg)
    y_min, y_max = extent_nm(cfg.reference, samples)
    check_within_stroke(cfg, y_min, y_max, key)
    return y_min, y_max


def check_raster(cfg, key="reference.freqs_hz"):
    """Refuse a raster (kind raster) faster than the slew limits or accelerating beyond ``motion.max_accel_nm_s2``;
    the raster's figures (:func:`raster_figures`). (A move's speed is clamped to ``reference.slew_nm_s``.)

    Raises
    ------
    ConfigError
        Naming ``key``, the raster's figure and the bound.
    """
    r = cfg.reference
    v_max = min(r.slew_nm_s, cfg.safety.slew_v_per_s * cfg.controller.feedforward.gain_nm_per_v)
    if r.kind != "raster":
        return None
    if len(r.freqs_hz) != 1 or r.freqs_hz[0] <= 0.0:
        raise ConfigError(f"reference.freqs_hz: {list(r.freqs_hz)} is not allowed: a raster needs one line rate > 0 Hz")
    f = raster_figures(r)
    if f["max_speed_nm_s"] > v_max:
        raise ConfigError(f"{key}: the raster moves at up to {f['max_speed_nm_s']:g} nm/s, is not allowed: must be <= "
                          f"{v_max:g} nm/s (reference.slew_nm_s, safety.slew_v_per_s x feedforward gain)")
    if f["max_accel_nm_s2"] > cfg.motion.max_accel_nm_s2:
        raise ConfigError(f"{key}: the raster accelerates at up to {f['max_accel_nm_s2']:g} nm/s^2, is not allowed: "
                          f"must be <= motion.max_accel_nm_s2 ({cfg.motion.max_accel_nm_s2:g}): a lower line rate or "
                          "amplitude, a smaller reference.raster_usable, or a triangle")
    return f


def make_state(rp):
    """Initial reference state for ``rp`` (t = 0, amplitude and offset at target)."""
    rs = np.zeros(RS_SIZE)
    rs[RS_AMPLITUDE_NM] = rp[RP_AMPLITUDE_NM]
    rs[RS_OFFSET_NM] = rp[RP_OFFSET_NM]
    n = int(rp[RP_NFREQ])
    rs[RS_PHASE0:RS_PHASE0 + n] = rp[RP_PHASE_RAD]
    rs[RS_GENERATION] = rp[RP_GENERATION]
    rs[RS_MOVE_NM] = rp[RP_OFFSET_NM]
    return rs


@kernel
def _slew(now, target, step):
    if target > now + step:
        return now + step
    if target < now - step:
        return now - step
    return target


@kernel
def sample_at(rp, samples, i):
    """Sample ``i`` (repeated: modulo the length) of the active trajectory window of ``samples``.

    A window that does not fit ``samples`` (or ``RP_SAMPLES_N = 0``) means the whole vector: the loop
    never reads out of bounds whatever ``rp`` says.
    """
    n = int(rp[RP_SAMPLES_N])
    start = int(rp[RP_SAMPLES_START])
    if n <= 0 or start < 0 or start + n > samples.shape[0]:
        start = 0
        n = samples.shape[0]
    return samples[start + i % n]


@hot_kernel
def _shape_ahead(rp, rs, samples, ahead_s):
    """``y_r`` of the reference itself at ``ahead_s`` after its state (no transition), nm."""
    kind = int(rp[RP_KIND])
    amp = rs[RS_AMPLITUDE_NM]
    off = rs[RS_OFFSET_NM]
    if kind == SINE:
        acc = 0.0
        for i in range(int(rp[RP_NFREQ])):
            acc += np.sin(rs[RS_PHASE0 + i] + 2.0 * np.pi * rp[RP_FREQ0 + i] * ahead_s)
        return off + amp * acc
    if kind == STEP:
        if rp[RP_STEP_SLEWED] != 0.0:      # ahead: where the slew takes it toward the target of then
            target = amp if rs[RS_T_S] + ahead_s >= rp[RP_STEP_TIME_S] - 0.5 * rp[RP_PERIOD_S] else 0.0
            return off + _slew(rs[RS_STEP_NM], target, rp[RP_SLEW_NM_S] * ahead_s)
        # half a sample of tolerance: the step lands on the sample nearest step_time_s
        return off + (amp if rs[RS_T_S] + ahead_s >= rp[RP_STEP_TIME_S] - 0.5 * rp[RP_PERIOD_S] else 0.0)
    if kind == MOVE:
        return _move_ahead(rp, rs, ahead_s)
    if kind == RASTER:
        return _raster(rp, rs, ahead_s)[0]
    if kind == TRIANGLE:
        # phase measured like the sine: 1.5π is the bottom, 0.5π the top
        ph = (rs[RS_PHASE0] + 2.0 * np.pi * rp[RP_FREQ0] * ahead_s - 1.5 * np.pi) / (2 * np.pi)
        ph = ph - np.floor(ph)
        tri = 4.0 * ph - 1.0 if ph < 0.5 else 3.0 - 4.0 * ph
        return off + amp * tri
    # SAMPLES, played at their own rate, held between samples, repeated
    i = int(rs[RS_INDEX]) if ahead_s == 0.0 else int(np.floor((rs[RS_T_S] + ahead_s) * rp[RP_SAMPLE_RATE_HZ] + 1e-9))
    return off + amp * sample_at(rp, samples, i)


@hot_kernel
def reference_ahead(rp, rs, samples, ahead_s):
    """``y_r`` at ``ahead_s`` after the current state, nm (does not advance; the feedforward's preview).

    During a transition: where the transition will be by then (toward the reference's start, or for a running
    transition toward where the reference will be).
    """
    tr = rs[RS_TRANSITION]
    if tr != 0.0:
        if ahead_s <= 0.0:
            return rs[RS_TRANSITION_NM]
        target = _shape_ahead(rp, rs, samples, ahead_s if tr == TRANSITION_RUNNING else 0.0)
        return _slew(rs[RS_TRANSITION_NM], target, rp[RP_SLEW_NM_S] * ahead_s)
    return _shape_ahead(rp, rs, samples, ahead_s)


@kernel
def reference_value(rp, rs, samples):
    """``y_r`` at the current state, nm (does not advance)."""
    return reference_ahead(rp, rs, samples, 0.0)


@hot_kernel
def reference_advance(rp, rs, samples):
    """Advance the reference state by one sample period (phase, slewed amplitude/offset, time).

    During a restart's transition only the transition moves (toward the reference's start, at ``RP_SLEW_NM_S``);
    once it is there, the reference runs from t = 0. During a running transition the reference advances and
    ``y_r`` follows it at ``RP_SLEW_NM_S`` (:func:`_follow`).
    """
    T = rp[RP_PERIOD_S]
    step = rp[RP_SLEW_NM_S] * T
    rs[RS_AMPLITUDE_NM] = _slew(rs[RS_AMPLITUDE_NM], rp[RP_AMPLITUDE_NM], step)
    rs[RS_OFFSET_NM] = _slew(rs[RS_OFFSET_NM], rp[RP_OFFSET_NM], step)
    if rs[RS_TRANSITION] == TRANSITION_RESTART:
        _follow(rp, rs, samples, step)
        return
    if int(rp[RP_KIND]) == MOVE:
        _move_advance(rp, rs)
    two_pi = 2.0 * np.pi
    for i in range(int(rp[RP_NFREQ])):
        ph = rs[RS_PHASE0 + i] + two_pi * rp[RP_FREQ0 + i] * T
        if ph >= two_pi:  # keep the argument small: sin of a large argument is slow
            ph -= two_pi * np.floor(ph / two_pi)
        rs[RS_PHASE0 + i] = ph
    k = rs[RS_K] + 1.0
    rs[RS_K] = k
    rs[RS_T_S] = k * T
    if rp[RP_STEP_SLEWED] != 0.0:
        target = rs[RS_AMPLITUDE_NM] if k * T >= rp[RP_STEP_TIME_S] - 0.5 * T else 0.0
        rs[RS_STEP_NM] = _slew(rs[RS_STEP_NM], target, step)
    if rp[RP_SAMPLE_RATE_HZ] > 0.0:
        rs[RS_INDEX] = np.floor(k * T * rp[RP_SAMPLE_RATE_HZ] + 1e-9)
    if rs[RS_TRANSITION] != 0.0:
        _follow(rp, rs, samples, step)


@kernel
def _follow(rp, rs, samples, step):
    """One sample of a transition: ``y_r`` (``RS_TRANSITION_NM``) moves at most ``step`` toward the reference;
    the transition ends once it is on it with the amplitude and offset slewed to their targets (so the slew
    that goes on never adds to the reference's own motion outside a transition)."""
    target = _shape_ahead(rp, rs, samples, 0.0)
    v = _slew(rs[RS_TRANSITION_NM], target, step)
    rs[RS_TRANSITION_NM] = v
    if v == target and rs[RS_AMPLITUDE_NM] == rp[RP_AMPLITUDE_NM] and rs[RS_OFFSET_NM] == rp[RP_OFFSET_NM]:
        rs[RS_TRANSITION] = 0.0


@kernel
def reference_restart(rp, rs, y_from_nm):
    """Start the reference of ``rp`` from t = 0, first moving ``y_r`` from ``y_from_nm`` to its start."""
    for i in range(RS_SIZE):
        rs[i] = 0.0
    rs[RS_AMPLITUDE_NM] = rp[RP_AMPLITUDE_NM]
    rs[RS_OFFSET_NM] = rp[RP_OFFSET_NM]
    for i in range(int(rp[RP_NFREQ])):
        rs[RS_PHASE0 + i] = rp[RP_PHASE_RAD]
    rs[RS_GENERATION] = rp[RP_GENERATION]
    rs[RS_TRANSITION] = TRANSITION_RESTART
    rs[RS_TRANSITION_NM] = y_from_nm


@kernel
def _jumps(rp, new_rp):
    """True when ``new_rp`` taken at the same generation moves ``y_r`` other than continuously at the rate the
    reference itself has: another amplitude or offset (they slew, each at ``RP_SLEW_NM_S``: together, or times a
    multi-sine's sum, faster), kind, window or rate of the samples, step, raster figure, or frequency of a kind
    whose shape is a function of time (not the phase-accumulated sine and triangle). Never for a move: its own
    profile keeps its speed within ``RP_MOVE_SPEED_NM_S`` (at most the slew) and it takes a new target as it is.
    """
    kind = int(new_rp[RP_KIND])
    if kind == MOVE and int(rp[RP_KIND]) == MOVE:
        return False
    for i in (RP_KIND, RP_OFFSET_NM, RP_AMPLITUDE_NM, RP_STEP_TIME_S, RP_SAMPLE_RATE_HZ, RP_NFREQ, RP_STEP_SLEWED,
              RP_SAMPLES_START, RP_SAMPLES_N, RP_RASTER_USABLE, RP_RASTER_LINES, RP_RASTER_SAW):
        if new_rp[i] != rp[i]:
            return True
    if kind != SINE and kind != TRIANGLE:
        for i in range(RP_FREQ0, RP_FREQ0 + MAX_FREQS):
            if new_rp[i] != rp[i]:
                return True
    return False


@kernel
def reference_apply(rp, new_rp, rs, samples):
    """Take the parameters ``new_rp`` between two samples (the loop's double buffer), bumplessly.

    The same generation: the values are copied (frequency changes keep the phase, amplitude and offset
    slew); a change that moves ``y_r`` other than continuously (:func:`_jumps`) starts a running transition
    from where ``y_r`` is (unless one is under way: it goes on), so ``y_r`` moves by at most ``RP_SLEW_NM_S · T``
    a sample until it is on the changed reference. A new generation (another kind, a new trajectory): the
    reference restarts from where the old one is at this sample (:func:`reference_restart`). Never allocates.
    """
    restart = new_rp[RP_GENERATION] != rp[RP_GENERATION]
    y_from = 0.0
    v_from = 0.0
    follow = not restart and rs[RS_TRANSITION] == 0.0 and _jumps(rp, new_rp)
    if follow:
        y_from = reference_value(rp, rs, samples)
    if restart:
        y_from = reference_value(rp, rs, samples)
        T = rp[RP_PERIOD_S]
        v_from = (reference_ahead(rp, rs, samples, T) - y_from) / T    # the speed it has now (a move keeps it)
    if new_rp[RP_OFFSET_NM] != rp[RP_OFFSET_NM]:
        rs[RS_ONT_S] = 0.0              # a new target: not on target before the loop has judged it
    for i in range(rp.shape[0]):
        rp[i] = new_rp[i]
    if follow:
        rs[RS_TRANSITION] = TRANSITION_RUNNING
        rs[RS_TRANSITION_NM] = y_from
    if restart:
        reference_restart(rp, rs, y_from)
        if int(rp[RP_KIND]) == MOVE:   # a move starts where y_r is, at its speed: no transition
            rs[RS_TRANSITION] = 0.0
            rs[RS_MOVE_NM] = y_from
            rs[RS_MOVE_V] = v_from


@kernel
def reference_step(rp, rs, samples):
    """Return ``y_r`` for this sample, nm, then advance the state by one period."""
    y = reference_value(rp, rs, samples)
    reference_advance(rp, rs, samples)
    return y


# ---------------------------------------------------------------- kind move: a bounded profile, then a hold
@kernel
def _move_advance(rp, rs):
    """One sample of a move toward ``RP_OFFSET_NM``: the speed from which braking at the acceleration bound
    stops on the target (counted in whole samples), at most ``RP_MOVE_SPEED_NM_S``, reached by a change of speed
    of at most the bound per sample; on the target (within half a sample of braking) it holds exactly there.
    """
    T = rp[RP_PERIOD_S]
    a = rp[RP_MOVE_ACCEL_NM_S2]
    aT = a * T
    x = rs[RS_MOVE_NM]
    v = rs[RS_MOVE_V]
    d = rp[RP_OFFSET_NM] - x
    if abs(d) <= 0.5 * aT * T and abs(v) <= aT:
        rs[RS_MOVE_NM] = rp[RP_OFFSET_NM]
        rs[RS_MOVE_V] = 0.0
        return
    vs = -0.5 * aT + np.sqrt(0.25 * aT * aT + 2.0 * a * abs(d))
    vd = min(rp[RP_MOVE_SPEED_NM_S], vs)
    if d < 0.0:
        vd = -vd
    v = _slew(v, vd, aT)
    rs[RS_MOVE_V] = v
    rs[RS_MOVE_NM] = x + v * T


@kernel
def _move_ahead(rp, rs, ahead_s):
    """Where the move will be ``ahead_s`` on (at its present speed, not past the target), nm."""
    x = rs[RS_MOVE_NM]
    y = x + rs[RS_MOVE_V] * ahead_s
    target = rp[RP_OFFSET_NM]
    if (x <= target < y) or (y < target <= x):
        return target
    return y


# ---------------------------------------------------------------- kind raster: lines, turnarounds, run-in/out
@kernel
def _raster_at(t, x0, span, line_hz, usable, lines, saw):
    """``(y_r, in_line, done)`` of a raster at its time ``t`` (s): line ``j`` starts at ``R/2 + j P``.

    ``P = 1/line_hz``, ``U = usable P`` at the constant speed ``v = span / U`` (the usable part), ``R = P - U``
    to turn around: a triangle reverses at the constant acceleration ``2v/R`` (a parabola), a sawtooth
    retraces along the cubic that leaves and rejoins the line at speed ``v`` (acceleration at most
    ``6 v P / R²``). A run-in from rest (``R/2`` at ``2v/R``) precedes the first line; after ``lines``
    lines (0: never) a run-out to rest and a hold.
    """
    P = 1.0 / line_hz
    U = usable * P
    R = P - U
    v = span / U
    h = 0.5 * R
    if t < h:                                   # run-in, from rest, to (x0, v)
        s = t / h
        return x0 - 0.5 * v * h + 0.5 * v * h * s * s, False, False
    tau = t - h
    j = np.floor(tau / P)
    ph = tau - j * P
    if lines > 0 and (j > lines - 1 or (j == lines - 1 and ph >= U)):
        sgn = 1.0
        if saw == 0.0 and (lines - 1) % 2 == 1:
            sgn = -1.0
        xe = x0 + span if sgn > 0.0 else x0
        sig = tau - ((lines - 1) * P + U)
        if sig >= h:
            return xe + sgn * 0.5 * v * h, False, True
        s = sig / h
        return xe + sgn * v * h * (s - 0.5 * s * s), False, False
    if saw != 0.0:
        if ph < U:
            return x0 + v * ph, True, False
        s = (ph - U) / R
        s2 = s * s
        s3 = s2 * s
        return ((2 * s3 - 3 * s2 + 1) * (x0 + span) + (s3 - 2 * s2 + s) * v * R + (-2 * s3 + 3 * s2) * x0
                + (s3 - s2) * v * R), False, False
    sgn = 1.0 if j % 2 == 0 else -1.0
    start = x0 if sgn > 0.0 else x0 + span
    if ph < U:
        return start + sgn * v * ph, True, False
    s = (ph - U) / R
    return start + sgn * span + sgn * v * R * (s - s * s), False, False


@kernel
def _raster(rp, rs, ahead_s):
    return _raster_at(rs[RS_T_S] + ahead_s, rs[RS_OFFSET_NM], rs[RS_AMPLITUDE_NM], rp[RP_FREQ0],
                      rp[RP_RASTER_USABLE], rp[RP_RASTER_LINES], rp[RP_RASTER_SAW])


def raster_figures(rcfg, points_per_line=400):
    """A raster's figures: ``line_speed_nm_s``, ``max_speed_nm_s``, ``max_accel_nm_s2`` (of the profile in
    :func:`_raster_at`), ``duration_s`` (None: continuous) and ``y_nm`` (run-in, two lines, run-out, sampled).
    """
    f, u, span = rcfg.freqs_hz[0], rcfg.raster_usable, rcfg.amplitude_nm
    saw = 1.0 if rcfg.raster_shape == "sawtooth" else 0.0
    P = 1.0 / f
    U, R = u * P, (1.0 - u) * P
    v = abs(span) / U
    acc = 6.0 * v * P / R ** 2 if saw else 2.0 * v / R
    vmax = max(v, 1.5 * abs(span) / R + 0.5 * v) if saw else v
    at = _raster_at.py_func
    lines = rcfg.raster_lines
    n = 2 if lines == 0 else min(lines, 2)
    t = np.linspace(0.0, 0.5 * R + n * P + R, int(points_per_line * (n + 1)))
    y = np.array([at(ti, rcfg.offset_nm, span, f, u, n, saw)[0] for ti in t])
    return {"line_speed_nm_s": v, "max_speed_nm_s": vmax, "max_accel_nm_s2": acc, "y_nm": y,
            "duration_s": None if lines == 0 else 0.5 * R + (lines - 1) * P + U + 0.5 * R}


# ---------------------------------------------------------------- on target, usable part
@kernel
def reference_holds(rp, rs):
    """True while the reference holds still: a move on its target, a raster after its last line."""
    if rs[RS_TRANSITION] != 0.0:
        return False
    kind = int(rp[RP_KIND])
    if kind == MOVE:
        return rs[RS_MOVE_NM] == rp[RP_OFFSET_NM] and rs[RS_MOVE_V] == 0.0
    if kind == RASTER:
        return _raster(rp, rs, 0.0)[2]
    return False


def holds(rp, rs):
    """:func:`reference_holds` in plain Python (the daemon's status; no compilation there)."""
    if rs[RS_TRANSITION] != 0.0:
        return False
    kind = int(rp[RP_KIND])
    if kind == MOVE:
        return bool(rs[RS_MOVE_NM] == rp[RP_OFFSET_NM] and rs[RS_MOVE_V] == 0.0)
    if kind == RASTER:
        return bool(_raster_at.py_func(rs[RS_T_S], rs[RS_OFFSET_NM], rs[RS_AMPLITUDE_NM], rp[RP_FREQ0],
                                       rp[RP_RASTER_USABLE], rp[RP_RASTER_LINES], rp[RP_RASTER_SAW])[2])
    return False


def position_speed(rp, rs, y_nm):
    """``(y_r, speed)`` now in plain Python (nm, nm/s): a move's state, a raster's profile; other kinds: ``y_nm``, 0."""
    kind = int(rp[RP_KIND])
    if rs[RS_TRANSITION] == 0.0 and kind == MOVE:
        return float(rs[RS_MOVE_NM]), float(rs[RS_MOVE_V])
    if rs[RS_TRANSITION] == 0.0 and kind == RASTER:
        T = rp[RP_PERIOD_S]
        y0, y1 = (_raster_at.py_func(rs[RS_T_S] + dt, rs[RS_OFFSET_NM], rs[RS_AMPLITUDE_NM], rp[RP_FREQ0], rp[RP_RASTER_USABLE],
                                     rp[RP_RASTER_LINES], rp[RP_RASTER_SAW])[0] for dt in (0.0, T))
        return float(y0), float((y1 - y0) / T)
    return float(y_nm), 0.0


@kernel
def reference_in_line(rp, rs):
    """True when this sample is in the usable (constant-speed) part of a raster line (telemetry FLAG_LINE)."""
    if rs[RS_TRANSITION] != 0.0 or int(rp[RP_KIND]) != RASTER:
        return False
    return _raster(rp, rs, 0.0)[1]


@kernel
def reference_on_target(rp, rs):
    """On target: ``|e|`` has stayed within ``RP_ON_TARGET_NM`` for ``RP_SETTLE_S`` (half a sample of tolerance)
    while the reference holds (:func:`reference_track` times it)."""
    t = rs[RS_ONT_S]
    return t > 0.0 and t >= rp[RP_SETTLE_S] - 0.5 * rp[RP_PERIOD_S]


def on_target(rp, rs):
    """:func:`reference_on_target` in plain Python (the daemon's status)."""
    return bool(reference_on_target.py_func(rp, rs))


@kernel
def reference_track(rp, rs, e):
    """Time on target: ``RS_ONT_S`` grows by a period while the reference holds and ``|e| <= RP_ON_TARGET_NM``,
    else it is 0 (a NaN error included)."""
    if reference_holds(rp, rs) and abs(e) <= rp[RP_ON_TARGET_NM]:
        rs[RS_ONT_S] += rp[RP_PERIOD_S]
    else:
        rs[RS_ONT_S] = 0.0
