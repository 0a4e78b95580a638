"""Layouts of the arrays the control kernels share: one home for each index, code and name.

``lp`` (float64, ``LP_*``)
    the parameters that may change at run time (swapped between two samples).
``od`` (float64, ``OD_*``)
    the discrete observer and the sliding surface, fixed at design time.
``cs`` (float64, ``CS_*``)
    the controller's state; the observer's block (``ST_*``) starts at ``CS_OBS``.
``ss`` (float64, ``SS_*``)
    the safety chain's state.

Numba reads these module-level integers as compile-time constants.
"""

#: law codes and their config names (``controller.law``)
LAW_BOUNDARY_LAYER, LAW_SGN, LAW_PI = 0, 1, 2
LAWS = {"boundary_layer": LAW_BOUNDARY_LAYER, "sgn": LAW_SGN, "pi": LAW_PI}
LAW_LABELS = {"boundary_layer": "LTR+SMC (boundary layer, eq. 27)", "sgn": "LTR+SMC (sgn, eq. 20)", "pi": "PI"}

# ---- loop parameters (swappable between samples)
(LP_LAW, LP_RHO1, LP_RHO2, LP_EPS, LP_KP, LP_KI, LP_T_S, LP_BUMP_DECAY, LP_U_MIN_V, LP_U_MAX_V,
 LP_SLEW_V, LP_SENSOR_MIN_V, LP_SENSOR_MAX_V, LP_NM_PER_V, LP_OFFSET_NM, LP_MAX_LATE_ROW,
 LP_MAX_LATE_PER_S, LP_RAMP_SAMPLES, LP_LAMBDA_I, LP_T_TAU) = range(20)
LP_SIZE = 24

# ---- observer design vector ``od`` (piezo_rt.control.observer.pack): the discrete observer and the surface
MAX_R = 8                        #: highest relative degree
OD_R = 0
OD_AD = 8
OD_BD = OD_AD + MAX_R * MAX_R
OD_CD = OD_BD + 2 * MAX_R
OD_DD = OD_CD + MAX_R * MAX_R
OD_LAM = OD_DD + 2 * MAX_R
OD_SIZE = OD_LAM + MAX_R

# ---- an observer state block, at an offset of a state vector (piezo_rt.control.observer.observer_step)
ST_X, ST_SCRATCH, ST_EHAT = 0, MAX_R, 2 * MAX_R
ST_SIZE = 3 * MAX_R

# ---- controller state
CS_PI_I, CS_BUMP_V, CS_SIGMA, CS_INT_E = range(4)
CS_OBS = 8                       #: the observer's block
CS_EHAT = CS_OBS + ST_EHAT       #: the estimates Ê = [ê, ê', ..., ê^(r-1)] (nm/τ^k)
CS_SIZE = CS_OBS + ST_SIZE

# ---- safety state
SS_LATE_ROW, SS_LATE_WINDOW, SS_WINDOW_LEFT, SS_FLAGS = range(4)
SS_SIZE = 4

#: trip reasons (0: none). TRIP_DAQ comes with the DAQmx status in the loop's counters.
TRIP_NONE, TRIP_STOP, TRIP_SENSOR_RANGE, TRIP_NAN, TRIP_LATE_ROW, TRIP_LATE_RATE, TRIP_DAQ, TRIP_EXCEPTION, \
    TRIP_SIGNAL = range(9)
TRIP_NAMES = {
    TRIP_NONE: "none", TRIP_STOP: "stop requested", TRIP_SENSOR_RANGE: "sensor out of range",
    TRIP_NAN: "NaN in the data path", TRIP_LATE_ROW: "too many late samples in a row",
    TRIP_LATE_RATE: "too many late samples in one second", TRIP_DAQ: "DAQ driver error",
    TRIP_EXCEPTION: "exception", TRIP_SIGNAL: "signal",
}
#: trips that are a normal way out (exit 0), not a fault
TRIPS_NORMAL = (TRIP_NONE, TRIP_STOP, TRIP_SIGNAL)

#: telemetry flag bits of a sample
FLAG_LATE, FLAG_CLAMPED, FLAG_SLEW, FLAG_RAMP, FLAG_TRIP = 1, 2, 4, 8, 16
FLAG_NAMES = {"late": FLAG_LATE, "clamped": FLAG_CLAMPED, "slew": FLAG_SLEW, "ramp": FLAG_RAMP, "trip": FLAG_TRIP}
