"""The daemon process: the hard-loop thread and the Python threads around it.

Threads (LinuxCNC-HAL style: explicit threads, signals between them through
preallocated arrays):

``loop``
    real-time setup (SCHED_FIFO, affinity, mlockall, gc.freeze), then the
    compiled :func:`piezo_rt.runtime.loop.hard_loop`, which holds no GIL.
``telemetry``
    drains the ring into the telemetry file (:mod:`piezo_rt.runtime.telemetry`).
``control-io``, ``control-handler``, ``control-wait``
    the Unix-socket server (:mod:`piezo_rt.daemon.ipc`): status, set, stop, record
    (one selector thread, one thread calling :meth:`Daemon.handle`, one for the wait of ``stop``).
``watchdog``
    feeds systemd's watchdog while the loop's heartbeat advances.
main
    signals (SIGTERM/SIGINT request the ramp to 0 V), sd_notify, the summary.
"""

from __future__ import annotations

import logging
import os
import signal
import stat
import threading
import time

import numpy as np

from .. import config as C
from .. import metrics, paths
from ..control import controller as ctl
from ..control import layout as cl
from ..control import reference as ref
from ..control import safety
from ..errors import EXIT_DAQ, EXIT_OK, EXIT_TRIP
from ..runtime import layout as rl
from ..runtime import loop as L
from ..runtime import telemetry as tl
from . import sched, sdnotify
from . import ipc
from .ipc import ControlServer, Deferred, RequestError
from .lock import DeviceLock

log = logging.getLogger("piezo_rt.daemon")

#: keys ``piezo-rt set`` may change while running (all applied bumplessly)
SETTABLE = {
    "reference.freqs_hz": "reference", "reference.amplitude_nm": "reference", "reference.offset_nm": "reference",
    "reference.slew_nm_s": "reference",
    "controller.rho1": "loop", "controller.rho2": "loop", "controller.eps": "loop",
    "controller.ki_v_per_nm_s": "loop", "controller.feedforward.enabled": "loop",
    "controller.pi.kp_v_per_nm": "loop", "controller.pi.ki_v_per_nm_s": "loop", "controller.law": "loop",
}
#: safety limits ``set`` may change, and which way is stricter: +1 a smaller value, -1 a larger one.
#: A value is refused when it is looser than the config the daemon started with.
SAFETY_STRICTER = {
    "safety.u_max_v": +1, "safety.u_min_v": -1, "safety.slew_v_per_s": +1, "safety.sensor_max_v": +1,
    "safety.sensor_min_v": -1, "safety.max_late_in_row": +1, "safety.max_late_per_s": +1,
    "safety.max_error_nm": +1, "safety.max_error_s": +1, "safety.max_u_hf_rms_v": +1,
}
SETTABLE.update({k: "loop" for k in SAFETY_STRICTER})
#: signals that would end the process and can be caught: each ramps to 0 V, flushes and prints the summary
STOP_SIGNALS = tuple(getattr(signal, n) for n in (
    "SIGHUP", "SIGINT", "SIGQUIT", "SIGABRT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGTERM", "SIGVTALRM", "SIGPROF",
    "SIGXCPU", "SIGXFSZ", "SIGIO", "SIGPWR", "SIGSTKFLT", "SIGTRAP", "SIGSYS") if hasattr(signal, n))


def latency_percentiles(hist):
    """p50, p99, p99.9 and max (µs) of a 1 µs-bin histogram (last bin = overflow)."""
    hist = hist.copy()            # the loop goes on counting: work on one snapshot
    n = int(hist.sum())
    if n == 0:
        return {"p50": None, "p99": None, "p99_9": None, "max": None}
    c = np.cumsum(hist)
    out = {}
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p99_9", 0.999)):
        out[name] = float(np.searchsorted(c, q * n))
    out["max"] = float(np.nonzero(hist)[0][-1])
    return out


