"""Tests of piezo_rt.runtime.loop.hard_loop's own bookkeeping, in process and in milliseconds: the ramp at the end
of a run, late counts and missed edges (t_s and the reference keep time with the clock), the trips of the fault
drills, the DAQ statuses (warnings counted, the first error tripping with its code, MAX_DAQ_ERRORS consecutive
errors ending the loop without the ramp) through the real DAQmx kernels calling a scripted driver, the parameter
double buffer applied once between two samples, stop requests, and the settle edges and sums behind e_rms.

The scripted driver is three numba C callbacks behind the daqmx backend's I/O protocol: its "task handle" is
the address of a float64 script holding, per cycle, the statuses of the wait, the read and the write, and the
isLate flag; it logs every value written."""

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from numba import carray, cfunc, types

from piezo_rt import config as C
from piezo_rt import metrics
from piezo_rt.control import layout as cl
from piezo_rt.control import controller as ctl_
from piezo_rt.control import reference as ref
from piezo_rt.control import safety
from piezo_rt.runtime import clock, daqmx
from piezo_rt.runtime import layout as rl
from piezo_rt.runtime import loop
from piezo_rt.runtime import ring as tring
from plain import PLAIN  # noqa: E402 (tests/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
BASE = C.replace(PLAIN, **{"daq.clock": "virtual", "safety.ramp_down_s": 0.002})
T = BASE.period_s
RAMP_N = 40                                # 2 ms at 20 kHz


def _run(n_edges, faults="", cfg=BASE, settle_s=0.0, cap=None):
    r = loop.SimulatedRun(cfg, n_edges, ring=tring.Ring(cap or n_edges + 4 * RAMP_N + 64), faults=faults,
                          settle_s=settle_s)
    k = r()
    d = r.ring.tail(r.ring.capacity)
    assert d.shape[0] == k and r.ring.overruns == 0
    return r, k, d


def _yr(t_s, cfg=BASE):
    rc = cfg.reference
    return rc.offset_nm + rc.amplitude_nm * np.sin(2 * np.pi * rc.freqs_hz[0] * t_s + rc.phase_rad)


F = {name: getattr(rl, "F_" + name.upper()) for name in rl.FIELDS}


def _flags(d):
    return d[:, F["flags"]].astype(int)


# ------------------------------------------------------------------------------------- a plain run
def test_run_to_its_edges_then_ramp_to_zero_and_hold_it():
    r, k, d = _run(2000)
    c = r.ctl
    assert c[rl.C_STATE] == rl.STATE_STOPPED and c[rl.C_TRIP] == cl.TRIP_NONE
    assert k == c[rl.C_SAMPLES] == c[rl.C_EDGES] == c[rl.C_HEARTBEAT] == 2000 + RAMP_N + 1
    assert c[rl.C_RAMP_START] == 2000 and c[rl.C_LATE] == c[rl.C_MISSED] == c[rl.C_RESUMES] == 0
    np.testing.assert_array_equal(d[:, F["k"]], np.arange(k))
    np.testing.assert_allclose(d[:, F["t_s"]], np.arange(k) * T, rtol=1e-12)
    np.testing.assert_allclose(d[:, F["yr_nm"]], _yr(np.arange(k) * T), atol=1e-9)
    f, u = _flags(d), d[:, F["u_v"]]
    assert not np.any(f[:2000] & cl.FLAG_RAMP) and np.all(f[2000:] & cl.FLAG_RAMP)
    assert not np.any(f & cl.FLAG_TRIP)
    # the ramp: RAMP_N equal steps from the last command to 0 V, then 0 V for two samples
    np.testing.assert_allclose(np.diff(u[1999:2000 + RAMP_N]), -u[1999] / RAMP_N, rtol=1e-6)
    assert u[2000 + RAMP_N - 1] == 0.0 and u[-1] == 0.0 and u[-3] != 0.0
    assert r.backend.last_output_v == 0.0
    assert r.st[rl.T_U_V] == 0.0 and r.st[rl.T_T_S] == pytest.approx((k - 1) * T)
    assert r.hist.sum() == k                                  # one latency per sample


