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

from ..config import LAW_NAMES, MAX_NOTCHES, TRIGGER_EVENTS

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
 LP_UHF_DECAY, LP_MAX_ERROR_GAP, LP_EHF_MAX_MS, LP_CHATTER_MS, LP_CHATTER_SAMPLES) = range(29)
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
OD_HP = OD_NOTCH + MAX_NOTCHES * BQ_SIZE   #: high-pass of the oscillation trip on the command (1 kHz)
OD_FF_GAIN = OD_HP + BQ_SIZE     #: AO volts per nm of reference (1 / static gain)
OD_FF_PREVIEW_S = OD_FF_GAIN + 1
OD_FF_NPLAY = OD_FF_PREVIEW_S + 1    #: inverse hysteresis: operators (0: linear feedforward)
OD_FF_W0 = OD_FF_NPLAY + 1           #: ... weight of the linear operator
MAX_FF_PLAY = 16
OD_FF_R = OD_FF_W0 + 1               #: ... thresholds (AO V)
OD_FF_W = OD_FF_R + MAX_FF_PLAY      #: ... weights
OD_HP_E = OD_FF_W + MAX_FF_PLAY     #: high-pass of the oscillation trip on the error and the reference (100 Hz)
# ... the learned feedforward (piezo_rt.runtime.learning_design.pack; off when OD_L_ON = 0)
MAX_HARMONICS = 48                   #: most harmonics of the period a learned table holds
(OD_L_ON, OD_L_NH, OD_L_DX, OD_L_BOUND_V, OD_L_PERIODS) = range(OD_HP_E + BQ_SIZE, OD_HP_E + BQ_SIZE + 5)
OD_L_RP = OD_L_PERIODS + 1           #: the reference it learns (an rp; another one resets and stops it)
OD_L_HARM = OD_L_RP + 32             #: per harmonic: its number m (32 >= reference.RP_SIZE: learning_design asserts it)
OD_L_Q = OD_L_HARM + MAX_HARMONICS   #: ... the Q filter's (zero-phase: real) gain
OD_L_H = OD_L_Q + MAX_HARMONICS      #: ... the learning filter's gain -α Q / G_model (re, im)
MAX_TABLE = 4096                     #: most points of the played table over one period (a power of two)
#: the table's points M, log2 M, the update's work items per sample, the periodic part of the reference: from
#: ``OD_L_T0_S`` (a raster's run-in before it) to ``OD_L_T1_S`` (a raster's run-out after it; inf: never ends)
(OD_L_M, OD_L_LOGM, OD_L_JOB_K, OD_L_T0_S, OD_L_T1_S) = range(OD_L_H + 2 * MAX_HARMONICS,
                                                               OD_L_H + 2 * MAX_HARMONICS + 5)
OD_L_TW = OD_L_T1_S + 1              #: the FFT's twiddles e^{-j 2π t / M}, t < M/2 (re, im)
OD_L_REV = OD_L_TW + MAX_TABLE       #: the bit reversal of log2 M bits, per point
# ... the Bouc-Wen compensator of the feedforward (controller.feedforward.model bouc_wen; off when OD_FF_BW = 0)
(OD_FF_BW, OD_FF_BW_A, OD_FF_BW_B, OD_FF_BW_G) = range(OD_L_REV + MAX_TABLE, OD_L_REV + MAX_TABLE + 4)
#: the learned feedforward's block is ``od[OD_L_ON : OD_L_END]``; a new one designed at run time for a new
#: reference (piezo_rt.runtime.learning_design.hand_over) waits in ``od[OD_LP : OD_LP + OD_L_BLOCK]``, with
#: ``OD_LP_PENDING`` 1, until the loop takes it with the reference (piezo_rt.control.learning.learning_apply)
OD_L_END = OD_L_REV + MAX_TABLE
OD_L_BLOCK = OD_L_END - OD_L_ON
OD_LP_PENDING = OD_FF_BW_G + 1
OD_LP = OD_LP_PENDING + 1
OD_SIZE = OD_LP + OD_L_BLOCK
assert OD_FF_W + MAX_FF_PLAY <= OD_HP_E and OD_L_RP + 32 <= OD_L_HARM

