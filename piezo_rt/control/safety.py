"""Safety chain between the law and the amplifier: NaN and sensor-range trips, the missed-sample policy,
output clamp and slew-rate limit, the following-error, oscillation and chatter trips, and the ramp to 0 V.

Instability is caught at any frequency (docs/safety.md): the following error by the envelope of
|e|, the oscillation above 1 kHz in the command, and from 100 Hz up in the error, by what the
reference's own content there cannot explain. All of it is recursive, O(1) per sample.
"""

from __future__ import annotations

import numpy as np

from ..jit import hot_kernel, kernel
from ..metrics import E_HF_REFERENCE_GAIN
from . import filters
from .layout import (FLAG_CLAMPED, FLAG_SLEW, LAW_OPEN_LOOP, LP_CHATTER_MS, LP_CHATTER_SAMPLES, LP_EHF_MAX_MS,
                     LP_LAW, LP_MAX_ERROR_GAP, LP_MAX_ERROR_NM, LP_MAX_ERROR_SAMPLES, LP_MAX_LATE_PER_S,
                     LP_MAX_LATE_ROW, LP_RAMP_SAMPLES, LP_SENSOR_MAX_V, LP_SENSOR_MIN_V, LP_SLEW_V, LP_T_S,
                     LP_U_MAX_V, LP_U_MIN_V, LP_UHF_DECAY, LP_UHF_MAX_MS, OD_HP, OD_HP_E, SS_CHATTER_RUN, SS_EHF_MS,
                     SS_ERR_GAP, SS_ERR_RUN, SS_FLAGS, SS_HP0, SS_HPE0, SS_HPR0, SS_LATE_ROW, SS_LATE_WINDOW,
                     SS_RHF_MS, SS_SAT_DIR, SS_SIZE, SS_UHF_MS, SS_WINDOW_LEFT, TRIP_CHATTER, TRIP_ERROR_OSCILLATION,
                     TRIP_FOLLOWING, TRIP_LATE_RATE, TRIP_LATE_ROW, TRIP_NAN, TRIP_NONE, TRIP_OSCILLATION,
                     TRIP_SENSOR_RANGE)

#: squared, as the kernel compares mean squares
_REF_GAIN2 = E_HF_REFERENCE_GAIN * E_HF_REFERENCE_GAIN


def new_state(lp):
    """A fresh safety state for the parameters ``lp``: no late samples counted, a full one-second window,
    no error above the following-error limit yet."""
    ss = np.zeros(SS_SIZE)
    ss[SS_WINDOW_LEFT] = round(1.0 / lp[LP_T_S])
    ss[SS_ERR_GAP] = 1e18
    return ss


@kernel
def check_input(lp, ss, ai_v, late):
    """Trip checks on this sample's input. Returns a TRIP_* code (0: fine).

    ``late`` is the number of missed/late clocks the backend reported for this cycle.
    """
    # missed-sample policy: N in a row, or M in a one-second window of clock edges
    if late > 0:
        ss[SS_LATE_ROW] += late
        ss[SS_LATE_WINDOW] += late
    else:
        ss[SS_LATE_ROW] = 0.0
    if ss[SS_LATE_ROW] >= lp[LP_MAX_LATE_ROW]:
        return TRIP_LATE_ROW
    if ss[SS_LATE_WINDOW] >= lp[LP_MAX_LATE_PER_S]:
        return TRIP_LATE_RATE
    ss[SS_WINDOW_LEFT] -= late if late > 0 else 1.0     # the edges this cycle took (HWTSP: 1 + missed)
    if ss[SS_WINDOW_LEFT] <= 0.0:                       # the window closes after its last edge was counted
        ss[SS_WINDOW_LEFT] = np.floor(1.0 / lp[LP_T_S] + 0.5)
        ss[SS_LATE_WINDOW] = 0.0
    if ai_v != ai_v:
        return TRIP_NAN
    if ai_v < lp[LP_SENSOR_MIN_V] or ai_v > lp[LP_SENSOR_MAX_V]:
        return TRIP_SENSOR_RANGE
    return TRIP_NONE


@kernel
def limit_output(lp, ss, u, u_prev):
    """Clamp to ``[u_min, u_max]`` and slew-limit against ``u_prev``.

    Sets the flag bits in ``ss[SS_FLAGS]`` and the direction the limits held the
    command in ``ss[SS_SAT_DIR]`` (+1 from above, -1 from below, 0: not held),
    which the integral's anti-windup reads next sample.
    """
    flags = 0
    held = 0.0
    if u > lp[LP_U_MAX_V]:
        u = lp[LP_U_MAX_V]
        flags |= FLAG_CLAMPED
        held = 1.0
    elif u < lp[LP_U_MIN_V]:
        u = lp[LP_U_MIN_V]
        flags |= FLAG_CLAMPED
        held = -1.0
    step = lp[LP_SLEW_V]
    if u > u_prev + step:
        u = u_prev + step
        flags |= FLAG_SLEW
        held = 1.0
    elif u < u_prev - step:
        u = u_prev - step
        flags |= FLAG_SLEW
        held = -1.0
    ss[SS_FLAGS] = flags
    ss[SS_SAT_DIR] = held
    return u


