"""The learned feedforward in the hard loop: one period of command correction, played and learned (kernels).

The table is the period's correction as its harmonics, ``c(x) = Σ_m Re(C_m e^{j2π m x})`` with ``x`` the
reference's phase in periods (``CS_L_TAB``; a period need not be a whole number of samples: the phase is
continuous). It is added to the **command**, after the notch filters and before the safety chain (the output and
slew limits hold it). Per sample the work is O(1), whatever the number of harmonics:

* **play**: ``c`` is synthesised on ``M`` points of the period (``OD_L_M``, a power of two, at least three per
  cycle of the highest harmonic) and read by linear interpolation at ``x``;
* **learn**: the error is binned on the same points (the interpolation's transpose: ``(1 - f) e`` and ``f e``
  into the two points around ``x``, their weights beside them); the update reads each point's weighted mean,
  the error resampled on the points (M is at most the samples of a period, so every point has samples).

At the end of a clean period (``OD_L_PERIODS`` of them) the **update** ``C_m ← Q_m C_m + H_m E_m`` (``H_m = -α
Q_m / G_model(f_m)``, :mod:`piezo_rt.runtime.learning_design`; ``E_m`` the binned error's FFT line) and the new
table's synthesis (an inverse FFT) run as a job of ``OD_L_JOB_K`` items a sample over the next period (sized so
that it ends within it), which plays the old table and is not learned from; the new table takes over at the
following period boundary (double buffered). The table is bounded: ``Σ|C_m| ≤ OD_L_BOUND_V``.

Safe learning: nothing is learned from a period with missed samples or while ramping; a trip clears the table; a
new reference (kind, amplitude, offset, phase, frequencies, sample rate or generation) clears it and stops
learning, unless it comes with its own learning block (designed at run time, ``OD_LP``: then the table is cleared
and learning restarts on the new reference, from its start after its transition); a change of the controller's law
or gains clears it. Outside the reference's periodic part
(``OD_L_T0_S`` .. ``OD_L_T1_S``: a raster's run-in and its run-out and hold) nothing is played or learned.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from . import reference as ref
from .layout import (CS_L_ACTIVE, CS_L_BANK, CS_L_BIN, CS_L_CLEARED, CS_L_CORR_V, CS_L_E2, CS_L_GROUP, CS_L_INIT,
                     CS_L_JOB, CS_L_JOB_I, CS_L_JOB_NS, CS_L_JOB_TOTAL, CS_L_LAST_E_NM, CS_L_LP, CS_L_NE, CS_L_NS,
                     CS_L_PERIODS, CS_L_PLAY, CS_L_RESETS, CS_L_SYNTH, CS_L_T_S, CS_L_TAB, CS_L_VALID, CS_L_WBIN, CS_L_WORK,
                     CS_L_X, LP_KI_SMC, LP_LAW, LP_T_S, MAX_HARMONICS, MAX_TABLE, OD_L_BOUND_V, OD_L_H, OD_L_HARM, OD_L_JOB_K,
                     OD_L_LOGM, OD_L_M, OD_L_NH, OD_L_ON, OD_L_PERIODS, OD_L_Q, OD_L_REV, OD_L_RP, OD_L_T0_S,
                     OD_L_T1_S, OD_L_TW, OD_L_DX, OD_LP, OD_LP_PENDING, TRIP_NONE, TRIP_SIGNAL, TRIP_STOP)

#: the rp entries that name the reference learned
_RP_SIGNATURE = ((ref.RP_KIND, ref.RP_OFFSET_NM, ref.RP_AMPLITUDE_NM, ref.RP_PHASE_RAD, ref.RP_SAMPLE_RATE_HZ,
                  ref.RP_NFREQ, ref.RP_GENERATION) + tuple(range(ref.RP_FREQ0, ref.RP_FREQ0 + ref.MAX_FREQS)))

#: the update's phases (CS_L_JOB), in order: the binned error into the workspace (bit-reversed), its FFT, the
#: harmonics' update, the workspace cleared, the harmonics placed (bounded), the inverse FFT, the new table out;
#: then it waits for the period boundary to swap the banks
(JOB_NONE, JOB_COPY, JOB_FFT, JOB_UPDATE, JOB_ZERO, JOB_PLACE, JOB_IFFT, JOB_OUT, JOB_SWAP) = range(9)
#: the bank's stride in CS_L_PLAY
BANK = MAX_TABLE + 1


def job_items(m_points, n_harmonics):
    """Work items of one update (a point copied, a butterfly, a harmonic): the job's size per period."""
    logm = int(round(np.log2(m_points)))
    return 3 * m_points + m_points * logm + 2 * n_harmonics


