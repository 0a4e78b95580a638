"""Reference trajectories: the eq. (25) sine, the multi-sine y_m, step,
triangle and samples from a file.

A reference is a parameter vector ``rp`` (changeable between two samples, see
:mod:`piezo_rt.runtime.loop`) and a state vector ``rs`` advanced by :func:`reference_step`.
Phase is accumulated, so a change of frequency is continuous; a change of
amplitude or offset is slewed at ``RP_SLEW_NM_S`` (bumpless).
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel

SINE, STEP, TRIANGLE, SAMPLES = 0, 1, 2, 3
KINDS = {"sine": SINE, "multisine": SINE, "step": STEP, "triangle": TRIANGLE, "file": SAMPLES}
MAX_FREQS = 8

# rp layout
RP_KIND, RP_OFFSET_NM, RP_AMPLITUDE_NM, RP_PHASE_RAD, RP_PERIOD_S, RP_SLEW_NM_S, \
    RP_STEP_TIME_S, RP_SAMPLE_RATE_HZ, RP_NFREQ = range(9)
RP_FREQ0 = 9
RP_SIZE = RP_FREQ0 + MAX_FREQS
# rs layout
RS_T_S, RS_AMPLITUDE_NM, RS_OFFSET_NM, RS_INDEX = range(4)
RS_PHASE0 = 4
RS_K = RS_PHASE0 + MAX_FREQS     # sample counter: t = k T, not a sum of T (no drift)
RS_SIZE = RS_K + 1


def make_params(kind, offset_nm, amplitude_nm, freqs_hz, phase_rad, period_s,
                slew_nm_s=np.inf, step_time_s=0.0, sample_rate_hz=0.0):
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
        Rate at which amplitude and offset changes are applied.
    step_time_s : float
        Time of the step (kind 'step').
    sample_rate_hz : float
        Rate of the samples (kind 'file').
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
    freqs = list(freqs_hz)
    if len(freqs) > MAX_FREQS:
        raise ValueError(f"at most {MAX_FREQS} frequencies, got {len(freqs)}")
    rp[RP_NFREQ] = len(freqs)
    rp[RP_FREQ0:RP_FREQ0 + len(freqs)] = freqs
    return rp


def arrays(rcfg, period_s):
    """``(rp, rs, samples)`` for a :class:`~piezo_rt.config.ReferenceConfig` at the sample period."""
    rp = make_params(rcfg.kind, rcfg.offset_nm, rcfg.amplitude_nm, rcfg.freqs_hz, rcfg.phase_rad,
                     period_s, slew_nm_s=rcfg.slew_nm_s, step_time_s=rcfg.step_time_s,
                     sample_rate_hz=rcfg.file_rate_hz)
    samples = np.loadtxt(rcfg.file, dtype=float, ndmin=1) if rcfg.kind == "file" else np.zeros(1)
    return rp, make_state(rp), samples


def make_state(rp):
    """Initial reference state for ``rp`` (t = 0, amplitude and offset at target)."""
    rs = np.zeros(RS_SIZE)
    rs[RS_AMPLITUDE_NM] = rp[RP_AMPLITUDE_NM]
    rs[RS_OFFSET_NM] = rp[RP_OFFSET_NM]
    n = int(rp[RP_NFREQ])
    rs[RS_PHASE0:RS_PHASE0 + n] = rp[RP_PHASE_RAD]
    return rs


@kernel
def _slew(now, target, step):
    if target > now + step:
        return now + step
    if target < now - step:
        return now - step
    return target


@kernel
def reference_value(rp, rs, samples):
    """``y_r`` at the current state, nm (does not advance)."""
    kind = int(rp[RP_KIND])
    amp = rs[RS_AMPLITUDE_NM]
    off = rs[RS_OFFSET_NM]
    if kind == SINE:
        acc = 0.0
        for i in range(int(rp[RP_NFREQ])):
            acc += np.sin(rs[RS_PHASE0 + i])
        return off + amp * acc
    if kind == STEP:  # half a sample of tolerance: the step lands on the sample nearest step_time_s
        return off + (amp if rs[RS_T_S] >= rp[RP_STEP_TIME_S] - 0.5 * rp[RP_PERIOD_S] else 0.0)
    if kind == TRIANGLE:
        # phase measured like the sine: 1.5π is the bottom, 0.5π the top
        ph = (rs[RS_PHASE0] - 1.5 * np.pi) / (2 * np.pi)
        ph = ph - np.floor(ph)
        tri = 4.0 * ph - 1.0 if ph < 0.5 else 3.0 - 4.0 * ph
        return off + amp * tri
    # SAMPLES, played at their own rate, held between samples, repeated
    n = samples.shape[0]
    i = int(rs[RS_INDEX]) % n
    return off + amp * samples[i]


@kernel
def reference_advance(rp, rs):
    """Advance the reference state by one sample period (phase, slewed amplitude/offset, time)."""
    T = rp[RP_PERIOD_S]
    step = rp[RP_SLEW_NM_S] * T
    rs[RS_AMPLITUDE_NM] = _slew(rs[RS_AMPLITUDE_NM], rp[RP_AMPLITUDE_NM], step)
    rs[RS_OFFSET_NM] = _slew(rs[RS_OFFSET_NM], rp[RP_OFFSET_NM], step)
    two_pi = 2.0 * np.pi
    for i in range(int(rp[RP_NFREQ])):
        ph = rs[RS_PHASE0 + i] + two_pi * rp[RP_FREQ0 + i] * T
        if ph >= two_pi:  # keep the argument small: sin of a large argument is slow
            ph -= two_pi * np.floor(ph / two_pi)
        rs[RS_PHASE0 + i] = ph
    k = rs[RS_K] + 1.0
    rs[RS_K] = k
    rs[RS_T_S] = k * T
    if rp[RP_SAMPLE_RATE_HZ] > 0.0:
        rs[RS_INDEX] = np.floor(k * T * rp[RP_SAMPLE_RATE_HZ] + 1e-9)


@kernel
def reference_step(rp, rs, samples):
    """Return ``y_r`` for this sample, nm, then advance the state by one period."""
    y = reference_value(rp, rs, samples)
    reference_advance(rp, rs)
    return y


@kernel
def reference_derivative(rp, rs, samples, order):
    """Analytic ``d^k y_r/dt^k`` (nm/s^k) of a sine/multi-sine at the current state.

    Returns 0 for the other kinds when ``order >= 1`` (piecewise constant or
    piecewise linear references are not differentiable everywhere).
    """
    if int(rp[RP_KIND]) != SINE:
        return reference_value(rp, rs, samples) if order == 0 else 0.0
    acc = 0.0
    for i in range(int(rp[RP_NFREQ])):
        w = 2.0 * np.pi * rp[RP_FREQ0 + i]
        acc += w**order * np.sin(rs[RS_PHASE0 + i] + order * 0.5 * np.pi)
    if order == 0:
        return rs[RS_OFFSET_NM] + rs[RS_AMPLITUDE_NM] * acc
    return rs[RS_AMPLITUDE_NM] * acc