def test_stop_request_before_the_first_sample():
    for stop, trip in ((1, cl.TRIP_NONE), (cl.TRIP_SIGNAL, cl.TRIP_SIGNAL), (cl.TRIP_EXCEPTION, cl.TRIP_EXCEPTION)):
        r = loop.SimulatedRun(BASE, 10 ** 9)
        r.ctl[rl.C_STOP] = stop
        assert r() == 2                                       # 0 V written and held, at once
        assert r.ctl[rl.C_TRIP] == trip and r.ctl[rl.C_RAMP_START] == 0


def test_run_refuses_arrays_that_do_not_fit():
    r = loop.SimulatedRun(BASE, 10)
    args = [r.kind, r.bi, r.bf, r.lp, r.od, r.rp, r.rs, r.samples, r.cs, r.ss, r.ctl, r.st, r.lp.copy(), r.rp.copy(),
            r.ring.data, r.ring.idx, r.hist, r.tbuf]
    for i, name, bad in ((3, "lp", r.lp.astype(np.float32)), (8, "cs", r.cs[:10].copy()), (10, "ctl", r.ctl * 1.0),
                         (12, "pend_lp", r.lp[:5].copy())):
        a = list(args)
        a[i] = bad
        with pytest.raises(ValueError, match=f"hard loop: {name}"):
            loop.run(*a)


# ------------------------------------------------------------------------------------- late and missed edges
def test_missed_edges_advance_t_s_and_the_reference():
    n, m = 1500, 37
    r, k, d = _run(3000, faults=f"missed@{n}:{m}")
    c = r.ctl
    assert c[rl.C_TRIP] == cl.TRIP_NONE
    assert c[rl.C_LATE] == 1 and c[rl.C_RESUMES] == 1
    assert c[rl.C_MISSED] == m                                # the edges that passed without a sample
    assert c[rl.C_EDGES] - c[rl.C_SAMPLES] == m               # edges that passed without a loop sample
    assert c[rl.C_RAMP_START] == 3000 - m                     # the run ends on its edge count, not its samples
    np.testing.assert_array_equal(d[:, F["k"]], np.arange(k))           # telemetry k stays contiguous
    edge = np.arange(k) + np.where(np.arange(k) >= n, m, 0)
    np.testing.assert_allclose(d[:, F["t_s"]], edge * T, rtol=1e-12)   # t_s jumps over the missed edges
    np.testing.assert_allclose(d[:, F["yr_nm"]], _yr(edge * T), atol=1e-9)
    f = _flags(d)
    assert f[n] & cl.FLAG_LATE and f[n] & cl.FLAG_RESUME
    assert not np.any(np.delete(f, n) & (cl.FLAG_LATE | cl.FLAG_RESUME))
    u = d[:, F["u_v"]]
    assert not f[n - 1] & (cl.FLAG_CLAMPED | cl.FLAG_SLEW)
    assert u[n] == pytest.approx(u[n - 1], abs=1e-15)         # the resume blend: the held command


def test_a_stall_longer_than_max_late_in_row_trips_there():
    n = 800
    cfg = C.replace(BASE, **{"safety.max_late_in_row": 10})
    r, k, d = _run(2000, faults=f"missed@{n}:9", cfg=cfg)     # late = 10: at the limit
    assert r.ctl[rl.C_TRIP] == cl.TRIP_LATE_ROW and r.ctl[rl.C_RAMP_START] == n
    f = _flags(d)
    assert np.all(f[n:] & cl.FLAG_TRIP) and not np.any(f[:n] & cl.FLAG_TRIP)
    assert d[-1, F["u_v"]] == 0.0 and k == n + RAMP_N + 1


def test_repeated_stalls_trip_the_late_per_second_rate():
    cfg = C.replace(BASE, **{"safety.max_late_per_s": 50})
    r, k, d = _run(20000, faults="stalls@100:4:100:20", cfg=cfg)   # 5 late edges every 100 cycles
    assert r.ctl[rl.C_TRIP] == cl.TRIP_LATE_RATE
    assert r.ctl[rl.C_RAMP_START] == 100 + 9 * 100                   # the 10th stall: 50 late edges
    assert r.ctl[rl.C_LATE] == 10 and r.ctl[rl.C_MISSED] == 40      # the ramp ends before the next stall