@kernel
def learning_reset(od, cs):
    """Clear the table and the learning's progress (the phase keeps running with the reference). O(M): only on a
    trip or a change, never per sample. Only the design's ``M + 1`` points of the banks and bins are ever written,
    and they are cleared here before another design is taken, so the points beyond stay 0."""
    for i in range(2 * MAX_HARMONICS):
        cs[CS_L_TAB + i] = 0.0
    for i in range(int(od[OD_L_M]) + 1):
        cs[CS_L_PLAY + i] = 0.0
        cs[CS_L_PLAY + BANK + i] = 0.0
        cs[CS_L_BIN + i] = 0.0
        cs[CS_L_WBIN + i] = 0.0
    cs[CS_L_JOB] = JOB_NONE
    cs[CS_L_SYNTH] = 0.0
    cs[CS_L_GROUP] = 0.0
    cs[CS_L_NS] = 0.0
    cs[CS_L_PERIODS] = 0.0
    cs[CS_L_VALID] = 0.0          # the period under way is not learned from
    cs[CS_L_CORR_V] = 0.0
    cs[CS_L_RESETS] += 1.0
    cs[CS_L_CLEARED] = 1.0


@kernel
def _butterfly(od, cs, j, logm, sign):
    """Butterfly ``j`` of a radix-2 FFT in place on the bit-reversed workspace (``sign`` +1: forward, the twiddles
    ``e^{-j2π t/M}``; -1: inverse, unscaled)."""
    s = j >> (logm - 1)                    # the stage (M/2 butterflies each)
    b = j & ((1 << (logm - 1)) - 1)
    half = 1 << s
    pos = b & (half - 1)
    i = ((b >> s) << (s + 1)) + pos
    k = i + half
    t = pos << (logm - 1 - s)
    wr = od[OD_L_TW + 2 * t]
    wi = sign * od[OD_L_TW + 2 * t + 1]
    a = CS_L_WORK + 2 * i
    c = CS_L_WORK + 2 * k
    xr = cs[c] * wr - cs[c + 1] * wi
    xi = cs[c] * wi + cs[c + 1] * wr
    cs[c] = cs[a] - xr
    cs[c + 1] = cs[a + 1] - xi
    cs[a] += xr
    cs[a + 1] += xi


@kernel
def _job_items(od, cs, count):
    """``count`` items of the update under way (its phase and item read once); advances its phases."""
    phase = int(cs[CS_L_JOB])
    j = int(cs[CS_L_JOB_I])
    m = int(od[OD_L_M])
    logm = int(od[OD_L_LOGM])
    nh = int(od[OD_L_NH])
    for _ in range(count):
        n = m
        if phase == JOB_COPY:               # the binned error resampled on the points, into bit-reversed order
            v = cs[CS_L_BIN + j]
            w = cs[CS_L_WBIN + j]
            cs[CS_L_BIN + j] = 0.0
            cs[CS_L_WBIN + j] = 0.0
            if j == 0:
                v += cs[CS_L_BIN + m]
                w += cs[CS_L_WBIN + m]
                cs[CS_L_BIN + m] = 0.0
                cs[CS_L_WBIN + m] = 0.0
            r = int(od[OD_L_REV + j])
            cs[CS_L_WORK + 2 * r] = v / w if w > 0.0 else 0.0
            cs[CS_L_WORK + 2 * r + 1] = 0.0
        elif phase == JOB_FFT or phase == JOB_IFFT:
            _butterfly(od, cs, j, logm, 1.0 if phase == JOB_FFT else -1.0)
            n = logm * (m >> 1)
        elif phase == JOB_UPDATE:           # C ← Q C + H E, E the line of the period's error (2/M Σ ê e^{-jθ})
            n = nh
            scale = 2.0 / m
            h = int(od[OD_L_HARM + j])
            er, ei = cs[CS_L_WORK + 2 * h] * scale, cs[CS_L_WORK + 2 * h + 1] * scale
            hr, hi = od[OD_L_H + 2 * j], od[OD_L_H + 2 * j + 1]
            q = od[OD_L_Q + j]
            cr = q * cs[CS_L_TAB + 2 * j] + hr * er - hi * ei
            ci = q * cs[CS_L_TAB + 2 * j + 1] + hr * ei + hi * er
            cs[CS_L_TAB + 2 * j] = cr
            cs[CS_L_TAB + 2 * j + 1] = ci
            cs[CS_L_JOB_TOTAL] += np.sqrt(cr * cr + ci * ci)
        elif phase == JOB_ZERO:
            cs[CS_L_WORK + 2 * j] = 0.0
            cs[CS_L_WORK + 2 * j + 1] = 0.0
        elif phase == JOB_PLACE:            # the bound (|c(x)| <= Σ|C_m| <= bound), the harmonic into its bin
            n = nh
            total = cs[CS_L_JOB_TOTAL]
            bound = od[OD_L_BOUND_V]
            f = bound / total if total > bound else 1.0
            cr = cs[CS_L_TAB + 2 * j] * f
            ci = cs[CS_L_TAB + 2 * j + 1] * f
            cs[CS_L_TAB + 2 * j] = cr
            cs[CS_L_TAB + 2 * j + 1] = ci
            r = int(od[OD_L_REV + int(od[OD_L_HARM + j])])
            cs[CS_L_WORK + 2 * r] = cr
            cs[CS_L_WORK + 2 * r + 1] = ci
        elif phase == JOB_OUT:              # c(i/M) = Re Σ C_m e^{j2π m i/M}, into the bank not playing
            base = CS_L_PLAY + BANK * (1 - int(cs[CS_L_BANK]))
            cs[base + j] = cs[CS_L_WORK + 2 * j]
            if j == 0:
                cs[base + m] = cs[CS_L_WORK]
        else:
            break
        j += 1
        if j >= n:
            j = 0
            phase += 1
    cs[CS_L_JOB] = phase
    cs[CS_L_JOB_I] = j


