"""Layouts of the arrays the control kernels share: one home for each index, code and name.

``lp`` (float64, ``LP_*``)
    the parameters that may change at run time (swapped between two samples).
``od`` (float64, ``OD_*``)
    what is fixed at design time: the discrete observer and the sliding
    surface, the notch filters, the feedforward's inverse model, the
    high-pass of the oscillation trip.
``cs`` (float64, ``CS_*``)
    the controller's state; the observer's block (``ST_*``) starts at ``CS_OBS``.
``ss`` (float64, ``SS_*``)
    the safety chain's state.

Numba reads these module-level integers as compile-time constants. Names
(laws) are defined in :mod:`piezo_rt.config`; their codes here.
"""

from ..config import LAW_NAMES, MAX_NOTCHES

#: law codes, in the order of the config's names
LAWS = {name: code for code, name in enumerate(LAW_NAMES)}
LAW_TRACKING_SMC, LAW_BOUNDARY_LAYER, LAW_SGN, LAW_PI, LAW_OPEN_LOOP = (
    LAWS["tracking_smc"], LAWS["boundary_layer"], LAWS["sgn"], LAWS["pi"], LAWS["open_loop"])
LAW_LABELS = {"tracking_smc": "LTR+SMC tracking (eq. 27 + feedforward + integral)",
              "boundary_layer": "LTR+SMC (boundary layer, eq. 27)", "sgn": "LTR+SMC (sgn, eq. 20)", "pi": "PI",
              "open_loop": "open loop"}
assert set(LAW_LABELS) == set(LAWS)

# ---- loop parameters (swappable between samples)
(LP_LAW, LP_RHO1, LP_RHO2, LP_EPS, LP_KP, LP_KI, LP_KI_SMC, LP_T_S, LP_BUMP_DECAY, LP_RESUME_DECAY, LP_U_MIN_V,
 LP_U_MAX_V, LP_SLEW_V, LP_SENSOR_MIN_V, LP_SENSOR_MAX_V, LP_NM_PER_V, LP_OFFSET_NM, LP_MAX_LATE_ROW,
 LP_MAX_LATE_PER_S, LP_RAMP_SAMPLES, LP_FF_ON, LP_MAX_ERROR_NM, LP_MAX_ERROR_SAMPLES, LP_UHF_MAX_MS,
 LP_UHF_DECAY) = range(25)
LP_SIZE = 32

# ---- design vector: observer (piezo_rt.control.observer.pack), then filters and feedforward
MAX_R = 8                        #: highest relative degree
OD_R = 0
OD_AD = 8
OD_BD = OD_AD + MAX_R * MAX_R
OD_CD = OD_BD + 2 * MAX_R
OD_DD = OD_CD + MAX_R * MAX_R
OD_LAM = OD_DD + 2 * MAX_R
OD_XDC = OD_LAM + MAX_R          #: observer state that a unit step of e leaves in steady state (the stall rebase)
BQ_SIZE = 5                      #: a biquad: b0, b1, b2, a1, a2 (a0 = 1)
OD_NNOTCH = OD_XDC + MAX_R
OD_NOTCH = OD_NNOTCH + 1         #: MAX_NOTCHES biquads
OD_HP = OD_NOTCH + MAX_NOTCHES * BQ_SIZE   #: high-pass of the oscillation trip (1 kHz)
OD_FF_GAIN = OD_HP + BQ_SIZE     #: AO volts per nm of reference (1 / static gain)
OD_FF_PREVIEW_S = OD_FF_GAIN + 1
OD_FF_NPLAY = OD_FF_PREVIEW_S + 1    #: inverse hysteresis: operators (0: linear feedforward)
OD_FF_W0 = OD_FF_NPLAY + 1           #: ... weight of the linear operator
MAX_FF_PLAY = 16
OD_FF_R = OD_FF_W0 + 1               #: ... thresholds (AO V)
OD_FF_W = OD_FF_R + MAX_FF_PLAY      #: ... weights
OD_SIZE = OD_FF_W + MAX_FF_PLAY

# ---- an observer state block, at an offset of a state vector (piezo_rt.control.observer.observer_step)
ST_X, ST_SCRATCH, ST_EHAT = 0, MAX_R, 2 * MAX_R
ST_SIZE = 3 * MAX_R

# ---- controller state
(CS_INT_V, CS_BUMP_V, CS_RESUME_V, CS_SIGMA, CS_U_PRE, CS_E_LAST, CS_U_FF) = range(7)
CS_NOTCH = 8                                 #: two states per notch (direct form II transposed)
CS_FF_PLAY = CS_NOTCH + 2 * MAX_NOTCHES      #: the inverse hysteresis's play operators
CS_OBS = CS_FF_PLAY + MAX_FF_PLAY            #: the observer's block
CS_EHAT = CS_OBS + ST_EHAT                   #: the estimates Ê = [ê, ê', ..., ê^(r-1)] (nm/τ^k)
CS_SIZE = CS_OBS + ST_SIZE

# ---- safety state
(SS_LATE_ROW, SS_LATE_WINDOW, SS_WINDOW_LEFT, SS_FLAGS, SS_SAT_DIR, SS_ERR_RUN, SS_HP0, SS_HP1, SS_UHF_MS) = range(9)
SS_SIZE = 12

#: trip reasons (0: none). TRIP_DAQ comes with the DAQmx status in the loop's counters.
(TRIP_NONE, TRIP_STOP, TRIP_SENSOR_RANGE, TRIP_NAN, TRIP_LATE_ROW, TRIP_LATE_RATE, TRIP_DAQ, TRIP_EXCEPTION,
 TRIP_SIGNAL, TRIP_FOLLOWING, TRIP_OSCILLATION) = range(11)
TRIP_NAMES = {
    TRIP_NONE: "none", TRIP_STOP: "stop requested", TRIP_SENSOR_RANGE: "sensor out of range",
    TRIP_NAN: "NaN in the data path", TRIP_LATE_ROW: "too many late samples in a row",
    TRIP_LATE_RATE: "too many late samples in one second", TRIP_DAQ: "DAQ driver error",
    TRIP_EXCEPTION: "exception", TRIP_SIGNAL: "signal",
    TRIP_FOLLOWING: "following error: |e| above safety.max_error_nm for safety.max_error_s",
    TRIP_OSCILLATION: "oscillation: command rms above 1 kHz over safety.max_u_hf_rms_v",
}
#: trips that are a normal way out (exit 0), not a fault
TRIPS_NORMAL = (TRIP_NONE, TRIP_STOP, TRIP_SIGNAL)

#: telemetry flag bits of a sample
FLAG_LATE, FLAG_CLAMPED, FLAG_SLEW, FLAG_RAMP, FLAG_TRIP, FLAG_RESUME = 1, 2, 4, 8, 16, 32
FLAG_LINE = 64      #: in the usable (constant-speed) part of a raster line (reference kind raster)
FLAG_NAMES = {"late": FLAG_LATE, "clamped": FLAG_CLAMPED, "slew": FLAG_SLEW, "ramp": FLAG_RAMP, "trip": FLAG_TRIP,
              "resume": FLAG_RESUME, "line": FLAG_LINE}
