"""The hard loop: one compiled function, the same for the simulated and the NI-DAQmx backend.

Each sample::

    wait for the sample clock → read the sensor (V) → pick up new parameters
    (between two samples, bumpless) → reference → sensor V → nm → error →
    observer → σ̂ → law → safety chain → write the command (V) → telemetry

The backend's I/O are compiled functions (:mod:`piezo_rt.runtime.backend`)
chosen by an integer, so both backends run this one cached machine code and no
Python runs between two samples. Python and the loop talk through preallocated
arrays only (:mod:`piezo_rt.runtime.layout`): Python writes the pending
parameters ``pend_lp`` / ``pend_rp`` and then increments ``ctl[C_PARAM_SEQ]``;
the loop applies them between two samples and publishes ``C_PARAM_APPLIED``
(:func:`~piezo_rt.control.controller.bumpless_apply`,
:func:`~piezo_rt.control.reference.reference_apply`: a new reference generation, e.g. a
trajectory in the other bank of ``samples``, starts through a transition at the
reference's slew rate; a new reference's learning block, designed in Python, waits in ``od``'s pending block and
is taken with it, :func:`~piezo_rt.control.learning.learning_apply`).
The latency histogram ``hist`` has 1 µs bins, the last one for overflow; the
telemetry ring (:mod:`piezo_rt.runtime.ring`) is drained by :mod:`piezo_rt.runtime.writer`.

Every way out of the loop — stop, end of duration, trip — ramps the output to
0 V at the configured rate while the clock still runs, and holds 0 V for two
samples before returning. Only a DAQ that no longer accepts writes ends the loop
without the ramp; the daemon then writes 0 V on demand.
"""

from __future__ import annotations

import numpy as np

from ..control import controller as ctl_
from ..control import layout as cl
from ..control import learning
from ..control import reference as ref
from ..control import safety
from ..control import trigger
from ..jit import hot_kernel, kernel
from . import atomic, clock, learning_design
from .daqmx import DaqmxBackend, daqmx_read, daqmx_wait, daqmx_write
from .layout import (BACKEND_SIM, C_BACKPRESSURE, C_BUSY_NS, C_DAQ_ERRORS, C_EDGES, C_HEARTBEAT, C_LAST_WARNING,
                     C_LAST_WRITE_OK, C_LATE, C_MAX_SAMPLES, C_MISSED, C_PARAM_APPLIED, C_PARAM_SEQ,
                     C_RAMP_START, C_RESUMES, C_SAMPLES, C_SETTLE_EDGES, C_SIZE, C_SLEW_N, C_STATE, C_STOP,
                     C_TELEMETRY, C_TRACK_N, C_TRIP, C_TRIP_STATUS, C_WARNINGS, HIST_BINS, IO_EDGE_NS, IO_LATE,
                     IO_STATUS, MAX_DAQ_ERRORS, N_FIELDS, STATE_RAMPING, STATE_RUNNING, STATE_STOPPED, T_CHATTER_MAX_S,
                     T_CHATTER_S, T_E2_SUM, T_E_NM, T_E_SUM, T_EHF_MS_NM2, T_LAT_MAX_US, T_SIGMA, T_SIZE, T_T_S,
                     T_U_V, T_UHF_MAX_V, T_UHF_RMS_V, T_Y_NM, T_YR_NM, TB_FN, TB_NSEC, TB_SEC, TB_SIZE)
from .layout import IO_TRIGGER
from .ring import Ring, ring_push
from .simdaq import SimBackend, sim_read, sim_wait, sim_write


def make_backend(cfg):
    """The configured backend (``daq.backend``: ``sim`` or ``daqmx``), not yet opened."""
    if cfg.daq.backend == "sim":
        return SimBackend(cfg)
    backend = DaqmxBackend(cfg.daq)
    backend.attach_fake_plant(cfg)
    return backend


def new_control():
    """Zeroed ``(ctl, st, hist, tbuf)`` arrays."""
    tbuf = np.zeros(TB_SIZE, dtype=np.int64)
    tbuf[TB_FN] = clock.addresses()[0]
    return (np.zeros(C_SIZE, dtype=np.int64), np.zeros(T_SIZE), np.zeros(HIST_BINS, dtype=np.int64), tbuf)