@pytest.mark.parametrize("fault, trip", [("nan@700", cl.TRIP_NAN), ("range@700", cl.TRIP_SENSOR_RANGE)])
def test_sensor_drills_trip_at_their_cycle(fault, trip):
    r, k, d = _run(2000, faults=fault)
    assert r.ctl[rl.C_TRIP] == trip and r.ctl[rl.C_RAMP_START] == 700
    f, u = _flags(d), d[:, F["u_v"]]
    assert np.all(f[700:] & cl.FLAG_TRIP) and np.all(f[700:] & cl.FLAG_RAMP)
    assert np.isfinite(u).all() and u[-1] == 0.0 and u[-2] == 0.0
    if fault.startswith("nan"):
        assert np.isnan(d[700, F["y_nm"]]) and np.isfinite(d[701, F["y_nm"]])
    assert k == 700 + RAMP_N + 1


# ------------------------------------------------------------------------------------- settle edges and sums
def test_settle_edges_and_the_sums_behind_e_rms():
    settle = 0.05                                              # 1000 edges
    r, k, d = _run(3000, faults="missed@1500:20", settle_s=settle)
    assert r.ctl[rl.C_SETTLE_EDGES] == 1000
    f = _flags(d)
    edge = np.rint(d[:, F["t_s"]] / T).astype(int)
    tracked = (edge >= 1000) & ((f & cl.FLAG_RAMP) == 0)
    e = d[:, F["e_nm"]]
    assert r.ctl[rl.C_TRACK_N] == tracked.sum() == 3000 - 1000 - 20
    assert r.st[rl.T_E2_SUM] == pytest.approx(np.sum(e[tracked] ** 2), rel=1e-12)
    assert r.st[rl.T_E_SUM] == pytest.approx(np.sum(e[tracked]), rel=1e-9)
    assert r.ctl[rl.C_SLEW_N] == np.sum((f[tracked] & cl.FLAG_SLEW) != 0)
    # the run's e_rms, as the daemon's summary forms it
    assert math.sqrt(r.st[rl.T_E2_SUM] / r.ctl[rl.C_TRACK_N]) == pytest.approx(np.sqrt(np.mean(e[tracked] ** 2)))


def test_slew_limited_samples_are_counted():
    cfg = C.replace(BASE, **{"safety.slew_v_per_s": 20.0})    # 1 mV per sample: the start is slew-limited
    r, k, d = _run(2000, cfg=cfg)
    f = _flags(d)
    slewed = np.sum((f[:2000] & cl.FLAG_SLEW) != 0)
    assert slewed > 10 and r.ctl[rl.C_SLEW_N] == slewed


# ------------------------------------------------------------------------------------- DAQ statuses, scripted
NMAX = 512
ROW, ROWLEN = 8, 4                                  # per cycle: wait status, isLate, read status, write status
LOG = ROW + ROWLEN * NMAX
SCRIPT_SIZE = LOG + NMAX
_wait_sig = types.int32(types.CPointer(types.float64), types.float64, types.CPointer(types.int32))
_read_sig = types.int32(types.CPointer(types.float64), types.float64, types.CPointer(types.float64), types.voidptr)
_write_sig = types.int32(types.CPointer(types.float64), types.int32, types.float64, types.float64, types.voidptr)


@cfunc(_wait_sig, nopython=True, cache=True)
def _script_wait(task, timeout, is_late):
    s = carray(task, (SCRIPT_SIZE,))
    i = int(s[0])
    s[0] = i + 1
    if i >= NMAX:
        is_late[0] = 0
        return 0
    is_late[0] = int(s[ROW + ROWLEN * i + 1])
    return int(s[ROW + ROWLEN * i])


@cfunc(_read_sig, nopython=True, cache=True)
def _script_read(task, timeout, value, reserved):
    s = carray(task, (SCRIPT_SIZE,))
    i = int(s[0]) - 1
    value[0] = s[2]
    return int(s[ROW + ROWLEN * i + 2]) if i < NMAX else 0