# ---- an observer state block, at an offset of a state vector (piezo_rt.control.observer.observer_step)
ST_X, ST_SCRATCH, ST_EHAT = 0, MAX_R, 2 * MAX_R
ST_SIZE = 3 * MAX_R

# ---- controller state
(CS_INT_V, CS_BUMP_V, CS_RESUME_V, CS_SIGMA, CS_U_PRE, CS_E_LAST, CS_U_FF) = range(7)
CS_NOTCH = 8                                 #: two states per notch (direct form II transposed)
CS_FF_PLAY = CS_NOTCH + 2 * MAX_NOTCHES      #: the inverse hysteresis's play operators
CS_OBS = CS_FF_PLAY + MAX_FF_PLAY            #: the observer's block
CS_EHAT = CS_OBS + ST_EHAT                   #: the estimates Ê = [ê, ê', ..., ê^(r-1)] (nm/τ^k)
# ... the learned feedforward's state (piezo_rt.control.learning)
(CS_L_X, CS_L_INIT, CS_L_ACTIVE, CS_L_VALID, CS_L_GROUP, CS_L_NS, CS_L_PERIODS, CS_L_E2, CS_L_NE, CS_L_LAST_E_NM,
 CS_L_RESETS, CS_L_CLEARED, CS_L_CORR_V) = range(CS_OBS + ST_SIZE, CS_OBS + ST_SIZE + 13)
CS_L_LP = CS_L_CORR_V + 1            #: the controller's parameters it learned with (LP_LAW .. LP_KI_SMC)
CS_L_TAB = CS_L_LP + 8               #: the table: per harmonic its complex amplitude (re, im), V
#: the update under way (piezo_rt.control.learning: its phase, 0 = none, its item, the samples it learned from,
#: Σ|C_m|), the played table's bank, the time since the first sample (s), a request to re-synthesise the played
#: table from CS_L_TAB (a loaded table)
(CS_L_JOB, CS_L_JOB_I, CS_L_JOB_NS, CS_L_JOB_TOTAL, CS_L_BANK, CS_L_T_S, CS_L_SYNTH) = range(
    CS_L_TAB + 2 * MAX_HARMONICS, CS_L_TAB + 2 * MAX_HARMONICS + 7)
CS_L_PLAY = CS_L_SYNTH + 1               #: two banks of the played table c(i/M), M + 1 points each (V)
CS_L_BIN = CS_L_PLAY + 2 * (MAX_TABLE + 1)   #: the error binned on the M points, M + 1 (nm)
CS_L_WBIN = CS_L_BIN + MAX_TABLE + 1     #: ... the bins' weights, M + 1
CS_L_WORK = CS_L_WBIN + MAX_TABLE + 1    #: the update's FFT workspace, M complex (re, im)
#: the Bouc-Wen compensator's state: its h (AO V) and its last command u (AO V)
(CS_FF_BW_H, CS_FF_BW_U) = range(CS_L_WORK + 2 * MAX_TABLE, CS_L_WORK + 2 * MAX_TABLE + 2)
CS_SIZE = CS_FF_BW_U + 1
assert CS_FF_PLAY + MAX_FF_PLAY <= CS_OBS and CS_OBS + ST_SIZE <= CS_L_X

# ---- safety state
(SS_LATE_ROW, SS_LATE_WINDOW, SS_WINDOW_LEFT, SS_FLAGS, SS_SAT_DIR, SS_ERR_RUN, SS_HP0, SS_HP1, SS_UHF_MS,
 SS_ERR_GAP, SS_HPE0, SS_HPE1, SS_HPR0, SS_HPR1, SS_EHF_MS, SS_RHF_MS, SS_CHATTER_RUN) = range(17)
SS_SIZE = 20

#: trip reasons (0: none). TRIP_DAQ comes with the DAQmx status in the loop's counters.
(TRIP_NONE, TRIP_STOP, TRIP_SENSOR_RANGE, TRIP_NAN, TRIP_LATE_ROW, TRIP_LATE_RATE, TRIP_DAQ, TRIP_EXCEPTION,
 TRIP_SIGNAL, TRIP_FOLLOWING, TRIP_OSCILLATION, TRIP_ERROR_OSCILLATION, TRIP_CHATTER) = range(13)