@kernel
def _now_ns(tbuf):
    clock.c_clock_gettime(tbuf[TB_FN], clock.CLOCK_MONOTONIC, tbuf.ctypes.data + 8 * TB_SEC)
    return tbuf[TB_SEC] * 1000000000 + tbuf[TB_NSEC]


@hot_kernel
def io_wait(kind, bi, bf):
    """The backend's wait (status)."""
    if kind == BACKEND_SIM:
        return sim_wait(bi, bf)
    return daqmx_wait(bi, bf)


@kernel
def io_read(kind, bi, bf):
    """The backend's read (volts; status in ``bi[IO_STATUS]``)."""
    if kind == BACKEND_SIM:
        return sim_read(bi, bf)
    return daqmx_read(bi, bf)


@kernel
def io_write(kind, bi, bf, v):
    """The backend's write (status)."""
    if kind == BACKEND_SIM:
        return sim_write(bi, bf, v)
    return daqmx_write(bi, bf, v)


@kernel
def _daq_status(ctl, status):
    """Account a DAQ status: warnings are counted, the first error trips with its code. True on an error."""
    if status > 0:                      # DAQmx warning (e.g. a late clock converted to a warning)
        ctl[C_WARNINGS] += 1
        ctl[C_LAST_WARNING] = status
        return False
    if status < 0:
        ctl[C_DAQ_ERRORS] += 1
        if ctl[C_TRIP] == 0:
            ctl[C_TRIP] = cl.TRIP_DAQ
            ctl[C_TRIP_STATUS] = status
        return True
    return False