@cfunc(_write_sig, nopython=True, cache=True)
def _script_write(task, auto_start, timeout, v, reserved):
    s = carray(task, (SCRIPT_SIZE,))
    i = int(s[0]) - 1
    j = int(s[1])
    s[1] = j + 1
    if j < NMAX:
        s[LOG + j] = v
    return int(s[ROW + ROWLEN * i + 3]) if i < NMAX else 0


class Scripted:
    """The hard loop on the daqmx kind, its driver calls answered by the script."""

    def __init__(self, n_edges, ai_v=0.0312):
        self.script = np.zeros(SCRIPT_SIZE)
        self.script[2] = ai_v
        bi = np.zeros(daqmx.BI_SIZE, dtype=np.int64)
        bi[daqmx.BI_AI_TASK] = bi[daqmx.BI_AO_TASK] = self.script.ctypes.data
        bi[daqmx.BI_FN_WAIT], bi[daqmx.BI_FN_READ], bi[daqmx.BI_FN_WRITE] = (
            _script_wait.address, _script_read.address, _script_write.address)
        bi[daqmx.BI_FN_GETTIME] = clock.addresses()[0]
        bi[daqmx.BI_PERIOD_NS] = 10 ** 15       # the edges missed are the script's, never the wall clock's
        bf = np.zeros(daqmx.BF_SIZE)
        bf[daqmx.BF_TIMEOUT] = 1.0
        self.bi, self.bf = bi, bf
        cfg = BASE
        self.lp, self.od = ctl_.loop_params(cfg), ctl_.design_vector(cfg)
        self.rp, self.rs, self.samples = ref.arrays(cfg.reference, cfg.period_s)
        self.cs, self.ss = ctl_.new_state(), safety.new_state(self.lp)
        self.ctl, self.st, self.hist, self.tbuf = loop.new_control()
        self.ctl[rl.C_MAX_SAMPLES] = n_edges
        self.ctl[rl.C_TELEMETRY] = 1
        self.ring = tring.Ring(NMAX)

    def at(self, cycle, wait=0, late=0, read=0, write=0):
        self.script[ROW + ROWLEN * cycle:ROW + ROWLEN * (cycle + 1)] = (wait, late, read, write)
        return self

    def __call__(self):
        k = loop.run(rl.BACKEND_DAQMX, self.bi, self.bf, self.lp, self.od, self.rp, self.rs, self.samples, self.cs,
                     self.ss, self.ctl, self.st, self.lp.copy(), self.rp.copy(), self.ring.data, self.ring.idx,
                     self.hist, self.tbuf)
        self.written = self.script[LOG:LOG + int(self.script[1])].copy()
        self.data = self.ring.tail(NMAX)
        return k


def test_scripted_driver_clean_run():
    s = Scripted(100)
    k = s()
    assert k == 100 + RAMP_N + 1 and s.ctl[rl.C_TRIP] == 0 and s.ctl[rl.C_WARNINGS] == 0
    assert s.written.size == k and s.written[-1] == 0.0 and s.written[-2] == 0.0
    np.testing.assert_array_equal(s.written, s.data[:, F["u_v"]])    # what was written is what telemetry says
    assert s.ctl[rl.C_LAST_WRITE_OK] == 1


def test_daq_warnings_are_counted_not_tripped():
    s = Scripted(100).at(3, wait=209802, late=1).at(5, read=200011).at(7, write=209801)
    k = s()
    assert s.ctl[rl.C_TRIP] == 0 and k == 100 + RAMP_N + 1
    assert s.ctl[rl.C_WARNINGS] == 3 and s.ctl[rl.C_LAST_WARNING] == 209801
    assert s.ctl[rl.C_DAQ_ERRORS] == 0
    assert s.ctl[rl.C_LATE] == 1 and s.ctl[rl.C_MISSED] == 0 and _flags(s.data)[3] & cl.FLAG_LATE