TRIP_NAMES = {
    TRIP_NONE: "none", TRIP_STOP: "stop requested", TRIP_SENSOR_RANGE: "sensor out of range",
    TRIP_NAN: "NaN in the data path", TRIP_LATE_ROW: "too many late samples in a row",
    TRIP_LATE_RATE: "too many late samples in one second", TRIP_DAQ: "DAQ driver error",
    TRIP_EXCEPTION: "exception", TRIP_SIGNAL: "signal",
    TRIP_FOLLOWING: "following error: the envelope of |e| above safety.max_error_nm for safety.max_error_s",
    TRIP_OSCILLATION: "oscillation: command rms above 1 kHz over safety.max_u_hf_rms_v",
    TRIP_ERROR_OSCILLATION: "oscillation: the error's rms above 100 Hz that the reference does not explain over "
                            "safety.max_e_hf_rms_nm",
    TRIP_CHATTER: "chatter: command rms above 1 kHz over half of safety.max_u_hf_rms_v for safety.max_chatter_s",
}
#: the settings each trip judges by: its message names them with their values (trip_message)
TRIP_SETTINGS = {
    TRIP_SENSOR_RANGE: ("safety.sensor_min_v", "safety.sensor_max_v"),
    TRIP_LATE_ROW: ("safety.max_late_in_row",), TRIP_LATE_RATE: ("safety.max_late_per_s",),
    TRIP_FOLLOWING: ("safety.max_error_nm", "safety.max_error_s"),
    TRIP_OSCILLATION: ("safety.max_u_hf_rms_v", "safety.u_hf_window_s"),
    TRIP_ERROR_OSCILLATION: ("safety.max_e_hf_rms_nm", "safety.u_hf_window_s"),
    TRIP_CHATTER: ("safety.max_u_hf_rms_v", "safety.max_chatter_s"),
}


def trip_message(code, cfg=None):
    """What tripped in one line, with the settings that tripped it and their values in ``cfg`` (a
    :class:`~piezo_rt.config.Config`), e.g. ``too many late samples in a row (safety.max_late_in_row=10)``."""
    text = TRIP_NAMES.get(code, f"trip {code}")
    keys = TRIP_SETTINGS.get(code, ())
    if cfg is not None and keys:
        values = (getattr(getattr(cfg, key.split(".")[0]), key.split(".")[1]) for key in keys)
        text += " (" + ", ".join(f"{key}={v:g}" for key, v in zip(keys, values)) + ")"
    return text


#: trips that are a normal way out (exit 0), not a fault
TRIPS_NORMAL = (TRIP_NONE, TRIP_STOP, TRIP_SIGNAL)

#: telemetry flag bits of a sample
FLAG_LATE, FLAG_CLAMPED, FLAG_SLEW, FLAG_RAMP, FLAG_TRIP, FLAG_RESUME = 1, 2, 4, 8, 16, 32
FLAG_LINE = 64      #: in the usable (constant-speed) part of a raster line (reference kind raster)
FLAG_TRIGGER = 128  #: the trigger line (daq.trigger) is high: its pulse goes out with this sample's command
FLAG_NAMES = {"late": FLAG_LATE, "clamped": FLAG_CLAMPED, "slew": FLAG_SLEW, "ramp": FLAG_RAMP, "trip": FLAG_TRIP,
              "resume": FLAG_RESUME, "line": FLAG_LINE, "trigger": FLAG_TRIGGER}

# ---- trigger vector tg (int64, piezo_rt.control.trigger): the events of daq.trigger.events as bits, then the
# parameters (samples between pixels, samples of a pulse) and the state (samples of the pulse left, samples
# into the line, the last sample's in-line and on-target, the level, the rising edges so far)
TRIGGER_BITS = {name: 1 << i for i, name in enumerate(TRIGGER_EVENTS)}     #: the config's event names (piezo_rt.config)
TRIGGER_ON_LINE_START, TRIGGER_ON_PIXEL, TRIGGER_ON_TARGET = (TRIGGER_BITS[n]
                                                             for n in ("line_start", "pixel", "on_target"))
(TG_ON, TG_PIXEL_N, TG_PULSE_N, TG_LEFT, TG_PIXEL_K, TG_PREV_LINE, TG_PREV_ONT, TG_OUT, TG_EDGES) = range(9)
TG_SIZE = 10