@kernel
def hard_loop(kind, bi, bf, lp, od, rp, rs, samples, cs, ss, ctl, st, pend_lp, pend_rp,
              ring, ring_idx, hist, tbuf):
    """Run the loop until stopped, tripped or ``ctl[C_MAX_SAMPLES]`` clock edges; returns the samples run.

    See the module docstring for the arrays. The loop never allocates and never
    calls Python.
    """
    u_prev = 0.0
    ramping = False
    zero_held = 0
    io_errors = 0
    step = 0.0
    cap = ring.shape[0]
    k = ctl[C_SAMPLES]                      # loop samples (telemetry k: contiguous)
    edge = ctl[C_EDGES] - 1                 # sample-clock edges (telemetry t_s = edge T)
    T = lp[cl.LP_T_S]
    nlp = lp.shape[0]
    ctl[C_STATE] = STATE_RUNNING
    while True:
        # ---- clock edge and sensor
        status = io_wait(kind, bi, bf)
        t_edge = _now_ns(tbuf)
        late = bi[IO_LATE]
        skipped = late - 1 if late > 1 else 0   # edges that passed without a loop sample (HWTSP)
        edge += 1 + skipped
        for _ in range(skipped):                # the reference keeps time with the clock
            ref.reference_advance(rp, rs, samples)
        ai_v = np.nan
        if status >= 0:
            ai_v = io_read(kind, bi, bf)
            if bi[IO_STATUS] != 0:
                status = bi[IO_STATUS]
        cycle_error = _daq_status(ctl, status)
        if cycle_error:
            ramping = True
        # ---- parameters, between two samples (bumpless)
        seq = atomic.load_acquire(ctl, C_PARAM_SEQ)
        if seq != ctl[C_PARAM_APPLIED] and not ramping:
            ctl_.bumpless_apply(lp, pend_lp, cs, nlp)
            ref.reference_apply(rp, pend_rp, rs, samples)
            learning.learning_apply(lp, od, cs, rp, rs)     # clears the table; takes a new reference's block
            atomic.store_release(ctl, C_PARAM_APPLIED, seq)
        # ---- stop requests
        if not ramping:
            if atomic.load_acquire(ctl, C_STOP) != 0:
                ramping = True
                if ctl[C_TRIP] == 0 and ctl[C_STOP] > 1:
                    ctl[C_TRIP] = ctl[C_STOP]          # a reason given with the stop (signal, exception)
            elif ctl[C_MAX_SAMPLES] > 0 and edge >= ctl[C_MAX_SAMPLES]:
                ramping = True
        # ---- data path: reference, trips, controller, safety
        yr = ref.reference_value(rp, rs, samples)
        yr_ahead = yr
        if lp[cl.LP_FF_ON] != 0.0 and od[cl.OD_FF_PREVIEW_S] > 0.0:
            yr_ahead = ref.reference_ahead(rp, rs, samples, od[cl.OD_FF_PREVIEW_S])
        flags = cl.FLAG_LINE if ref.reference_in_line(rp, rs) else 0
        if late > 0:
            flags |= cl.FLAG_LATE
        if skipped > 0:
            flags |= cl.FLAG_RESUME
            ctl[C_RESUMES] += 1
        if not ramping:
            trip = safety.check_input(lp, ss, ai_v, late)
            if trip != 0:
                ctl[C_TRIP] = trip
                ramping = True
        if ai_v == ai_v:
            y, e, u = ctl_.control_step(lp, od, cs, ss, ai_v, yr, yr_ahead, u_prev, skipped)
            u += learning.learning_step(lp, od, cs, rs, e, skipped, ramping, ctl[C_TRIP])   # learned feedforward
        else:
            y, e, u = np.nan, np.nan, np.nan
        ref.reference_track(rp, rs, e)          # on target: |e| within motion.on_target_nm while it holds
        if not ramping and u != u:
            ctl[C_TRIP] = cl.TRIP_NAN
            ramping = True
        if not ramping:
            u = safety.limit_output(lp, ss, u, u_prev)
            flags |= int(ss[cl.SS_FLAGS])
            trip = safety.check_motion(lp, od, ss, e, u, yr)
            if trip != 0:
                ctl[C_TRIP] = trip
                ramping = True
            chatter_s = ss[cl.SS_CHATTER_RUN] * T
            st[T_CHATTER_S] = chatter_s
            if chatter_s > st[T_CHATTER_MAX_S]:
                st[T_CHATTER_MAX_S] = chatter_s
            st[T_EHF_MS_NM2] = safety.e_hf_ms(ss)
        if ramping:
            if ctl[C_STATE] != STATE_RAMPING:
                ctl[C_STATE] = STATE_RAMPING
                ctl[C_RAMP_START] = k
                step = safety.ramp_step(lp, u_prev)
            u = safety.ramp_toward_zero(u_prev, step)
            flags = (flags & (cl.FLAG_LATE | cl.FLAG_RESUME)) | cl.FLAG_RAMP
            if ctl[C_TRIP] != 0 and ctl[C_TRIP] != cl.TRIP_STOP:
                flags |= cl.FLAG_TRIP
        if bi[IO_TRIGGER + cl.TG_ON] != 0:     # daq.trigger: the backend's write puts its level out with u
            on_target = ref.reference_on_target(rp, rs)
            if trigger.trigger_step(bi[IO_TRIGGER:], (flags & cl.FLAG_LINE) != 0, on_target, ramping):
                flags |= cl.FLAG_TRIGGER
        # ---- actuator
        wst = io_write(kind, bi, bf, u)
        ctl[C_LAST_WRITE_OK] = 1 if wst >= 0 else 0
        if _daq_status(ctl, wst):
            cycle_error = True
            ramping = True
        io_errors = io_errors + 1 if cycle_error else 0
        if io_errors >= MAX_DAQ_ERRORS:     # the clocked ramp cannot go on: the daemon writes 0 V on demand
            break
        # ---- latency, telemetry, counters
        t_done = _now_ns(tbuf)
        t_ref = bi[IO_EDGE_NS] if bi[IO_EDGE_NS] > 0 else t_edge   # the clock edge, where the backend knows it
        lat_ns = t_done - t_ref
        ctl[C_BUSY_NS] += t_done - t_edge       # the loop's own work (piezo-rt bench: with/without a subscriber)
        b = lat_ns // 1000
        if b < 0:
            b = 0
        if b >= HIST_BINS - 1:
            b = HIST_BINS - 1
        hist[b] += 1
        lat_us = lat_ns * 1e-3
        if lat_us > st[T_LAT_MAX_US]:
            st[T_LAT_MAX_US] = lat_us
        t_s = edge * T
        if ctl[C_TELEMETRY] != 0:
            if ctl[C_BACKPRESSURE] != 0:     # virtual clock: wait for the writer rather than drop samples
                while ring_idx[0] - atomic.load_acquire(ring_idx, 1) >= cap and atomic.load_acquire(ctl, C_STOP) == 0:
                    atomic.fence_acquire()
            ring_push(ring, ring_idx, k, t_s, y, yr, e, u, cs[cl.CS_SIGMA], cs[cl.CS_EHAT],
                      cs[cl.CS_EHAT + 1], cs[cl.CS_EHAT + 2], cs[cl.CS_EHAT + 3], flags, lat_us)
        if late > 0:
            ctl[C_LATE] += 1
            ctl[C_MISSED] += skipped            # clock edges that passed without a sample
        if not ramping and e == e and edge >= ctl[C_SETTLE_EDGES]:     # the run's e_rms, from sums kept here
            ctl[C_TRACK_N] += 1
            st[T_E2_SUM] += e * e
            st[T_E_SUM] += e
            if flags & cl.FLAG_SLEW:
                ctl[C_SLEW_N] += 1
        uhf = np.sqrt(ss[cl.SS_UHF_MS])
        st[T_UHF_RMS_V] = uhf
        if not ramping and uhf > st[T_UHF_MAX_V]:
            st[T_UHF_MAX_V] = uhf
        st[T_U_V] = u
        st[T_Y_NM] = y
        st[T_YR_NM] = yr
        st[T_E_NM] = e
        st[T_SIGMA] = cs[cl.CS_SIGMA]
        st[T_T_S] = t_s
        u_prev = u
        ref.reference_advance(rp, rs, samples)
        k += 1
        ctl[C_SAMPLES] = k
        ctl[C_EDGES] = edge + 1
        atomic.store_release(ctl, C_HEARTBEAT, ctl[C_HEARTBEAT] + 1)
        if ramping and u == 0.0:
            zero_held += 1
            if zero_held >= 2:              # 0 V written and held
                break
    ctl[C_STATE] = STATE_STOPPED
    return k