@hot_kernel
def check_motion(lp, od, ss, e, u, yr):
    """Following-error, oscillation and chatter trips on this sample. Returns a TRIP_* code.

    ``e`` error (nm), ``u`` the limited command (V), ``yr`` the reference (nm).

    Following error (not in open loop, where e has no meaning): the envelope of
    |e|, its peak held for half a period at ``metrics.E_HF_HZ``
    (``LP_MAX_ERROR_GAP`` samples), above ``safety.max_error_nm`` for
    ``safety.max_error_s``: the samples over the limit, with gaps no longer
    than the hold, span that long. An oscillation whose every half period
    crosses the limit trips; one transient does not.

    Oscillation in the command: its mean square above 1 kHz (second-order
    high-pass, exponential window of ``safety.u_hf_window_s``) above
    ``safety.max_u_hf_rms_v`` squared. Chatter: that mean square above
    ``(metrics.CHATTER_FRACTION x max_u_hf_rms_v)²``, counted in
    ``SS_CHATTER_RUN`` samples; a trip after ``safety.max_chatter_s`` when set.

    Oscillation in the error (closed loop): the mean squares, in the same
    window, of the error and of the reference through one second-order
    high-pass at 100 Hz; what the reference's content can explain,
    ``metrics.E_HF_REFERENCE_GAIN²`` times its mean square (a tracking error
    ``S(z) y_r`` with ``|S| <= 4``), is taken off, and the rest
    (:func:`e_hf_ms`) above ``safety.max_e_hf_rms_nm`` squared trips.
    """
    closed = int(lp[LP_LAW]) != LAW_OPEN_LOOP
    gap = ss[SS_ERR_GAP] + 1.0                  # samples since the last one over the limit
    if closed and abs(e) > lp[LP_MAX_ERROR_NM]:
        if gap <= lp[LP_MAX_ERROR_GAP]:
            ss[SS_ERR_RUN] += gap
        else:
            ss[SS_ERR_RUN] = 1.0
        gap = 0.0
    elif gap > lp[LP_MAX_ERROR_GAP]:
        ss[SS_ERR_RUN] = 0.0
    ss[SS_ERR_GAP] = gap
    a = lp[LP_UHF_DECAY]
    hp = filters.biquad(od, OD_HP, ss, SS_HP0, u)
    ss[SS_UHF_MS] = a * ss[SS_UHF_MS] + (1.0 - a) * hp * hp
    he = filters.biquad(od, OD_HP_E, ss, SS_HPE0, e)
    hr = filters.biquad(od, OD_HP_E, ss, SS_HPR0, yr)
    ss[SS_EHF_MS] = a * ss[SS_EHF_MS] + (1.0 - a) * he * he
    ss[SS_RHF_MS] = a * ss[SS_RHF_MS] + (1.0 - a) * hr * hr
    if ss[SS_UHF_MS] > lp[LP_CHATTER_MS]:
        ss[SS_CHATTER_RUN] += 1.0
    else:
        ss[SS_CHATTER_RUN] = 0.0
    if ss[SS_ERR_RUN] >= lp[LP_MAX_ERROR_SAMPLES]:
        return TRIP_FOLLOWING
    if ss[SS_UHF_MS] > lp[LP_UHF_MAX_MS]:
        return TRIP_OSCILLATION
    if closed and e_hf_ms(ss) > lp[LP_EHF_MAX_MS]:
        return TRIP_ERROR_OSCILLATION
    if lp[LP_CHATTER_SAMPLES] > 0.0 and ss[SS_CHATTER_RUN] >= lp[LP_CHATTER_SAMPLES]:
        return TRIP_CHATTER
    return TRIP_NONE


@kernel
def e_hf_ms(ss):
    """The error's mean square above 100 Hz that the reference does not explain (nm², >= 0; :func:`check_motion`)."""
    r = ss[SS_EHF_MS] - _REF_GAIN2 * ss[SS_RHF_MS]
    return r if r > 0.0 else 0.0


@kernel
def ramp_step(lp, u_start):
    """Step per sample that takes ``u_start`` to 0 V in ``safety.ramp_down_s`` (V)."""
    n = lp[LP_RAMP_SAMPLES]
    if n <= 1.0:
        return abs(u_start) + 1.0
    return abs(u_start) / n + 1e-12


@kernel
def ramp_toward_zero(u_prev, step):
    """Next output of the ramp to 0 V, one ``step`` (V) closer."""
    if u_prev > step:
        return u_prev - step
    if u_prev < -step:
        return u_prev + step
    return 0.0