@pytest.mark.parametrize("where", ["wait", "read", "write"])
def test_the_first_daq_error_trips_with_its_code_and_the_loop_ramps(where):
    s = Scripted(300).at(20, **{where: -200279}).at(24, write=-209801)
    k = s()
    assert s.ctl[rl.C_TRIP] == cl.TRIP_DAQ and s.ctl[rl.C_TRIP_STATUS] == -200279     # the first error's code
    assert s.ctl[rl.C_DAQ_ERRORS] == 2
    ramp_at = 21 if where == "write" else 20         # an error of the write is seen after this cycle's write
    assert s.ctl[rl.C_RAMP_START] == ramp_at
    assert k == ramp_at + RAMP_N + 1 and s.written[-1] == 0.0 and s.written[-2] == 0.0
    f = _flags(s.data)
    assert np.all(f[ramp_at:] & cl.FLAG_TRIP) and not np.any(f[:ramp_at] & cl.FLAG_TRIP)
    if where != "write":
        assert np.isnan(s.data[20, F["y_nm"]])       # no reading this cycle


def test_max_daq_errors_in_a_row_end_the_loop_without_the_ramp():
    s = Scripted(300)
    for c in range(30, NMAX):
        s.at(c, wait=-200045, write=-200045)        # the device is gone
    k = s()
    assert rl.MAX_DAQ_ERRORS == 3
    assert k == 30 + rl.MAX_DAQ_ERRORS - 1          # the cycle of the third error is not completed
    assert s.ctl[rl.C_STATE] == rl.STATE_STOPPED and s.ctl[rl.C_TRIP] == cl.TRIP_DAQ
    assert s.ctl[rl.C_TRIP_STATUS] == -200045 and s.ctl[rl.C_DAQ_ERRORS] == 2 * rl.MAX_DAQ_ERRORS
    assert s.ctl[rl.C_LAST_WRITE_OK] == 0
    assert s.written.size == 30 + rl.MAX_DAQ_ERRORS
    assert s.written[-1] != 0.0                     # the ramp did not get to 0 V: the daemon writes it on demand


def test_daq_errors_not_in_a_row_let_the_ramp_finish():
    s = Scripted(300)
    for c in range(30, 200, 2):
        s.at(c, read=-200279)
    k = s()
    assert s.ctl[rl.C_TRIP] == cl.TRIP_DAQ and s.ctl[rl.C_RAMP_START] == 30
    assert k == 30 + RAMP_N + 1 and s.written[-1] == 0.0


def test_daqmx_late_flag_with_missed_edges():
    """isLate from the driver and the edges missed from the clock: the late count, like the simulator's."""
    s = Scripted(100).at(10, late=1)
    s()
    assert s.ctl[rl.C_LATE] == 1 and s.ctl[rl.C_MISSED] == 0 and s.ctl[rl.C_RESUMES] == 0


# ------------------------------------------------------------------------------------- parameter double buffer
class Gated:
    """The hard loop in a thread, held by a full telemetry ring (virtual clock with back-pressure).

    Held at sample h: samples 0 .. h-1 are in the ring, sample h has picked up its parameters, been computed
    and written (its latency is in the histogram) and waits to be pushed; sample h + 1 has not started. Each
    step lets exactly one more sample through."""

    def __init__(self, cap, cfg=BASE):
        loop.SimulatedRun(cfg, 10)()                     # compiled before the thread starts
        self.r = r = loop.SimulatedRun(cfg, 10 ** 9, ring=tring.Ring(cap))
        r.ctl[rl.C_BACKPRESSURE] = 1
        self.pend_lp, self.pend_rp = r.lp.copy(), r.rp.copy()
        self.cap = cap
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()
        self.held = cap
        self._hold(cap)

    def _run(self):
        r = self.r
        self.k = loop.run(r.kind, r.bi, r.bf, r.lp, r.od, r.rp, r.rs, r.samples, r.cs, r.ss, r.ctl, r.st,
                          self.pend_lp, self.pend_rp, r.ring.data, r.ring.idx, r.hist, r.tbuf)

    def _hold(self, h):
        end = time.monotonic() + 120                     # a hang guard, not a timing test
        while not (self.r.ring.idx[0] == h and self.r.hist.sum() == h + 1):
            if time.monotonic() > end:
                self.stop()
                pytest.fail(f"the gated loop did not reach sample {h}")
            time.sleep(1e-4)

    def step(self, n=1):
        """Let n more samples through; held at the sample after them."""
        self.r.ring.idx[1] += n                           # the consumer's release point: n records free
        self.held += n
        self._hold(self.held)

    def stop(self):
        self.r.ctl[rl.C_STOP] = 1
        self.r.ring.idx[1] = self.r.ring.idx[0]
        self.th.join(60)
        assert not self.th.is_alive()


