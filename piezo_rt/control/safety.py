"""Safety chain between the law and the amplifier: NaN and sensor-range trips,
output clamp, slew-rate limit, missed-sample policy, and the ramp to 0 V.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from .layout import (FLAG_CLAMPED, FLAG_SLEW, LP_MAX_LATE_PER_S, LP_MAX_LATE_ROW, LP_RAMP_SAMPLES,
                     LP_SENSOR_MAX_V, LP_SENSOR_MIN_V, LP_SLEW_V, LP_T_S, LP_U_MAX_V, LP_U_MIN_V, SS_FLAGS,
                     SS_LATE_ROW, SS_LATE_WINDOW, SS_SIZE, SS_WINDOW_LEFT, TRIP_LATE_RATE, TRIP_LATE_ROW,
                     TRIP_NAN, TRIP_NONE, TRIP_SENSOR_RANGE)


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
    # missed-sample policy: N in a row, or M in a one-second window
    if late > 0:
        ss[SS_LATE_ROW] += late
        ss[SS_LATE_WINDOW] += late
    else:
        ss[SS_LATE_ROW] = 0.0
    ss[SS_WINDOW_LEFT] -= 1.0 + late
    if ss[SS_WINDOW_LEFT] <= 0.0:
        ss[SS_WINDOW_LEFT] = np.floor(1.0 / lp[LP_T_S] + 0.5)
        ss[SS_LATE_WINDOW] = 0.0
    if ss[SS_LATE_ROW] >= lp[LP_MAX_LATE_ROW]:
        return TRIP_LATE_ROW
    if ss[SS_LATE_WINDOW] >= lp[LP_MAX_LATE_PER_S]:
        return TRIP_LATE_RATE
    if ai_v != ai_v:
        return TRIP_NAN
    if ai_v < lp[LP_SENSOR_MIN_V] or ai_v > lp[LP_SENSOR_MAX_V]:
        return TRIP_SENSOR_RANGE
    return TRIP_NONE


@kernel
def limit_output(lp, ss, u, u_prev):
    """Clamp to ``[u_min, u_max]`` and slew-limit against ``u_prev``. Sets flag bits in ``ss``."""
    flags = 0
    if u > lp[LP_U_MAX_V]:
        u = lp[LP_U_MAX_V]
        flags |= FLAG_CLAMPED
    elif u < lp[LP_U_MIN_V]:
        u = lp[LP_U_MIN_V]
        flags |= FLAG_CLAMPED
    step = lp[LP_SLEW_V]
    if u > u_prev + step:
        u = u_prev + step
        flags |= FLAG_SLEW
    elif u < u_prev - step:
        u = u_prev - step
        flags |= FLAG_SLEW
    ss[SS_FLAGS] = flags
    return u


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