class Daemon:
    """One stage under control: backend, hard loop, telemetry, control socket.

    Parameters
    ----------
    cfg : Config
    config_path : str, optional
        Reported in ``status``.
    """

    def __init__(self, cfg, config_path=None):
        self.cfg = cfg
        self.config_path = config_path
        self.lock = None
        self.backend = None
        self.server = None
        self.writer = None
        self.watchdog = None
        self.thread = None
        self.exc = None
        self.rt_warnings = []
        self._stop_lock = threading.Lock()
        self._done = threading.Event()
        self.summary = None
        self.started_at = None
        self.telemetry_path = None
        self.zero_error = None
        self.stop_errors = []           # what failed on the way out (the summary names each)
        self.cfg_started = cfg          # safety limits may get stricter than this, never looser

    # ---------------------------------------------------------------- setup
    def prepare(self):
        """Everything before the first sample: limits, design, lock, backend, JIT warm-up."""
        cfg = self.cfg
        self.design = ctl.design_observer(cfg)           # raises on an unusable design, before any I/O
        for w in self.design.warnings:
            log.warning("observer: %s", w)
        self.od = ctl.design_vector(cfg, self.design)
        self._socket_access()                            # unknown users/groups fail here, before any I/O
        self.lp = ctl.loop_params(cfg)
        self.rp, self.rs, self.samples = ref.arrays(cfg.reference, cfg.period_s)
        self.cs = ctl.new_state()
        self.ss = safety.new_state(self.lp)
        self.pend_lp = self.lp.copy()
        self.pend_rp = self.rp.copy()
        self.ctl, self.st, self.hist, self.tbuf = L.new_control()
        cap = max(1024, int(cfg.daemon.ring_seconds * cfg.daq.sample_rate_hz))
        self.ring = tl.Ring(cap)
        self.ctl[rl.C_TELEMETRY] = 1 if cfg.daemon.telemetry else 0
        self.ctl[rl.C_SETTLE_EDGES] = int(round(cfg.experiment.settle_s * cfg.daq.sample_rate_hz))
        # a virtual clock has no deadline to miss: it waits for the telemetry writer instead of dropping
        self.ctl[rl.C_BACKPRESSURE] = 1 if (cfg.daq.backend == "sim" and cfg.daq.clock == "virtual") else 0
        self.lock = DeviceLock.for_device(cfg.daq.device if cfg.daq.backend == "daqmx" else f"sim-{cfg.daq.device}",
                                          str(paths.secure_dir(paths.lock_dir(cfg.daemon))))
        self.lock.acquire()
        self._warm_up()
        self.backend = L.make_backend(cfg)
        self.kind, self.bi, self.bf = self.backend.open()
        if cfg.daemon.telemetry:
            tdir = paths.secure_dir(paths.telemetry_dir(cfg.daemon))
            stamp = time.strftime("%Y%m%dT%H%M%S")
            self.telemetry_path = str(tdir / f"{stamp}-{os.getpid()}.npy")
            d = cfg.daemon
            # raises UsageError (one line) on an unwritable directory; on a full one it starts stopped (status)
            self.writer = tl.TelemetryWriter(self.ring, self.telemetry_path,
                                             flush_interval_s=d.flush_interval_s,
                                             sample_rate_hz=cfg.daq.sample_rate_hz,
                                             metadata={"config": C.to_dict(cfg), "config_path": self.config_path},
                                             file_bytes=int(d.telemetry_file_mb * tl.MIB),
                                             max_total_bytes=int(d.telemetry_max_total_mb * tl.MIB),
                                             min_free_bytes=int(d.telemetry_min_free_mb * tl.MIB))
        d = cfg.daemon
        self.server = ControlServer(str(self.socket_path), self.handle, allowed_uids=self.allowed_uids,
                                    allowed_gids=self.allowed_gids, group=self.socket_group,
                                    max_clients=d.max_clients, idle_timeout_s=d.client_idle_timeout_s,
                                    request_timeout_s=d.request_timeout_s, max_requests_per_s=d.max_requests_per_s)

    def _socket_access(self):
        """Resolve ``daemon.allowed_users``/``allowed_groups``; create the socket's directory (of its group)."""
        d = self.cfg.daemon
        self.allowed_uids = tuple(int(u) for u in d.allowed_uids) + ipc.resolve_users(d.allowed_users)
        self.allowed_gids = ipc.resolve_groups(d.allowed_groups) + tuple(int(g) for g in d.allowed_gids)
        self.socket_group = self.allowed_gids[0] if self.allowed_gids else None
        self.socket_path = paths.socket_path(d)
        parent = paths.secure_dir(self.socket_path.parent, group=self.socket_group)
        st = os.stat(parent)
        if self.socket_group is not None and st.st_gid != self.socket_group and not st.st_mode & stat.S_IXOTH:
            log.warning("members of group %d cannot reach the control socket: its directory %s is group %d, "
                        "mode %04o", self.socket_group, parent, st.st_gid, stat.S_IMODE(st.st_mode))

    def _warm_up(self):
        """Compile (or load from cache) the loop by running it on a throw-away simulated stage."""
        L.SimulatedRun(C.replace(self.cfg, **{"daq.clock": "virtual"}), 8, od=self.od)()

    # ---------------------------------------------------------------- run
    def start(self, duration_s=None):
        """Start telemetry, the control socket and the loop thread."""
        if duration_s:
            self.ctl[rl.C_MAX_SAMPLES] = int(round(duration_s * self.cfg.daq.sample_rate_hz))
        if self.writer:
            self.writer.start()
        self.server.start()
        self.started_at = time.time()
        self.thread = threading.Thread(target=self._loop_thread, name="piezo-rt-loop", daemon=True)
        self.thread.start()
        while self.ctl[rl.C_STATE] == rl.STATE_INIT and self.thread.is_alive():
            time.sleep(0.001)
        self.watchdog = sdnotify.Watchdog(lambda: int(self.ctl[rl.C_HEARTBEAT]))
        sdnotify.ready(f"tracking on {self.cfg.daq.backend} backend")
        self.watchdog.start()
        log.info("ready: %s backend, %g Hz, socket %s, telemetry %s", self.cfg.daq.backend,
                 self.cfg.daq.sample_rate_hz, paths.socket_path(self.cfg.daemon), self.telemetry_path)

    def _loop_thread(self):
        d = self.cfg.daemon
        try:
            self.rt_warnings = sched.setup_realtime(priority=d.rt_priority or None, cpu=None if d.cpu < 0 else d.cpu,
                                                 lock_memory=d.lock_memory, freeze_gc=True)
            self.backend.start_clock()
            L.run(self.kind, self.bi, self.bf, self.lp, self.od, self.rp, self.rs, self.samples, self.cs,
                        self.ss, self.ctl, self.st, self.pend_lp, self.pend_rp, self.ring.data, self.ring.idx,
                        self.hist, self.tbuf)
        except BaseException as exc:  # noqa: BLE001 - every exit must end at 0 V
            self.exc = exc
            log.error("loop thread failed: %r", exc)
        finally:
            self._done.set()

    def request_stop(self, reason=cl.TRIP_STOP):
        """Ask the loop to ramp to 0 V and stop (from any thread or a signal handler)."""
        if self.ctl[rl.C_STOP] == 0:
            self.ctl[rl.C_STOP] = reason

    def wait(self, timeout=None):
        return self._done.wait(timeout)

    def _step(self, what, fn):
        """Run one step of the way out; a failure is logged and named in the summary, never raised."""
        try:
            return fn()
        except BaseException as exc:  # noqa: BLE001 - disk full, memory, a driver error: the rest must still run
            self.stop_errors.append(f"{what}: {type(exc).__name__}: {exc}")
            log.error("stopping: %s failed: %r", what, exc)
            return None

    def finish(self):
        """After the loop: make sure the output is 0 V, flush telemetry, release everything. Returns the summary.

        Exception-safe: whatever fails on the way (disk full, memory, the driver),
        the output ends at 0 V, the summary is built from the loop's counters, the
        socket and the lock are removed; ``stop_errors`` names what failed.
        """
        if self.summary is not None:
            return self.summary
        self._step("sd_notify", lambda: sdnotify.stopping("ramped to 0 V, flushing telemetry"))
        if self.watchdog:
            self._step("watchdog", self.watchdog.stop)
        u_last = float(self.st[rl.T_U_V])
        if (self.ctl[rl.C_STATE] != rl.STATE_STOPPED or u_last != 0.0 or self.exc is not None
                or not self.ctl[rl.C_LAST_WRITE_OK]):
            log.error("loop ended without its ramp (state %s, output %.4g V): writing 0 V on demand",
                      rl.STATE_NAMES.get(int(self.ctl[rl.C_STATE])), u_last)
            try:
                self.backend.write_zero_on_demand()
                u_last = 0.0
            except BaseException as exc:  # noqa: BLE001
                self.zero_error = str(exc)
                log.critical("could not write 0 V: %s", exc)
        if self.writer:
            self._step("telemetry", self.writer.stop)   # never raises for I/O: its status says what failed
        if self.backend:
            self._step("closing the DAQ", self.backend.close)
        summary = self._step("summary", lambda: self._summary(final_output_v=u_last))
        self.summary = summary if summary is not None else self._minimal_summary(u_last)
        if self.server:
            self._step("control socket", self.server.close)   # a stop request in progress gets its reply first
        if self.lock:
            self._step("device lock", self.lock.release)
        log.info("stopped: %s", {k: self.summary.get(k) for k in ("samples", "late", "e_rms_nm", "trip")})
        return self.summary

    def _minimal_summary(self, final_output_v):
        """The summary when building the full one failed: the counters only."""
        c = self.ctl
        return {"state": "stopped", "samples": int(c[rl.C_SAMPLES]), "late": int(c[rl.C_LATE]),
                "missed": int(c[rl.C_MISSED]), "trip": self._step("trip reason", self.trip_reason),
                "e_rms_nm": self._run_e_rms(), "final_output_v": final_output_v, "zero_error": self.zero_error,
                "stop_errors": list(self.stop_errors)}

    def close_on_error(self):
        """Release what ``prepare`` took when start-up fails."""
        for obj in (self.backend,):
            try:
                if obj is not None:
                    obj.write_zero_on_demand()
                    obj.close()
            except Exception:  # noqa: BLE001
                pass
        if self.server:
            self.server.close()
        if self.lock:
            self.lock.release()

    # ---------------------------------------------------------------- reporting
    def trip_reason(self):
        code = int(self.ctl[rl.C_TRIP])
        if code == 0:
            return None
        text = cl.TRIP_NAMES.get(code, f"trip {code}")
        if code == cl.TRIP_DAQ:
            from ..runtime.daqmx import describe_status
            text = describe_status(int(self.ctl[rl.C_TRIP_STATUS]))
        if self.exc is not None:
            text += f" ({self.exc!r})"
        return text

    def _tracking_rows(self, n):
        rows = self.ring.tail(n)
        if len(rows) == 0:
            return rows
        flags = rows[:, tl.F_FLAGS].astype(np.int64)
        return rows[(flags & cl.FLAG_RAMP) == 0]

    def metrics(self):
        """The figures of the last ``daemon.metrics_window_s`` of tracking (ring), or None before any."""
        n = int(self.cfg.daemon.metrics_window_s * self.cfg.daq.sample_rate_hz)
        rows = self._tracking_rows(min(n, self.ring.data.shape[0] - 1))
        if len(rows) == 0:
            return None
        out = tl.window_metrics(rows).as_dict()
        e = rows[:, tl.F_E_NM]
        ok = np.isfinite(e)
        flags = rows[ok, tl.F_FLAGS].astype(np.int64)
        judged = metrics.judge(e[ok], rows[ok, tl.F_U_V], (flags & cl.FLAG_SLEW) != 0, self.cfg.period_s,
                               self._reference_period_s(),
                               disturbed=metrics.after((flags & (cl.FLAG_LATE | cl.FLAG_RESUME)) != 0,
                                                       self.cfg.period_s),
                               span_nm=float(np.ptp(rows[ok, tl.F_YR_NM])) if ok.any() else 0.0)
        out.update({k: judged[k] for k in ("slew_limited_fraction", "u_hf_rms_v", "error_peak_hz", "error_peak_nm",
                                           "oscillation_hz", "oscillation_nm", "limit_cycle")})
        return out

    def _reference_period_s(self):
        try:
            return ref.period_s(self.cfg.reference)
        except (OSError, ValueError):
            return None

    def _run_e_rms(self):
        """e_rms over the run after ``experiment.settle_s``, ramp excluded: from the loop's own sums.

        A run shorter than the settling time has no such samples: then the last
        metrics window's (from the ring), or None before any tracking.
        """
        n = int(self.ctl[rl.C_TRACK_N])
        if n:
            return float(np.sqrt(self.st[rl.T_E2_SUM] / n))
        m = self.metrics()
        return m["e_rms_nm"] if m else None

    def status(self):
        c = self.ctl
        m = self.metrics()
        n = int(c[rl.C_TRACK_N])
        figures = ("e_rms_nm", "e_percent", "slew_limited_fraction", "u_hf_rms_v", "error_peak_hz", "error_peak_nm",
                   "oscillation_hz", "oscillation_nm", "limit_cycle")
        return {
            "state": rl.STATE_NAMES.get(int(c[rl.C_STATE]), "?"), "pid": os.getpid(),
            "backend": self.cfg.daq.backend, "clock": self.cfg.daq.clock, "config": self.config_path,
            "law": self.cfg.controller.law, "sample_rate_hz": self.cfg.daq.sample_rate_hz,
            "samples": int(c[rl.C_SAMPLES]), "late": int(c[rl.C_LATE]), "missed": int(c[rl.C_MISSED]),
            "resumes": int(c[rl.C_RESUMES]), "warnings": int(c[rl.C_WARNINGS]),
            **{k: (m[k] if m else None) for k in figures},
            "window_s": self.cfg.daemon.metrics_window_s,
            "run_e_rms_nm": self._run_e_rms(),
            "run_slew_limited_fraction": float(c[rl.C_SLEW_N]) / n if n else None,
            "run_u_hf_rms_max_v": float(self.st[rl.T_UHF_MAX_V]),
            "output_v": float(self.st[rl.T_U_V]), "y_nm": float(self.st[rl.T_Y_NM]),
            "yr_nm": float(self.st[rl.T_YR_NM]),
            "trip": self.trip_reason(), "telemetry": self.writer.path if self.writer else None,
            "telemetry_overruns": int(self.ring.idx[tl.I_OVERRUNS]),
            "telemetry_writer": self.writer.status() if self.writer else None,
            "latency_us": latency_percentiles(self.hist), "rt_warnings": self.rt_warnings,
            "uptime_s": time.time() - self.started_at if self.started_at else 0.0,
        }

    def _summary(self, final_output_v):
        """The final summary: the status, the run's e_rms from the loop's sums, the last window's figures."""
        s = self.status()
        s.update(state="stopped", final_output_v=final_output_v, e_rms_nm=self._run_e_rms(),
                 slew_limited_fraction=s["run_slew_limited_fraction"], zero_error=self.zero_error,
                 stop_errors=list(self.stop_errors),
                 e_rms_window="t >= experiment.settle_s, ramp excluded (the loop's sums); spectral figures: "
                              "the last daemon.metrics_window_s of tracking",
                 duration_s=int(self.ctl[rl.C_EDGES]) / self.cfg.daq.sample_rate_hz,
                 telemetry_records=self.writer.records_written if self.writer else 0)
        return s

    # ---------------------------------------------------------------- control socket
    def handle(self, req):
        cmd = req["cmd"]
        if cmd == "status":
            return self.status()
        if cmd == "set":
            return self.set_values(req.get("values"))
        if cmd == "stop":
            self.request_stop()
            return Deferred(self._stopped)      # waits on the server's wait thread: status still answers
        if cmd == "record":
            # the reader follows rotation from the current file on (telemetry.TelemetryReader)
            return {"telemetry": self.writer.path if self.writer else None, "sample": int(self.ctl[rl.C_SAMPLES]),
                    "records_written": self.writer.records_written if self.writer else 0,
                    "sample_rate_hz": self.cfg.daq.sample_rate_hz,
                    "telemetry_writer": self.writer.status() if self.writer else None}
        raise RequestError(f"unknown command {cmd!r}: allowed status, set, stop, record")

    def _stopped(self):
        """The reply of ``stop``: the summary, once the loop has ramped to 0 V and the main thread wrote it."""
        if not self._done.wait(30.0):
            raise RequestError("the loop did not stop within 30 s")
        for _ in range(3000):
            if self.summary is not None:
                break
            time.sleep(0.01)
        return dict(self.summary or self.status())

    def set_values(self, values):
        """Validate ``{key: value}`` and hand the new parameters to the loop (bumpless)."""
        if not isinstance(values, dict) or not values:
            raise RequestError("set needs values: {\"key\": value, ...}")
        for key in values:
            if key not in SETTABLE:
                raise RequestError(f"{key}: cannot be set while running; allowed: {', '.join(sorted(SETTABLE))}")
        if values.get("controller.law") == "open_loop":
            raise RequestError("controller.law: 'open_loop' is not allowed while running: piezo-rt identify runs it")
        if "reference.freqs_hz" in values and isinstance(values["reference.freqs_hz"], (list, tuple)):
            if len(values["reference.freqs_hz"]) != len(self.cfg.reference.freqs_hz):
                raise RequestError(f"reference.freqs_hz: {values['reference.freqs_hz']} is not allowed: must keep "
                                   f"{len(self.cfg.reference.freqs_hz)} frequencies")
        if "reference.freqs_hz" in values and not isinstance(values["reference.freqs_hz"], (list, tuple)):
            if len(self.cfg.reference.freqs_hz) != 1:
                raise RequestError("reference.freqs_hz: give a list for a multi-sine")
        try:
            new = C.replace(self.cfg, **values)
        except C.ConfigError as exc:
            raise RequestError(str(exc)) from None
        for key, direction in SAFETY_STRICTER.items():
            if key in values:
                sec, name = key.split(".")
                start, now = getattr(self.cfg_started.safety, name), getattr(new.safety, name)
                if direction * (now - start) > 0:
                    bound = "<=" if direction > 0 else ">="
                    raise RequestError(f"{key}: {now!r} is not allowed: safety limits may only get stricter at run "
                                       f"time: must be {bound} {start!r}, the value the daemon started with")
        if self.ctl[rl.C_STATE] != rl.STATE_RUNNING:
            raise RequestError(f"not running ({rl.STATE_NAMES.get(int(self.ctl[rl.C_STATE]))})")
        with self._stop_lock:
            seq = int(self.ctl[rl.C_PARAM_SEQ])
            self.pend_lp[:] = ctl.loop_params(new)
            rp, _, _ = ref.arrays(new.reference, new.period_s)
            self.pend_rp[:] = rp
            self.ctl[rl.C_PARAM_SEQ] = seq + 1       # publish after the buffers are written
            deadline = time.monotonic() + 5.0
            while self.ctl[rl.C_PARAM_APPLIED] != seq + 1:
                if time.monotonic() > deadline or self._done.is_set():
                    raise RequestError("the loop did not pick up the parameters")
                time.sleep(0.0005)
        self.cfg = new
        return {"applied": values, "sample": int(self.ctl[rl.C_SAMPLES])}


