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
from pathlib import Path

import numpy as np

from .. import config as C
from .. import paths
from ..control import controller as ctl
from ..control import layout as cl
from ..control import observer as obs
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
    "controller.pi.kp_v_per_nm": "loop", "controller.pi.ki_v_per_nm_s": "loop", "controller.law": "loop",
    "safety.slew_v_per_s": "loop",
}


def latency_percentiles(hist):
    """p50, p99, p99.9 and max (µs) of a 1 µs-bin histogram (last bin = overflow)."""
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

    # ---------------------------------------------------------------- setup
    def prepare(self):
        """Everything before the first sample: limits, design, lock, backend, JIT warm-up."""
        cfg = self.cfg
        self.design = ctl.design_observer(cfg)           # raises on an unusable design, before any I/O
        for w in self.design.warnings:
            log.warning("observer: %s", w)
        self.od = obs.pack(self.design, ctl.surface_lambdas(cfg))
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
            self.writer = tl.TelemetryWriter(self.ring, self.telemetry_path,
                                             flush_interval_s=cfg.daemon.flush_interval_s,
                                             sample_rate_hz=cfg.daq.sample_rate_hz,
                                             metadata={"config": C.to_dict(cfg), "config_path": self.config_path})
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

    def finish(self):
        """After the loop: make sure the output is 0 V, flush telemetry, release everything. Returns the summary."""
        if self.summary is not None:
            return self.summary
        sdnotify.stopping("ramped to 0 V, flushing telemetry")
        if self.watchdog:
            self.watchdog.stop()
        u_last = float(self.st[rl.T_U_V])
        if (self.ctl[rl.C_STATE] != rl.STATE_STOPPED or u_last != 0.0 or self.exc is not None
                or not self.ctl[rl.C_LAST_WRITE_OK]):
            log.error("loop ended without its ramp (state %s, output %.4g V): writing 0 V on demand",
                      rl.STATE_NAMES.get(int(self.ctl[rl.C_STATE])), u_last)
            try:
                self.backend.write_zero_on_demand()
                u_last = 0.0
            except Exception as exc:  # noqa: BLE001
                self.zero_error = str(exc)
                log.critical("could not write 0 V: %s", exc)
        if self.writer:
            self.writer.stop()
        try:
            self.backend.close()
        except Exception as exc:  # noqa: BLE001
            log.error("closing the DAQ: %s", exc)
        self.summary = self._summary(final_output_v=u_last)
        if self.server:
            self.server.close()   # lets a stop request in progress send its reply (the summary) first
        if self.lock:
            self.lock.release()
        log.info("stopped: %s", {k: self.summary[k] for k in ("samples", "late", "e_rms_nm", "trip")})
        return self.summary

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
        n = int(self.cfg.daemon.metrics_window_s * self.cfg.daq.sample_rate_hz)
        rows = self._tracking_rows(min(n, self.ring.data.shape[0]))
        if len(rows) == 0:
            return None
        return tl.window_metrics(rows).as_dict()

    def _e_rms_run(self):
        """e_rms over the run after ``experiment.settle_s``, excluding the ramp (from the telemetry file)."""
        data = None
        if self.telemetry_path and os.path.exists(self.telemetry_path):
            data = tl.read(self.telemetry_path)
            e, t, flags = data["e_nm"], data["t_s"], data["flags"].astype(np.int64)
        else:
            rows = self.ring.tail(self.ring.data.shape[0])
            e, t, flags = rows[:, tl.F_E_NM], rows[:, tl.F_T_S], rows[:, tl.F_FLAGS].astype(np.int64)
        m = ((flags & cl.FLAG_RAMP) == 0) & (t >= self.cfg.experiment.settle_s) & np.isfinite(e)
        if not np.any(m):
            m = ((flags & cl.FLAG_RAMP) == 0) & np.isfinite(e)
        return float(np.sqrt(np.mean(e[m] ** 2))) if np.any(m) else None

    def status(self):
        c = self.ctl
        m = self.metrics()
        return {
            "state": rl.STATE_NAMES.get(int(c[rl.C_STATE]), "?"), "pid": os.getpid(),
            "backend": self.cfg.daq.backend, "clock": self.cfg.daq.clock, "config": self.config_path,
            "sample_rate_hz": self.cfg.daq.sample_rate_hz,
            "samples": int(c[rl.C_SAMPLES]), "late": int(c[rl.C_LATE]), "missed": int(c[rl.C_MISSED]),
            "warnings": int(c[rl.C_WARNINGS]),
            "e_rms_nm": m["e_rms_nm"] if m else None, "e_percent": m["e_percent"] if m else None,
            "window_s": self.cfg.daemon.metrics_window_s,
            "output_v": float(self.st[rl.T_U_V]), "y_nm": float(self.st[rl.T_Y_NM]),
            "yr_nm": float(self.st[rl.T_YR_NM]),
            "trip": self.trip_reason(), "telemetry": self.telemetry_path,
            "telemetry_overruns": int(self.ring.idx[tl.I_OVERRUNS]),
            "latency_us": latency_percentiles(self.hist), "rt_warnings": self.rt_warnings,
            "uptime_s": time.time() - self.started_at if self.started_at else 0.0,
        }

    def _summary(self, final_output_v):
        s = self.status()
        s.update(state="stopped", final_output_v=final_output_v, e_rms_nm=self._e_rms_run(),
                 zero_error=self.zero_error,
                 e_rms_window="t >= experiment.settle_s, ramp excluded",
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
            return {"telemetry": self.telemetry_path, "sample": int(self.ctl[rl.C_SAMPLES]),
                    "records_written": self.writer.records_written if self.writer else 0,
                    "sample_rate_hz": self.cfg.daq.sample_rate_hz}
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


def run_foreground(cfg, config_path=None, duration_s=None):
    """``piezo-rt run``: run until the duration ends, a stop request, a trip or SIGTERM/SIGINT.

    Returns
    -------
    summary : dict
    exit_code : int
        0, 3 (DAQ/driver error) or 4 (safety trip).
    """
    d = Daemon(cfg, config_path)
    try:
        d.prepare()
    except Exception:
        d.close_on_error()
        raise

    def on_signal(signum, frame):
        log.info("%s: ramping to 0 V", signal.Signals(signum).name)
        d.request_stop(cl.TRIP_SIGNAL)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        d.start(duration_s)
        n = 0
        while not d.wait(0.2):
            n += 1
            if n % 10 == 0:            # systemd STATUS= every 2 s
                st = d.status()
                e = st["e_rms_nm"]
                sdnotify.status(f"{st['state']}: {st['samples']} samples, {st['late']} late, "
                                f"e_rms {e:.2f} nm" if e is not None else f"{st['state']}: {st['samples']} samples")
    except BaseException:
        d.request_stop(cl.TRIP_EXCEPTION)
        d.wait(5.0)
        raise
    finally:
        summary = d.finish()
        for s, h in old.items():
            signal.signal(s, h)
    trip = int(d.ctl[rl.C_TRIP])
    if trip == cl.TRIP_DAQ or d.exc is not None:
        code = EXIT_DAQ
    elif trip in cl.TRIPS_NORMAL:
        code = EXIT_OK
    else:
        code = EXIT_TRIP
    return summary, code
