"""Safety chain between the law and the amplifier: NaN and sensor-range trips, the missed-sample policy,
output clamp and slew-rate limit, the following-error and oscillation trips, and the ramp to 0 V.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from . import filters
from .layout import (FLAG_CLAMPED, FLAG_SLEW, LAW_OPEN_LOOP, LP_LAW, LP_MAX_ERROR_NM, LP_MAX_ERROR_SAMPLES,
                     LP_MAX_LATE_PER_S, LP_MAX_LATE_ROW, LP_RAMP_SAMPLES, LP_SENSOR_MAX_V, LP_SENSOR_MIN_V,
                     LP_SLEW_V, LP_T_S, LP_U_MAX_V, LP_U_MIN_V, LP_UHF_DECAY, LP_UHF_MAX_MS, OD_HP, SS_ERR_RUN,
                     SS_FLAGS, SS_HP0, SS_LATE_ROW, SS_LATE_WINDOW, SS_SAT_DIR, SS_SIZE, SS_UHF_MS, SS_WINDOW_LEFT,
                     TRIP_FOLLOWING, TRIP_LATE_RATE, TRIP_LATE_ROW, TRIP_NAN, TRIP_NONE, TRIP_OSCILLATION,
                     TRIP_SENSOR_RANGE)


def new_state(lp):
    """A fresh safety state for the parameters ``lp``: no late samples counted, a full one-second window."""
    ss = np.zeros(SS_SIZE)
    ss[SS_WINDOW_LEFT] = round(1.0 / lp[LP_T_S])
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


@kernel
def check_motion(lp, od, ss, e, u):
    """Following-error and oscillation trips on this sample's error and limited command. Returns a TRIP_* code.

    Following error: ``|e| > safety.max_error_nm`` for ``safety.max_error_s``
    (not in open loop, where e has no meaning). Oscillation: the mean square of
    the command above 1 kHz (second-order high-pass, exponential window of
    ``safety.u_hf_window_s``) above ``safety.max_u_hf_rms_v`` squared.
    """
    if abs(e) > lp[LP_MAX_ERROR_NM] and int(lp[LP_LAW]) != LAW_OPEN_LOOP:
        ss[SS_ERR_RUN] += 1.0
    else:
        ss[SS_ERR_RUN] = 0.0
    hp = filters.biquad(od, OD_HP, ss, SS_HP0, u)
    a = lp[LP_UHF_DECAY]
    ss[SS_UHF_MS] = a * ss[SS_UHF_MS] + (1.0 - a) * hp * hp
    if ss[SS_ERR_RUN] >= lp[LP_MAX_ERROR_SAMPLES]:
        return TRIP_FOLLOWING
    if ss[SS_UHF_MS] > lp[LP_UHF_MAX_MS]:
        return TRIP_OSCILLATION
    return TRIP_NONE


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