def _notify_status(st):
    e = st["e_rms_nm"]
    sdnotify.status(f"{st['state']}: {st['samples']} samples, {st['late']} late"
                    + (f", e_rms {e:.2f} nm" if e is not None else ""))


def run_foreground(cfg, config_path=None, duration_s=None):
    """``piezo-rt run``: run until the duration ends, a stop request, a trip or SIGTERM/SIGINT.

    Returns
    -------
    summary : dict
    exit_code : int
        0 (stopped: end of the duration, ``stop``, a signal), 3 (a DAQ or driver error, or 0 V could not be
        written), 4 (a safety trip). A failure on the way out that still ended at 0 V (a full disk) does not
        change the code; the summary's ``stop_errors`` names it.
    """
    d = Daemon(cfg, config_path)

    def on_signal(signum, frame):
        log.info("%s: ramping to 0 V", signal.Signals(signum).name)
        d.request_stop(cl.TRIP_SIGNAL)

    # before anything is touched: a signal during the start-up stops the loop at its first sample
    old = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}
    old[signal.SIGPIPE] = signal.signal(signal.SIGPIPE, signal.SIG_IGN)
    try:
        d.prepare()
    except BaseException:
        d.close_on_error()
        for s, h in old.items():
            signal.signal(s, h)
        raise

    try:
        d.start(duration_s)
        n = 0
        while not d.wait(0.2):
            n += 1
            if n % 10 == 0:            # systemd STATUS= every 2 s; a failure here must not end the run
                d._step("STATUS=", lambda: _notify_status(d.status()))
    except BaseException:
        d.request_stop(cl.TRIP_EXCEPTION)
        d.wait(5.0)
        raise
    finally:
        summary = d.finish()
        for s, h in old.items():
            signal.signal(s, h)
    trip = int(d.ctl[rl.C_TRIP])
    if trip == cl.TRIP_DAQ or d.exc is not None or d.zero_error:
        code = EXIT_DAQ
    elif trip in cl.TRIPS_NORMAL:
        code = EXIT_OK
    else:
        code = EXIT_TRIP
    return summary, code