@kernel
def _start_job(cs, phase):
    cs[CS_L_JOB] = phase
    cs[CS_L_JOB_I] = 0.0
    cs[CS_L_JOB_TOTAL] = 0.0
    cs[CS_L_VALID] = 0.0                    # the period the update runs in plays the old table: not learned from


@kernel
def _period_end(od, cs):
    """The period boundary: the period's error rms; a finished update swaps in; a clean group starts one."""
    ne = cs[CS_L_NE]
    cs[CS_L_LAST_E_NM] = np.sqrt(cs[CS_L_E2] / ne) if ne > 0 else 0.0
    cs[CS_L_E2] = 0.0
    cs[CS_L_NE] = 0.0
    job = cs[CS_L_JOB]
    if job == JOB_SWAP:
        cs[CS_L_BANK] = 1.0 - cs[CS_L_BANK]
        cs[CS_L_JOB] = JOB_NONE
        if cs[CS_L_JOB_NS] > 0.0:           # an update (not a loaded table's synthesis)
            cs[CS_L_PERIODS] += 1.0
            cs[CS_L_CLEARED] = 0.0
        cs[CS_L_VALID] = 1.0
        return
    if job != JOB_NONE:                     # still under way (missed samples took its time): not learned from
        cs[CS_L_VALID] = 0.0
        return
    learned = cs[CS_L_VALID] != 0.0 and cs[CS_L_ACTIVE] != 0.0 and cs[CS_L_NS] > 0.0
    g = cs[CS_L_GROUP] + 1.0 if learned else 0.0
    if g >= od[OD_L_PERIODS]:
        cs[CS_L_JOB_NS] = cs[CS_L_NS]
        cs[CS_L_NS] = 0.0
        cs[CS_L_GROUP] = 0.0
        _start_job(cs, JOB_COPY)
        return
    if g == 0.0 and cs[CS_L_NS] > 0.0:      # the bins restart with the next period
        for i in range(int(od[OD_L_M]) + 1):
            cs[CS_L_BIN + i] = 0.0
            cs[CS_L_WBIN + i] = 0.0
        cs[CS_L_NS] = 0.0
    cs[CS_L_GROUP] = g
    cs[CS_L_VALID] = 1.0