#: what each array of the hard loop must be: (dtype, minimum length or None for "as its twin"), checked in Python
#: before the compiled loop runs (the kernels do not check bounds)
_ARRAYS = {"lp": (np.float64, cl.LP_SIZE), "od": (np.float64, cl.OD_SIZE), "rp": (np.float64, ref.RP_SIZE),
           "rs": (np.float64, ref.RS_SIZE), "samples": (np.float64, 1), "cs": (np.float64, cl.CS_SIZE),
           "ss": (np.float64, cl.SS_SIZE), "ctl": (np.int64, C_SIZE), "st": (np.float64, T_SIZE),
           "ring_idx": (np.int64, 4), "hist": (np.int64, HIST_BINS), "tbuf": (np.int64, TB_SIZE)}


def run(kind, bi, bf, lp, od, rp, rs, samples, cs, ss, ctl, st, pend_lp, pend_rp, ring, ring_idx, hist, tbuf):
    """Check every array's type and size, then run :func:`hard_loop` (same arguments); returns its result.

    Raises
    ------
    ValueError
        Naming the array that does not fit, before any compiled code runs.
    """
    given = dict(lp=lp, od=od, rp=rp, rs=rs, samples=samples, cs=cs, ss=ss, ctl=ctl, st=st, ring_idx=ring_idx,
                 hist=hist, tbuf=tbuf)
    for name, (dtype, size) in _ARRAYS.items():
        a = given[name]
        if not (isinstance(a, np.ndarray) and a.dtype == dtype and a.ndim == 1 and a.shape[0] >= size
                and a.flags.c_contiguous):
            raise ValueError(f"hard loop: {name} must be a contiguous {np.dtype(dtype)} vector of >= {size} entries")
    for name, a, twin in (("pend_lp", pend_lp, lp), ("pend_rp", pend_rp, rp)):
        if not (isinstance(a, np.ndarray) and a.dtype == twin.dtype and a.shape == twin.shape):
            raise ValueError(f"hard loop: {name} must have the shape and type of its twin {twin.shape}")
    if not (isinstance(ring, np.ndarray) and ring.dtype == np.float64 and ring.ndim == 2
            and ring.shape[1] == N_FIELDS and ring.shape[0] >= 2 and ring.flags.c_contiguous):
        raise ValueError(f"hard loop: ring must be a contiguous float64 array of shape (n >= 2, {N_FIELDS})")
    if not (isinstance(bi, np.ndarray) and bi.dtype == np.int64 and isinstance(bf, np.ndarray)
            and bf.dtype == np.float64):
        raise ValueError("hard loop: the backend's bi/bf must be int64/float64 vectors (Backend.open)")
    start, n = int(rp[ref.RP_SAMPLES_START]), int(rp[ref.RP_SAMPLES_N])
    if start < 0 or n < 0 or start + n > samples.shape[0]:
        raise ValueError(f"hard loop: the trajectory window [{start}, {start + n}) does not fit samples "
                         f"({samples.shape[0]} entries)")
    return hard_loop(kind, bi, bf, lp, od, rp, rs, samples, cs, ss, ctl, st, pend_lp, pend_rp, ring, ring_idx,
                     hist, tbuf)


