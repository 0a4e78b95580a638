"""The learned feedforward in the hard loop: one period of command correction, played and learned (kernels).

The table is the period's correction as its harmonics: ``c(x) = Σ_m Re(C_m e^{j2π m x})`` with ``x`` the
reference's phase in periods (a period need not be a whole number of samples: the phase is continuous). It is
added to the **command**, after the notch filters and before the safety chain (the output and slew limits hold
it). Each sample the error's lines are accumulated, ``E_m += e·e^{-j2π m x}``; at the end of a clean period
(``OD_L_PERIODS`` of them) every harmonic is updated at once, ``C_m ← Q_m C_m + H_m E_m`` (``H_m = -α Q_m /
G_model(f_m)``, :mod:`piezo_rt.runtime.learning_design`), and the table is bounded: ``Σ|C_m| ≤ OD_L_BOUND_V``.
The phasors ``e^{j2π m x}`` advance by one complex product a sample and are recomputed from ``x`` at each
period boundary and after missed samples (no drift).

Safe learning: nothing is learned from a period with missed samples or while ramping; a trip clears the table; a
new reference (kind, amplitude, offset, phase, frequencies, sample rate or generation) clears it and stops
learning; a change of the controller's law or gains clears it.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from . import reference as ref
from .layout import (CS_L_ACTIVE, CS_L_CLEARED, CS_L_CORR_V, CS_L_E, CS_L_E2, CS_L_GROUP, CS_L_INIT,
                     CS_L_LAST_E_NM, CS_L_LP, CS_L_NE, CS_L_NS, CS_L_PERIODS, CS_L_RESETS, CS_L_TAB, CS_L_VALID,
                     CS_L_X, CS_L_Z, LP_KI_SMC, LP_LAW, OD_L_BOUND_V, OD_L_DX, OD_L_H, OD_L_HARM, OD_L_NH, OD_L_ON,
                     OD_L_PERIODS, OD_L_Q, OD_L_RP, OD_L_W, TRIP_NONE, TRIP_SIGNAL, TRIP_STOP)

#: the rp entries that name the reference learned
_RP_SIGNATURE = ((ref.RP_KIND, ref.RP_OFFSET_NM, ref.RP_AMPLITUDE_NM, ref.RP_PHASE_RAD, ref.RP_SAMPLE_RATE_HZ,
                  ref.RP_NFREQ, ref.RP_GENERATION) + tuple(range(ref.RP_FREQ0, ref.RP_FREQ0 + ref.MAX_FREQS)))


@kernel
def learning_reset(od, cs):
    """Clear the table and the learning's progress (the phase keeps running with the reference)."""
    for i in range(2 * int(od[OD_L_NH])):
        cs[CS_L_TAB + i] = 0.0
        cs[CS_L_E + i] = 0.0
    cs[CS_L_GROUP] = 0.0
    cs[CS_L_NS] = 0.0
    cs[CS_L_PERIODS] = 0.0
    cs[CS_L_VALID] = 0.0          # the period under way is not learned from
    cs[CS_L_CORR_V] = 0.0
    cs[CS_L_RESETS] += 1.0
    cs[CS_L_CLEARED] = 1.0


@kernel
def _phasors(od, cs, x):
    """``e^{j2π m x}`` of every harmonic, from the phase itself."""
    for i in range(int(od[OD_L_NH])):
        a = 2.0 * np.pi * od[OD_L_HARM + i] * x
        cs[CS_L_Z + 2 * i] = np.cos(a)
        cs[CS_L_Z + 2 * i + 1] = np.sin(a)


@kernel
def _update(od, cs):
    """``C_m ← Q_m C_m + H_m E_m`` with ``E_m`` the lines of the samples accumulated, then the bound."""
    nh = int(od[OD_L_NH])
    if cs[CS_L_NS] <= 0.0:
        return
    scale = 2.0 / cs[CS_L_NS]
    total = 0.0
    for i in range(nh):
        er, ei = cs[CS_L_E + 2 * i] * scale, cs[CS_L_E + 2 * i + 1] * scale
        hr, hi = od[OD_L_H + 2 * i], od[OD_L_H + 2 * i + 1]
        q = od[OD_L_Q + i]
        cr = q * cs[CS_L_TAB + 2 * i] + hr * er - hi * ei
        ci = q * cs[CS_L_TAB + 2 * i + 1] + hr * ei + hi * er
        cs[CS_L_TAB + 2 * i] = cr
        cs[CS_L_TAB + 2 * i + 1] = ci
        total += np.sqrt(cr * cr + ci * ci)
    bound = od[OD_L_BOUND_V]
    if total > bound and total > 0.0:     # |c(x)| <= Σ|C_m| <= bound
        f = bound / total
        for i in range(2 * nh):
            cs[CS_L_TAB + i] *= f