@kernel
def learning_step(lp, od, cs, rs, e, gap, ramping, trip):
    """One sample of the learned feedforward: the correction to add to the command (V); learns from ``e``. O(1).

    Parameters
    ----------
    lp, od, cs : ndarray
        Loop parameters, design vector, controller state (``OD_L_*``, ``CS_L_*``).
    rs : ndarray
        The reference's state: the learning starts with the reference (after a new one's transition), at its phase.
    e : float
        This sample's error, nm.
    gap : int
        Clock edges missed before this sample.
    ramping : bool
        The loop is ramping out: nothing is learned.
    trip : int
        The loop's trip code: a trip clears the table.
    """
    if od[OD_L_ON] == 0.0:
        return 0.0
    if cs[CS_L_INIT] == 0.0:              # the first sample (of the loop, or of a block taken at run time)
        if rs[ref.RS_TRANSITION] != 0.0:  # a new reference on its way to its start: it starts with it
            cs[CS_L_CORR_V] = 0.0
            return 0.0
        cs[CS_L_INIT] = 1.0
        cs[CS_L_ACTIVE] = 1.0
        cs[CS_L_VALID] = 1.0
        x = rs[ref.RS_K] * od[OD_L_DX]    # the reference's phase in periods (0 at its start)
        cs[CS_L_X] = x - np.floor(x)
        cs[CS_L_T_S] = rs[ref.RS_T_S]
        for i in range(LP_LAW, LP_KI_SMC + 1):
            cs[CS_L_LP + i] = lp[i]
    else:                                 # ---- the phase of this sample, in periods
        cs[CS_L_T_S] += lp[LP_T_S] * (1 + gap)
        x = cs[CS_L_X] + od[OD_L_DX] * (1 + gap)
        if gap > 0:                       # the missed edges spoil the period under way (and the one ended)
            cs[CS_L_VALID] = 0.0
        if x >= 1.0:
            x -= np.floor(x)
            _period_end(od, cs)
            if gap > 0:
                cs[CS_L_VALID] = 0.0
        cs[CS_L_X] = x
    if cs[CS_L_ACTIVE] == 0.0:
        return 0.0
    if ramping:
        cs[CS_L_VALID] = 0.0
        if trip != TRIP_NONE and trip != TRIP_STOP and trip != TRIP_SIGNAL and cs[CS_L_CLEARED] == 0.0:
            learning_reset(od, cs)
        return 0.0
    job = cs[CS_L_JOB]
    if job != JOB_NONE:                   # the update under way, a few items a sample
        if job != JOB_SWAP:
            _job_items(od, cs, int(od[OD_L_JOB_K]))
    elif cs[CS_L_SYNTH] != 0.0:           # a loaded table: synthesise it (no update, no bound)
        cs[CS_L_SYNTH] = 0.0
        cs[CS_L_JOB_NS] = 0.0
        _start_job(cs, JOB_ZERO)
        cs[CS_L_JOB_TOTAL] = 0.0
    t = cs[CS_L_T_S]
    if t < od[OD_L_T0_S] or t >= od[OD_L_T1_S]:     # outside the periodic part: nothing played or learned
        cs[CS_L_VALID] = 0.0
        cs[CS_L_CORR_V] = 0.0
        return 0.0
    m = od[OD_L_M]
    p = cs[CS_L_X] * m
    i = int(p)
    f = p - i
    base = CS_L_PLAY + BANK * int(cs[CS_L_BANK])
    c0 = cs[base + i]
    u = c0 + f * (cs[base + i + 1] - c0)
    if cs[CS_L_VALID] != 0.0 and e == e:
        fe = f * e
        cs[CS_L_BIN + i] += e - fe
        cs[CS_L_BIN + i + 1] += fe
        cs[CS_L_WBIN + i] += 1.0 - f
        cs[CS_L_WBIN + i + 1] += f
        cs[CS_L_NS] += 1.0
        cs[CS_L_E2] += e * e
        cs[CS_L_NE] += 1.0
    else:
        cs[CS_L_VALID] = 0.0
    cs[CS_L_CORR_V] = u
    return u


@kernel
def _take_block(od):
    """The pending learning block (``OD_LP``) becomes the running one: its header and filters, its twiddles and bit
    reversal up to its points. O(M), between two samples."""
    n_head = OD_L_TW - OD_L_ON
    for i in range(n_head):
        od[OD_L_ON + i] = od[OD_LP + i]
    m = int(od[OD_L_M])
    for i in range(m):
        od[OD_L_TW + i] = od[OD_LP + OD_L_TW - OD_L_ON + i]
        od[OD_L_REV + i] = od[OD_LP + OD_L_REV - OD_L_ON + i]
    od[OD_LP_PENDING] = 0.0


@kernel
def learning_apply(lp, od, cs, rp, rs):
    """After new parameters were applied: a new reference or controller clears the table (another reference also
    stops the learning: its harmonics and filters were designed for the one in ``OD_L_RP``).

    A new reference that comes with its learning block (``OD_LP_PENDING``: designed at run time by
    :func:`piezo_rt.runtime.learning_design.hand_over`) clears the table and takes the block: learning restarts on
    it (off when the block is off: a move, a step), from the reference's start (``rs``: after its transition).
    """
    if od[OD_LP_PENDING] != 0.0:
        learning_reset(od, cs)
        _take_block(od)
        cs[CS_L_INIT] = 0.0               # learning_step starts it with the reference
        cs[CS_L_ACTIVE] = 0.0
        return
    if od[OD_L_ON] == 0.0 or cs[CS_L_INIT] == 0.0:
        return
    same_ref = True
    for i in _RP_SIGNATURE:
        if rp[i] != od[OD_L_RP + i]:
            same_ref = False
    same_ctl = True
    for i in range(LP_LAW, LP_KI_SMC + 1):
        if lp[i] != cs[CS_L_LP + i]:
            same_ctl = False
        cs[CS_L_LP + i] = lp[i]
    if cs[CS_L_ACTIVE] != 0.0 and not (same_ref and same_ctl):
        learning_reset(od, cs)
    cs[CS_L_ACTIVE] = 1.0 if same_ref else 0.0
