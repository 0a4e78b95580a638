"""Layouts of the arrays between the hard loop, its backends and Python: one home for each index.

``ctl`` (int64, ``C_*``)
    stop request, state, counters, trip reason, heartbeat, and the sequence
    numbers of the parameter double buffer. ``C_BUSY_NS``: the loop's own work, the sum
    over samples of the time from the clock wait's return to the written command (ns; no
    clock read of its own: the two the latency already takes).
``st`` (float64, ``T_*``)
    the last sample's values for ``status``.
``bi``/``bf`` (int64/float64)
    a backend's state; the first ``IO_RESERVED`` slots of each are the I/O
    protocol's (``IO_*``), then in ``bi`` the trigger line's (``IO_TRIGGER``); the rest belong to the backend.
``tbuf`` (int64, ``TB_*``)
    clock scratch of the loop.
telemetry ring ``data`` (float64, ``F_*``) and ``idx`` (int64, ``I_*``)
    one record per sample: column ``F_xxx`` holds field ``xxx`` of :data:`FIELDS`; the same
    fields, in the same order, are a telemetry file's records (``docs/telemetry.md``).
"""

#: backend kinds: the loop dispatches its I/O on this integer
BACKEND_SIM, BACKEND_DAQMX = 0, 1
BACKEND_NAMES = {"sim": BACKEND_SIM, "daqmx": BACKEND_DAQMX}

#: bi slots of the I/O protocol: late/missed clock edges of this cycle, status of the read,
#: CLOCK_MONOTONIC time of the clock edge where the backend knows it (0: it does not)
IO_LATE, IO_STATUS, IO_EDGE_NS = 0, 1, 2
IO_RESERVED = 4
#: after them in ``bi``, the trigger line's vector (daq.trigger, piezo_rt.control.trigger: ``bi[IO_TRIGGER + TG_*]``,
#: 0 in ``TG_ON``: no trigger): the loop sets its level, the backend's write puts it out with the command;
#: a backend's own ``bi`` slots start at ``BI_RESERVED``
IO_TRIGGER, IO_TRIGGER_SIZE = IO_RESERVED, 12
BI_RESERVED = IO_TRIGGER + IO_TRIGGER_SIZE

# ---- ctl: int64 control and counters
(C_STOP, C_STATE, C_SAMPLES, C_LATE, C_MISSED, C_TRIP, C_TRIP_STATUS, C_HEARTBEAT, C_PARAM_SEQ,
 C_PARAM_APPLIED, C_MAX_SAMPLES, C_WARNINGS, C_LAST_WARNING, C_TELEMETRY, C_DAQ_ERRORS, C_RAMP_START,
 C_BACKPRESSURE, C_EDGES, C_LAST_WRITE_OK, C_SETTLE_EDGES, C_TRACK_N, C_SLEW_N, C_RESUMES, C_BUSY_NS) = range(24)
C_SIZE = 24
STATE_INIT, STATE_RUNNING, STATE_RAMPING, STATE_STOPPED = range(4)
STATE_NAMES = {STATE_INIT: "starting", STATE_RUNNING: "running", STATE_RAMPING: "ramping to 0 V",
               STATE_STOPPED: "stopped"}

# ---- st: float64 last values, and the run's sums: e² and e over the tracking samples after C_SETTLE_EDGES
# (C_TRACK_N of them), the command's rms above 1 kHz now and its largest
T_U_V, T_Y_NM, T_YR_NM, T_E_NM, T_SIGMA, T_T_S, T_LAT_MAX_US, T_E2_SUM, T_E_SUM, T_UHF_RMS_V, T_UHF_MAX_V = range(11)
#: ... how long that rms has stayed above the chatter level (s) and the run's longest such time, and the error's mean
#: square above 100 Hz that the reference does not explain (nm²; piezo_rt.control.safety.check_motion)
T_CHATTER_S, T_CHATTER_MAX_S, T_EHF_MS_NM2 = range(11, 14)
T_SIZE = 16

# ---- tbuf: int64 clock scratch
TB_FN, TB_SEC, TB_NSEC = range(3)
TB_SIZE = 4

HIST_BINS = 20001      #: latency histogram: 0 .. 20 ms in 1 µs bins, plus overflow
MAX_DAQ_ERRORS = 3     #: consecutive I/O errors before the loop gives up on the clocked ramp

# ---- telemetry record: ring data columns (all float64) and the fields of a telemetry file's records
#: (name, unit, on-disk type) of each field, in column order. On disk each field has the narrowest type that
#: keeps its resolution (``docs/telemetry.md``, file format): ``k`` an int64, ``flags`` a uint16 bitmask,
#: ``t_s`` a float64 (a float32 resolves only 0.24 ms after an hour), the others float32 (100 µm in float32:
#: 0.008 nm; 10 V: 1 µV; 20 ms of latency: 0.002 µs).
RECORD_FIELDS = (
    ("k", "sample", "<i8"),
    ("t_s", "s", "<f8"),
    ("y_nm", "nm", "<f4"),
    ("yr_nm", "nm", "<f4"),
    ("e_nm", "nm", "<f4"),
    ("u_v", "V", "<f4"),
    ("sigma_hat", "model units", "<f4"),
    ("e_hat0", "model units", "<f4"),
    ("e_hat1", "model units", "<f4"),
    ("e_hat2", "model units", "<f4"),
    ("e_hat3", "model units", "<f4"),
    ("flags", "bitmask", "<u2"),
    ("latency_us", "us", "<f4"),
)
#: Field names, in column order.
FIELDS = tuple(name for name, _, _ in RECORD_FIELDS)
#: Number of fields (columns of the ring's ``data``).
N_FIELDS = len(FIELDS)
#: Units of each field (written to the JSON sidecar).
UNITS = {name: unit for name, unit, _ in RECORD_FIELDS}

# Column indices, usable as compile-time constants inside numba kernels:
# ``ring[i, F_U_V] = u``.
(F_K, F_T_S, F_Y_NM, F_YR_NM, F_E_NM, F_U_V, F_SIGMA_HAT, F_E_HAT0, F_E_HAT1, F_E_HAT2, F_E_HAT3, F_FLAGS,
 F_LATENCY_US) = range(13)

# ---- telemetry ring idx: int64 counters
I_WRITTEN, I_CONSUMED, I_OVERRUNS, I_HIGH_WATER = range(4)

assert [globals()["F_" + n.upper()] for n in FIELDS] == list(range(N_FIELDS))