@kernel
def _period_end(od, cs):
    """The period boundary: the period's error rms; a clean period (group) updates the table."""
    ne = cs[CS_L_NE]
    cs[CS_L_LAST_E_NM] = np.sqrt(cs[CS_L_E2] / ne) if ne > 0 else 0.0
    cs[CS_L_E2] = 0.0
    cs[CS_L_NE] = 0.0
    learned = cs[CS_L_VALID] != 0.0 and cs[CS_L_ACTIVE] != 0.0 and cs[CS_L_NS] > 0.0
    g = cs[CS_L_GROUP] + 1.0 if learned else 0.0
    if g >= od[OD_L_PERIODS]:
        _update(od, cs)
        cs[CS_L_PERIODS] += 1.0
        cs[CS_L_CLEARED] = 0.0
        g = 0.0
    if g == 0.0:
        for i in range(2 * int(od[OD_L_NH])):
            cs[CS_L_E + i] = 0.0
        cs[CS_L_NS] = 0.0
    cs[CS_L_GROUP] = g
    cs[CS_L_VALID] = 1.0


@kernel
def learning_step(lp, od, cs, e, gap, ramping, trip):
    """One sample of the learned feedforward: the correction to add to the command (V); learns from ``e``.

    Parameters
    ----------
    lp, od, cs : ndarray
        Loop parameters, design vector, controller state (``OD_L_*``, ``CS_L_*``).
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
    nh = int(od[OD_L_NH])
    if cs[CS_L_INIT] == 0.0:              # the loop's first sample: phase 0
        cs[CS_L_INIT] = 1.0
        cs[CS_L_ACTIVE] = 1.0
        cs[CS_L_VALID] = 1.0
        cs[CS_L_X] = 0.0
        _phasors(od, cs, 0.0)
        for i in range(LP_LAW, LP_KI_SMC + 1):
            cs[CS_L_LP + i] = lp[i]
    else:                                 # ---- the phase of this sample, in periods
        x = cs[CS_L_X] + od[OD_L_DX] * (1 + gap)
        if x >= 1.0:
            x -= np.floor(x)
            cs[CS_L_X] = x
            if gap > 0:                   # the missed edges spoil the period that ended and the one begun
                cs[CS_L_VALID] = 0.0
            _period_end(od, cs)
            if gap > 0:
                cs[CS_L_VALID] = 0.0
            _phasors(od, cs, x)
        else:
            cs[CS_L_X] = x
            if gap > 0:
                cs[CS_L_VALID] = 0.0
                _phasors(od, cs, x)
            else:
                for i in range(nh):
                    zr, zi = cs[CS_L_Z + 2 * i], cs[CS_L_Z + 2 * i + 1]
                    wr, wi = od[OD_L_W + 2 * i], od[OD_L_W + 2 * i + 1]
                    cs[CS_L_Z + 2 * i] = zr * wr - zi * wi
                    cs[CS_L_Z + 2 * i + 1] = zr * wi + zi * wr
    if cs[CS_L_ACTIVE] == 0.0:
        return 0.0
    if ramping:
        cs[CS_L_VALID] = 0.0
        if trip != TRIP_NONE and trip != TRIP_STOP and trip != TRIP_SIGNAL and cs[CS_L_CLEARED] == 0.0:
            learning_reset(od, cs)
        return 0.0
    learn = cs[CS_L_VALID] != 0.0 and e == e
    if not learn:
        cs[CS_L_VALID] = 0.0
    u = 0.0
    for i in range(nh):
        zr, zi = cs[CS_L_Z + 2 * i], cs[CS_L_Z + 2 * i + 1]
        u += cs[CS_L_TAB + 2 * i] * zr - cs[CS_L_TAB + 2 * i + 1] * zi
        if learn:
            cs[CS_L_E + 2 * i] += e * zr          # e · conj(z)
            cs[CS_L_E + 2 * i + 1] -= e * zi
    if learn:
        cs[CS_L_NS] += 1.0
        cs[CS_L_E2] += e * e
        cs[CS_L_NE] += 1.0
    cs[CS_L_CORR_V] = u
    return u


@kernel
def learning_apply(lp, od, cs, rp):
    """After new parameters were applied: a new reference or controller clears the table (another reference also
    stops the learning: its harmonics and filters were designed for the one in ``OD_L_RP``)."""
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