def test_parameter_double_buffer_applied_once_between_samples():
    n = 2000                                               # the switch after sample n (0.1 s): under way
    g = Gated(n)
    r = g.r
    try:
        assert r.ctl[rl.C_PARAM_APPLIED] == 0
        old_rho2 = r.lp[cl.LP_RHO2]
        g.pend_lp[:] = ctl_.loop_params(C.replace(BASE, **{"controller.rho2": 2 * old_rho2}))
        g.pend_rp[ref.RP_AMPLITUDE_NM] = 100.0
        r.ctl[rl.C_PARAM_SEQ] = 1                          # published while sample n waits: for sample n + 1
        g.step()                                           # sample n + 1 computed
        assert r.ctl[rl.C_PARAM_APPLIED] == 1
        np.testing.assert_array_equal(r.lp, g.pend_lp)
        np.testing.assert_array_equal(r.rp, g.pend_rp)
        g.step()
        before, after = r.ring.tail(2)                     # samples n and n + 1
        assert (before[F["k"]], after[F["k"]]) == (n, n + 1)
        assert not (int(before[F["flags"]]) | int(after[F["flags"]])) & (cl.FLAG_SLEW | cl.FLAG_CLAMPED)
        eps = r.lp[cl.LP_EPS]

        def law(sigma, rho2):                              # eq. 27 with ρ1 = 0 (sim.yaml)
            return -rho2 * sigma / (abs(sigma) + eps)

        s0, s1 = before[F["sigma_hat"]], after[F["sigma_hat"]]
        assert before[F["u_v"]] == pytest.approx(law(s0, old_rho2), rel=1e-12)     # sample n: the old law
        # bumpless, between samples n and n + 1: the law's step at sample n's σ̂ went into the bump term,
        # which sample n + 1 added to the new law; it has decayed twice since (samples n + 1, n + 2)
        du = law(s0, old_rho2) - law(s0, 2 * old_rho2)
        assert after[F["u_v"]] == pytest.approx(law(s1, 2 * old_rho2) + du, rel=1e-9)
        assert r.cs[cl.CS_BUMP_V] == pytest.approx(du * r.lp[cl.LP_BUMP_DECAY] ** 2, rel=1e-9)
        # so the command moves by what the new law moves in a sample, not by the step du
        assert after[F["u_v"]] - before[F["u_v"]] == pytest.approx(law(s1, 2 * old_rho2) - law(s0, 2 * old_rho2),
                                                                    rel=1e-6, abs=1e-12)
        # the reference: sample n + 1 still at the old amplitude, which then slews at reference.slew_nm_s
        a_step = BASE.reference.slew_nm_s * T
        edge = np.array([n, n + 1]) * T
        np.testing.assert_allclose([before[F["yr_nm"]], after[F["yr_nm"]]], _yr(edge), atol=1e-9)
        assert r.rs[ref.RS_AMPLITUDE_NM] == pytest.approx(312.5 - a_step)             # one advance (n + 1)
        # a pending buffer written without a new sequence number is not applied
        g.pend_lp[cl.LP_RHO2] = 99.0
        g.step(5)
        assert r.lp[cl.LP_RHO2] == 2 * old_rho2 and r.ctl[rl.C_PARAM_APPLIED] == 1
        assert r.rs[ref.RS_AMPLITUDE_NM] == pytest.approx(100.0)                      # slewed there, and held
        g.pend_lp[cl.LP_RHO2] = 3 * old_rho2
        r.ctl[rl.C_PARAM_SEQ] = 2
        g.step()
        assert r.lp[cl.LP_RHO2] == 3 * old_rho2 and r.ctl[rl.C_PARAM_APPLIED] == 2
    finally:
        g.stop()
    assert r.ctl[rl.C_STATE] == rl.STATE_STOPPED and r.st[rl.T_U_V] == 0.0