class SimulatedRun:
    """The hard loop on a fresh simulated stage, set up once and run by calling it.

    For the offline simulation (:mod:`piezo_rt.runtime.offline`), the daemon's
    JIT warm-up and the benchmarks: everything is built in the constructor, so
    that calling it is only the compiled loop.

    Parameters
    ----------
    cfg : Config
        Run with ``daq.backend: sim`` and the config's ``daq.clock``.
    n_edges : int
        Sample-clock edges to run (then the ramp to 0 V).
    ring : piezo_rt.runtime.ring.Ring, optional
        Telemetry ring; default a small one, with telemetry off.
    od : ndarray, optional
        Design vector (default: :func:`~piezo_rt.runtime.learning_design.design_vector` of ``cfg``).
    faults : str, optional
        Fault drills of the simulated backend (``PIEZO_RT_SIM_FAULTS`` syntax); default none.
    samples : ndarray, optional
        The reference's samples (kind ``file``), instead of reading ``reference.file``.
    settle_s : float, optional
        The run's e_rms sums start after this much time (s).
    """

    def __init__(self, cfg, n_edges, ring=None, od=None, faults="", samples=None, settle_s=0.0):
        from .. import config as C
        self.cfg = C.replace(cfg, **{"daq.backend": "sim"})
        self.backend = SimBackend(self.cfg, faults=faults)
        self.kind, self.bi, self.bf = self.backend.open()
        self.od = learning_design.design_vector(self.cfg) if od is None else od
        self.lp = ctl_.loop_params(self.cfg)
        self.rp, self.rs, smp = ref.arrays(self.cfg.reference, self.cfg.period_s, samples=samples,
                                           motion=self.cfg.motion)
        self.samples = smp
        self.cs, self.ss = ctl_.new_state(), safety.new_state(self.lp)
        self.ctl, self.st, self.hist, self.tbuf = new_control()
        self.ctl[C_MAX_SAMPLES] = n_edges
        self.ctl[C_SETTLE_EDGES] = int(round(settle_s / self.cfg.period_s))
        self.ctl[C_TELEMETRY] = 1 if ring is not None else 0
        self.ring = ring if ring is not None else Ring(64)

    def __call__(self):
        """Run the loop to its end; returns the loop samples run."""
        if self.cfg.daq.clock == "realtime":
            self.backend.start_clock()
        return run(self.kind, self.bi, self.bf, self.lp, self.od, self.rp, self.rs, self.samples, self.cs, self.ss,
                   self.ctl, self.st, self.lp.copy(), self.rp.copy(), self.ring.data, self.ring.idx, self.hist,
                   self.tbuf)