# ------------------------------------------------------------------------------------- instability at any frequency
SIM = C.load(ROOT / "configs" / "sim.yaml")
SOFT = {"controller.law": "pi", "stage.mechanics.resonance_hz": 350.0, "stage.mechanics.damping_ratio": 0.02}
TO_50UM = {"reference.kind": "step", "reference.offset_nm": 0.0, "reference.amplitude_nm": 5e4,
           "reference.step_slewed": True}        # to 50 µm at reference.slew_nm_s (1 mm/s: 50 ms), then held


def _before_ramp(r):
    return (r.flags & cl.FLAG_RAMP) == 0


def test_the_preset_pi_on_a_soft_stage_is_stopped_within_5_um():
    """The PI tuned for the 700 Hz stage, on a 350 Hz one with ζ 0.02: its loop rings up at ~350 Hz, crossing
    the following-error limit only near its peaks. The error's oscillation trip ends it within 5 µm."""
    from piezo_rt.runtime import offline
    r = offline.simulate(C.replace(SIM, **SOFT, **TO_50UM), 0.3)
    pre = _before_ramp(r)
    assert r.trip == cl.TRIP_ERROR_OSCILLATION
    assert np.max(np.abs(r.e_nm[pre])) <= 5000.0
    f, a = metrics.peak_line(r.e_nm[pre][-400:], T)                # the last 20 ms: the oscillation
    assert 250.0 < f < 450.0
    # the same PI and reference on the stage it was tuned for: no trip
    ok = offline.simulate(C.replace(SIM, **{"controller.law": "pi"}, **TO_50UM), 0.3)
    assert not ok.tripped and np.max(np.abs(ok.e_nm[_before_ramp(ok)][2000:])) < 100.0


@pytest.mark.parametrize("law", ["tracking_smc", "pi"])
@pytest.mark.parametrize("kind, f_hz", [("sine", 100.0), ("triangle", 50.0)])
def test_tracking_fast_references_does_not_trip(law, kind, f_hz):
    """40 µm at 100 Hz (sine) and at 50 Hz (triangle, a raster's line) around 50 µm: the error's content above
    100 Hz is what the reference's content there explains; no trip."""
    from piezo_rt.runtime import offline
    cfg = C.replace(SIM, **{"controller.law": law, "reference.kind": kind, "reference.amplitude_nm": 4e4,
                            "reference.offset_nm": 5e4, "reference.freqs_hz": (f_hz,)})
    r = offline.simulate(cfg, 0.5)
    assert not r.tripped
    assert np.max(np.abs(r.e_nm[_before_ramp(r)][1000:])) < 5000.0     # after the first 50 ms: tracked


def test_a_step_of_50_um_does_not_trip():
    from piezo_rt.runtime import offline
    cfg = C.replace(SIM, **{"reference.kind": "step", "reference.offset_nm": 0.0, "reference.amplitude_nm": 5e4,
                            "reference.step_time_s": 0.05})
    r = offline.simulate(cfg, 0.3)
    assert not r.tripped and np.max(np.abs(r.e_nm)) > 4e4       # the step was taken, explained


def test_sgn_chatter_is_reported_and_trips_when_max_chatter_s_is_set():
    """eq. (20) with ρ2 = 0.1 V chatters at ~0.08 V rms above 1 kHz, under the 0.1 V oscillation trip."""
    cfg = C.replace(SIM, **{"controller.law": "sgn", "controller.rho2": 0.1, "daq.clock": "virtual"})
    r = loop.SimulatedRun(cfg, int(1.0 / T))
    r()
    assert r.ctl[rl.C_TRIP] == cl.TRIP_NONE
    assert r.st[rl.T_CHATTER_MAX_S] > metrics.CHATTER_S and r.st[rl.T_UHF_MAX_V] < cfg.safety.max_u_hf_rms_v
    r = loop.SimulatedRun(C.replace(cfg, **{"safety.max_chatter_s": 0.3}), int(1.0 / T))
    r()
    assert r.ctl[rl.C_TRIP] == cl.TRIP_CHATTER
    assert r.st[rl.T_CHATTER_S] == pytest.approx(0.3, abs=T)
    assert r.ctl[rl.C_RAMP_START] * T < 0.5
