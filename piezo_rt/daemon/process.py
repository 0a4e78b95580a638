"""The daemon process: the hard-loop thread and the Python threads around it.

Threads (LinuxCNC-HAL style: explicit threads, signals between them through
preallocated arrays):

``loop``
    real-time setup (SCHED_FIFO, affinity, mlockall, gc.freeze), then the
    compiled :func:`piezo_rt.runtime.loop.hard_loop`, which holds no GIL.
``telemetry``
    drains the ring into the telemetry file (:mod:`piezo_rt.runtime.writer`).
``telemetry-stream``
    reads the ring with a cursor per subscriber and queues their blocks (:mod:`piezo_rt.daemon.stream`);
    it never writes the ring nor touches the loop.
``control-io``, ``control-handler``, ``control-wait``
    the Unix-socket server (:mod:`piezo_rt.daemon.server`): status, set, stop, record, stream, trajectory
    (one selector thread, one thread calling :meth:`Daemon.handle`, one for the wait of ``stop``).
``watchdog``
    feeds systemd's watchdog while the loop's heartbeat advances.
main
    signals (SIGTERM/SIGINT request the ramp to 0 V), sd_notify, the summary.
"""

from __future__ import annotations

import base64
import binascii
import gc
import logging
import math
import os
import secrets
import signal
import stat
import threading
import time

import numpy as np

from .. import config as C
from .. import paths
from ..control import controller as ctl
from ..control import layout as cl
from ..control import motion
from ..control import reference as ref
from ..control import safety
from ..errors import EXIT_DAQ, EXIT_OK, EXIT_TRIP, RequestError
from ..runtime import layout as rl
from ..runtime import learning_design
from ..runtime import loop as L
from ..runtime.recfile import MIB
from ..runtime.ring import Ring
from ..runtime.writer import TelemetryWriter, write_capture
from . import latch as lt
from ..runtime import loopcheck
from . import sched, sdnotify
from .lock import device_lock
from .peer import resolve_groups, resolve_users
from .server import ControlServer, Deferred, Subscribe, check_socket_path
from .stream import StreamHub

log = logging.getLogger("piezo_rt.daemon")

#: keys ``piezo-rt set`` may change while running (all applied bumplessly)
SETTABLE = {
    "reference.freqs_hz": "reference", "reference.amplitude_nm": "reference", "reference.offset_nm": "reference",
    "reference.slew_nm_s": "reference", "reference.kind": "reference", "reference.file": "reference",
    "reference.file_rate_hz": "reference", "reference.raster_shape": "reference", "reference.raster_lines": "reference",
    "reference.raster_usable": "reference", "motion.on_target_nm": "reference", "motion.settle_s": "reference",
    "controller.rho1": "loop", "controller.rho2": "loop", "controller.eps": "loop",
    "controller.ki_v_per_nm_s": "loop", "controller.feedforward.enabled": "loop",
    "controller.pi.kp_v_per_nm": "loop", "controller.pi.ki_v_per_nm_s": "loop", "controller.law": "loop",
}
#: safety limits ``set`` may change, and which way is stricter: +1 a smaller value, -1 a larger one.
#: A value is refused when it is looser than the limit in force: once tightened, a limit is loosened only by
#: restarting with a config (whose limits are checked before any hardware is touched).
SAFETY_STRICTER = {
    "safety.u_max_v": +1, "safety.u_min_v": -1, "safety.slew_v_per_s": +1, "safety.sensor_max_v": +1,
    "safety.sensor_min_v": -1, "safety.max_late_in_row": +1, "safety.max_late_per_s": +1,
    "safety.max_error_nm": +1, "safety.max_error_s": +1, "safety.max_u_hf_rms_v": +1, "safety.max_e_hf_rms_nm": +1,
}
SETTABLE.update({k: "loop" for k in SAFETY_STRICTER})
#: samples per ``trajectory`` data request (base64 of float64: about 53 kB, under the 64 KiB line limit)
TRAJECTORY_CHUNK = 5000
#: the reference.file of a trajectory sent by a client (Client.load_trajectory)
UPLOADED = "<uploaded>"
#: signals that would end the process and can be caught: each ramps to 0 V, flushes and prints the summary
STOP_SIGNALS = tuple(getattr(signal, n) for n in (
    "SIGHUP", "SIGINT", "SIGQUIT", "SIGABRT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGTERM", "SIGVTALRM", "SIGPROF",
    "SIGXCPU", "SIGXFSZ", "SIGIO", "SIGPWR", "SIGSTKFLT", "SIGTRAP", "SIGSYS") if hasattr(signal, n))


from .report import Report
from .startup import StartupClock, startup_point


class Daemon(Report):
    """One stage under control: backend, hard loop, telemetry, control socket.

    Parameters
    ----------
    cfg : Config
    config_path : str, optional
        Reported in ``status``.
    startup_marks : sequence of (phase, wall_s, cpu_s), optional
        Phases of the start between the import and the config (:func:`startup_point`), e.g. ``go``.
    """

    def __init__(self, cfg, config_path=None, startup_marks=()):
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
        self.hub = None
        self.trip_capture = None        # the file of the trip capture (daemon.trip_capture_s)
        self.trajectory = None          # the sampled trajectory playing (kind file), reported in status
        self._upload = None             # the trajectory being uploaded (into the bank not playing)
        self._ref_gen = 0               # the reference's generation (rp RP_GENERATION): a new one restarts it
        self._left_for_file = {}        # the amplitude and offset a trajectory replaced: leaving it restores them
        self._scan_k = 0                # the sample the raster playing started at (status: its lines' figures)
        self._learning_off = None       # why the learning is off for the reference playing (set at run time)
        self._learning_blocks = 0       # learning blocks designed for references set at run time, taken by the loop
        self._learning_period_s = None  # the period the running learning was designed for (None: the config's)
        # run_foreground marks "config" when it begins; ``piezo-rt start``'s daemon marks "go" before it
        self.startup = StartupClock([("import", *_IMPORTED), *startup_marks])

    # ---------------------------------------------------------------- setup
    def prepare(self):
        """Everything before the first sample: limits, design, lock, backend, JIT warm-up."""
        cfg = self.cfg
        self.design = ctl.design_observer(cfg)           # raises on an unusable design, before any I/O
        for w in self.design.warnings:
            log.warning("observer: %s", w)
        self.od = learning_design.design_vector(cfg, self.design)     # with controller.learning's block
        self._socket_access()                            # unknown users/groups fail here, before any I/O
        self.lp = ctl.loop_params(cfg)
        # two banks of daemon.max_trajectory_samples: one plays, the next trajectory is written into the other
        self.bank_len = cfg.daemon.max_trajectory_samples
        self.samples = np.zeros(2 * self.bank_len)
        n = 0
        if cfg.reference.kind == "file":
            n = self._load_start_file(cfg)
        else:
            ref.check_reach(cfg)                         # a ConfigError before any hardware is touched
        self.rp = ref.params(cfg.reference, cfg.period_s, samples_start=0, samples_n=n, generation=0, motion=cfg.motion)
        self.startup.mark("design")
        self.rs = ref.make_state(self.rp)
        self.cs = ctl.new_state()
        self.ss = safety.new_state(self.lp)
        self.pend_lp = self.lp.copy()
        self.pend_rp = self.rp.copy()
        self.ctl, self.st, self.hist, self.tbuf = L.new_control()
        cap = max(1024, int(cfg.daemon.ring_seconds * cfg.daq.sample_rate_hz))
        self.ring = Ring(cap)
        self.hub = StreamHub(self.ring, cfg.daq.sample_rate_hz, cfg.daemon.stream_block_s,
                             cfg.daemon.stream_queue_blocks)
        self.ctl[rl.C_TELEMETRY] = 1 if cfg.daemon.telemetry else 0
        self.ctl[rl.C_SETTLE_EDGES] = int(round(cfg.experiment.settle_s * cfg.daq.sample_rate_hz))
        # a virtual clock has no deadline to miss: it waits for the telemetry writer instead of dropping
        self.ctl[rl.C_BACKPRESSURE] = 1 if (cfg.daq.backend == "sim" and cfg.daq.clock == "virtual") else 0
        self.lock = device_lock(cfg.daq)                 # machine-wide, by the device's identity (serial number)
        self.lock.acquire()
        lt.refuse_if_latched(self.lock.device, self.config_path)   # under the lock: a tripping daemon latched first
        self._record_start()
        self.startup.mark("buffers")
        self._warm_up()
        self.startup.mark("kernel_load")
        self.backend = L.make_backend(cfg)
        self.kind, self.bi, self.bf = self.backend.open()
        if cfg.daemon.telemetry:
            tdir = paths.secure_dir(paths.telemetry_dir(cfg.daemon))
            stamp = time.strftime("%Y%m%dT%H%M%S")
            self.telemetry_path = str(tdir / f"{stamp}-{os.getpid()}.npy")
            d = cfg.daemon
            # raises UsageError (one line) on an unwritable directory; on a full one it starts stopped (status)
            self.writer = TelemetryWriter(self.ring, self.telemetry_path,
                                          flush_interval_s=d.flush_interval_s,
                                          sample_rate_hz=cfg.daq.sample_rate_hz,
                                          metadata={"config": C.to_dict(cfg), "config_path": self.config_path},
                                          file_bytes=int(d.telemetry_file_mb * MIB),
                                          max_total_bytes=int(d.telemetry_max_total_mb * MIB),
                                          min_free_bytes=int(d.telemetry_min_free_mb * MIB))
        d = cfg.daemon
        self.server = ControlServer(str(self.socket_path), self.handle, allowed_uids=self.allowed_uids,
                                    allowed_gids=self.allowed_gids, group=self.socket_group,
                                    max_clients=d.max_clients, max_streams=d.max_streams, idle_timeout_s=d.client_idle_timeout_s,
                                    request_timeout_s=d.request_timeout_s, max_requests_per_s=d.max_requests_per_s)
        self.startup.mark("backend")

    def _load_start_file(self, cfg):
        """The config's ``reference.file`` into bank 0, checked as a trajectory set at run time; its length."""
        r = cfg.reference
        smp = ref.read_samples(r.file)
        if not 1 <= len(smp) <= self.bank_len:
            raise C.ConfigError(f"reference.file: {len(smp)} samples is not allowed: must be 1 to "
                                f"daemon.max_trajectory_samples ({self.bank_len})")
        try:
            info = self._check_trajectory(cfg, smp)
        except RequestError as exc:
            raise C.ConfigError(str(exc)) from None
        self.samples[:len(smp)] = smp
        self.trajectory = dict(info, source=r.file, bank=0, loaded_k=0)
        return len(smp)

    def _socket_access(self):
        """Resolve ``daemon.allowed_users``/``allowed_groups``; create the socket's directory (of its group)."""
        d = self.cfg.daemon
        self.allowed_uids = tuple(int(u) for u in d.allowed_uids) + resolve_users(d.allowed_users)
        self.allowed_gids = resolve_groups(d.allowed_groups) + tuple(int(g) for g in d.allowed_gids)
        self.socket_group = self.allowed_gids[0] if self.allowed_gids else None
        self.socket_path = paths.socket_path(d)
        parent = check_socket_path(self.socket_path, self.socket_group)     # a ConfigError before any I/O
        st = os.stat(parent)
        if self.socket_group is not None and st.st_gid != self.socket_group and not st.st_mode & stat.S_IXOTH:
            log.warning("members of group %d cannot reach the control socket: its directory %s is group %d, "
                        "mode %04o", self.socket_group, parent, st.st_gid, stat.S_IMODE(st.st_mode))

    def _record_start(self):
        """The ``daq:`` section in the state dir, before the device is touched (``piezo-rt-zero`` reads it)."""
        if self.config_path:
            rec = {"device": self.lock.device, "pid": os.getpid(), "daq": C.to_dict(self.cfg)["daq"],
                   "safety": {"ramp_down_s": self.cfg.safety.ramp_down_s}}
            self._step("the daemon's record", lambda: lt.write_daemon_record(self.config_path, rec))

    def _warm_up(self):
        """Compile (or load from cache) the loop by running it on a throw-away simulated stage."""
        if sched.jit_cache_cold():
            log.warning("compiling the control loop: the first start of this build of piezo_rt takes a minute or "
                        "more (later starts load it from the cache)")
        L.SimulatedRun(C.replace(self.cfg, **{"daq.clock": "virtual"}), 8, od=self.od)()

    # ---------------------------------------------------------------- run
    def start(self, duration_s=None):
        """Start telemetry, the control socket and the loop thread."""
        if duration_s:
            self.ctl[rl.C_MAX_SAMPLES] = int(round(duration_s * self.cfg.daq.sample_rate_hz))
        if self.writer:
            self.writer.start()
        self.hub.start()
        self.server.start()
        self.started_at = time.time()
        self.thread = threading.Thread(target=self._loop_thread, name="piezo-rt-loop", daemon=True)
        self.thread.start()
        while self.ctl[rl.C_STATE] == rl.STATE_INIT and self.thread.is_alive():
            time.sleep(0.001)
        self.startup.mark("ready")
        self.watchdog = sdnotify.Watchdog(lambda: int(self.ctl[rl.C_HEARTBEAT]))
        sdnotify.ready(f"tracking on {self.cfg.daq.backend} backend")
        self.watchdog.start()
        up = self.startup.report()
        log.info("ready: %s backend, %g Hz, socket %s, telemetry %s (%s s after the process started, %.2f s CPU)",
                 self.cfg.daq.backend, self.cfg.daq.sample_rate_hz, paths.socket_path(self.cfg.daemon),
                 self.telemetry_path, up["total_wall_s"], up["total_cpu_s"])

    def status(self):
        """:meth:`Report.status` with where the start went (``startup``: :class:`StartupClock`)."""
        return {**super().status(), "startup": self.startup.report()}

    def state_status(self):
        """:meth:`Report.state_status` with ``startup``."""
        return {**super().state_status(), "startup": self.startup.report()}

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
        self._step("trip capture", self._write_trip_capture)
        if self.writer:
            self._step("telemetry", self.writer.stop)   # never raises for I/O: its status says what failed
        if self.hub:
            self._step("telemetry stream", self.hub.stop)   # the last blocks and the end of every stream
        if self.backend:
            self._step("closing the DAQ", self.backend.close)
        summary = self._step("summary", lambda: self._summary(final_output_v=u_last))
        self.summary = summary if summary is not None else self._minimal_summary(u_last)
        if self.server:
            self._step("control socket", self.server.close)   # a stop request in progress gets its reply first
        if self.lock and self.lock.locked:
            self._step("trip latch", self._record_exit)      # before the lock goes: the next daemon sees it
            self._step("device lock", self.lock.release)
        log.info("stopped: %s", {k: self.summary.get(k) for k in ("samples", "late", "e_rms_nm", "trip")})
        return self.summary

    def _minimal_summary(self, final_output_v):
        """The summary when building the full one failed: the counters only."""
        c = self.ctl
        return {"state": "stopped", "samples": int(c[rl.C_SAMPLES]), "late": int(c[rl.C_LATE]),
                "missed": int(c[rl.C_MISSED]), "trip": self._step("trip reason", self.trip_reason),
                "trip_capture": self.trip_capture,
                "e_rms_nm": self._run_e_rms(), "final_output_v": final_output_v, "zero_error": self.zero_error,
                "stop_errors": list(self.stop_errors)}

    def exit_code(self):
        """The exit status of the run: 0 stopped, 3 a DAQ error (or 0 V not written), 4 a safety trip."""
        trip = int(self.ctl[rl.C_TRIP])
        if trip == cl.TRIP_DAQ or self.exc is not None or self.zero_error:
            return EXIT_DAQ
        return EXIT_OK if trip in cl.TRIPS_NORMAL else EXIT_TRIP

    def _record_exit(self):
        """How the run ended, beside the device lock; a trip (exit 4) is latched there (:mod:`.latch`)."""
        s, code = self.summary, self.exit_code()
        row = self._step("the values at the trip", lambda: self._tracking_rows(1))
        values = {} if row is None or not len(row) else {
            "y_nm": float(row[-1, rl.F_Y_NM]), "yr_nm": float(row[-1, rl.F_YR_NM]),
            "e_nm": float(row[-1, rl.F_E_NM]), "u_v": float(row[-1, rl.F_U_V])}
        rec = {"device": self.lock.device, "exit_code": code, "trip": s.get("trip"),
               "trip_k": int(self.ctl[rl.C_RAMP_START]) if code == EXIT_TRIP else None, "values": values,
               "trip_capture": self.trip_capture, "telemetry": self.telemetry_path, "time": lt.now(),
               "ended_unix": time.time(), "started_unix": self.started_at, "pid": os.getpid(), "uid": os.geteuid(),
               "config": self.config_path, "socket": str(getattr(self, "socket_path", "")),
               "samples": s.get("samples"), "late": s.get("late"), "missed": s.get("missed"),
               "missed_warning": s.get("missed_warning")}
        if code == EXIT_TRIP:
            rec["latch"] = lt.write_latch(self.lock.device, rec)
        lt.write_exit(self.lock.device, rec)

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
        text = cl.trip_message(code, self.cfg)
        if code == cl.TRIP_DAQ:
            from ..runtime.daqmx import describe_status
            text = describe_status(int(self.ctl[rl.C_TRIP_STATUS]))
        if self.exc is not None:
            text += f" ({self.exc!r})"
        return text

    def handle(self, req):
        cmd = req["cmd"]
        if cmd == "status":
            return self._status_of(req.get("only"))
        if cmd == "set":
            return self.set_values(req.get("values"), trajectory=req.get("trajectory"))
        if cmd == "trajectory":
            return self.trajectory_upload(req)
        if cmd == "learning":
            return self.learning_table(req.get("load"))
        if cmd in ("move", "stop_motion", "scan"):
            return getattr(self, cmd)(req)
        if cmd == "stream":
            return self.subscribe(req)
        if cmd == "stop":
            self.request_stop()
            return Deferred(self._stopped)      # waits on the server's wait thread: status still answers
        if cmd == "record":
            # the reader follows rotation from the current file on (reader.TelemetryReader)
            return {"telemetry": self.writer.path if self.writer else None, "sample": int(self.ctl[rl.C_SAMPLES]),
                    "records_written": self.writer.records_written if self.writer else 0,
                    "sample_rate_hz": self.cfg.daq.sample_rate_hz,
                    "telemetry_writer": self.writer.status() if self.writer else None}
        raise RequestError(f"unknown command {cmd!r}: allowed status, set, stop, record, stream, trajectory, "
                           "learning, move, stop_motion, scan")

    def _stopped(self):
        """The reply of ``stop``: the summary, once the loop has ramped to 0 V and the main thread wrote it."""
        if not self._done.wait(30.0):
            raise RequestError("the loop did not stop within 30 s")
        for _ in range(3000):
            if self.summary is not None:
                break
            time.sleep(0.01)
        return dict(self.summary or self.status())

    # ---------------------------------------------------------------- motion (docs/motion.md)
    def _on_target(self):
        """On target: the reference holds and |e| <= motion.on_target_nm for motion.settle_s (the loop's timer;
        the rule is the trigger's, :func:`piezo_rt.control.reference.on_target`)."""
        return ref.on_target(self.rp, self.rs)

    def _setpoint_nm(self):
        """Where the reference is going: a move's target, a finished raster's rest, else y_r now."""
        if self.cfg.reference.kind == "move":
            return float(self.rp[ref.RP_OFFSET_NM])
        return float(self.st[rl.T_YR_NM])

    def _motion_status(self, raster=True):
        out = {"setpoint_nm": self._setpoint_nm(), "readback_nm": float(self.st[rl.T_Y_NM]),
               "on_target": self._on_target(), "moving": not ref.holds(self.rp, self.rs),
               "on_target_s": float(self.rs[ref.RS_ONT_S]), "stroke_nm": list(ref.stroke_nm(self.cfg))}
        if raster:
            out["raster"] = self._raster_status() if self.cfg.reference.kind == "raster" else None
        return out

    def _status_of(self, only):
        """``status``: everything, or ``only`` its ``motion`` or ``state`` fields (cheap to poll)."""
        if only is None:
            return self.status()
        if only == "motion":
            return self.motion_status()
        if only == "state":
            return self.state_status()
        raise RequestError(f"status: only {only!r} is not allowed: must be 'motion' or 'state' (or absent: "
                           "every field)", key="only", allowed="motion, state")

    def motion_status(self):
        """``status`` with ``only: motion``: the state, the trip and the motion fields, none of the figures over
        the ring (cheap to poll: what a move's wait asks)."""
        return {"state": rl.STATE_NAMES.get(int(self.ctl[rl.C_STATE]), "?"), "trip": self.trip_reason(),
                **self._motion_status(raster=False)}

    def _raster_status(self):
        """The scan's error in its lines' usable part (FLAG_LINE) since it started, from the ring."""
        rows = self.ring.tail(self.ring.capacity - 1)
        rows = rows[rows[:, rl.F_K] >= self._scan_k]
        return {**motion.line_figures(rows[:, rl.F_E_NM], rows[:, rl.F_FLAGS], self.cfg.reference.amplitude_nm),
                "since_sample": int(self._scan_k)}

    def _number(self, req, key, lo=-math.inf, hi=math.inf, integer=False):
        v = req.get(key)
        ok = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok or not (math.isfinite(v) and lo <= v <= hi):
            raise RequestError(f"{req['cmd']}: {key} {v!r} is not allowed: must be a finite "
                               f"{'integer' if integer else 'number'} in [{lo:g}, {hi:g}]", key=key,
                               allowed=f"in [{lo:g}, {hi:g}]")
        return v

    def move(self, req):
        """``move``: ``{"target_nm": X, "relative": bool}``: a bounded move there, then a hold (kind move); to the
        target it holds, on target for ``motion.settle_s``, it changes nothing (``already_on_target``)."""
        target = float(self._number(req, "target_nm"))
        target += self._setpoint_nm() if req.get("relative") else 0.0
        self._check_within_stroke(self.cfg, target, target, "target_nm")
        if self.cfg.reference.kind == "move" and self.rp[ref.RP_OFFSET_NM] == target and self._on_target():
            return {"target_nm": target, "already_on_target": True, "on_target": True,
                    "sample": int(self.ctl[rl.C_SAMPLES])}
        out = self.set_values({"reference.kind": "move", "reference.offset_nm": target})
        return {"target_nm": target, "already_on_target": False, "on_target": False, "sample": out["sample"]}

    def stop_motion(self, req):
        """``stop_motion``: hold where the reference can stop (braking at motion.max_accel_nm_s2), within the stroke."""
        x, v = ref.position_speed(self.rp, self.rs, float(self.st[rl.T_YR_NM]))
        lo, hi = ref.stroke_nm(self.cfg)
        target = min(max(x + v * abs(v) / (2.0 * self.cfg.motion.max_accel_nm_s2), lo), hi)
        out = self.set_values({"reference.kind": "move", "reference.offset_nm": target})
        return {"target_nm": target, "sample": out["sample"]}

    def scan(self, req):
        """``scan``: ``{"amplitude_nm", "line_rate_hz", "lines", "shape", "offset_nm", "usable"}``: a raster from
        its run-in on (kind raster, restarted through a transition); unnamed ones keep the config's values."""
        r = self.cfg.reference
        values = {"reference.kind": "raster",
                  "reference.amplitude_nm": float(self._number(req, "amplitude_nm")) if "amplitude_nm" in req
                  else r.amplitude_nm,
                  "reference.freqs_hz": [float(self._number(req, "line_rate_hz", 0.0))] if "line_rate_hz" in req
                  else list(r.freqs_hz)[:1]}
        for name, key, lo, hi, integer in (("offset_nm", "offset_nm", -math.inf, math.inf, False),
                                           ("lines", "raster_lines", 0, 10 ** 9, True),
                                           ("usable", "raster_usable", 0.0, 1.0, False)):
            if name in req:
                values["reference." + key] = self._number(req, name, lo, hi, integer)
        if "shape" in req:
            values["reference.raster_shape"] = req["shape"]
        out = self.set_values(values, restart=True)
        return {**out, "start_sample": self._scan_k, "duration_s": ref.raster_figures(self.cfg.reference)["duration_s"]}

    # ---------------------------------------------------------------- streams
    def subscribe(self, req):
        """``stream``: the connection becomes a subscription to telemetry blocks (docs/stream.md)."""
        if not self.cfg.daemon.telemetry or self.ctl[rl.C_TELEMETRY] == 0:
            raise RequestError("stream: the daemon records no telemetry (daemon.telemetry: false): the ring it "
                               "streams from is empty")
        if self.ctl[rl.C_STATE] == rl.STATE_STOPPED or self._done.is_set():
            raise RequestError("stream: the daemon is stopping")
        sub, reply = self.hub.subscribe(req.get("channels"), req.get("decimate", 1), req.get("backlog_s", 0.0),
                                        req.get("queue_blocks"))
        return Subscribe(reply, sub)

    # ---------------------------------------------------------------- trajectories
    def _active_window(self):
        return int(self.rp[ref.RP_SAMPLES_START]), int(self.rp[ref.RP_SAMPLES_N])

    def trajectory_upload(self, req):
        """``trajectory``: samples for the bank not playing, in chunks; ``set`` with ``trajectory`` switches to it.

        ``{"op": "begin", "samples": N}`` → ``{"upload": ID, "chunk_samples": C}``;
        ``{"op": "data", "upload": ID, "offset": I, "data": BASE64}`` (little-endian float64, in order);
        ``{"op": "abort", "upload": ID}``. One upload at a time: a new one replaces the last.
        """
        op = req.get("op")
        if op == "begin":
            n = req.get("samples")
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= self.bank_len:
                raise RequestError(f"trajectory: {n!r} samples is not allowed: must be 1 to "
                                   f"daemon.max_trajectory_samples ({self.bank_len})", key="reference.file",
                                   allowed=f"1 to {self.bank_len} samples")
            start, _ = self._active_window()
            bank = 1 if start == 0 else 0
            self._upload = {"id": secrets.token_hex(8), "bank": bank, "samples": n, "received": 0}
            return {"upload": self._upload["id"], "chunk_samples": TRAJECTORY_CHUNK, "bank": bank}
        up = self._upload
        if up is None or req.get("upload") != up["id"]:
            raise RequestError("trajectory: no such upload (another one replaced it, or it was committed): begin "
                               "again")
        if op == "abort":
            self._upload = None
            return {"aborted": up["id"]}
        if op != "data":
            raise RequestError(f"trajectory: op {op!r} is not allowed: begin, data, abort (commit: set with "
                               "\"trajectory\": ID)")
        if req.get("offset") != up["received"]:
            raise RequestError(f"trajectory: offset {req.get('offset')!r} is not allowed: the next is "
                               f"{up['received']} (chunks in order)")
        try:
            raw = base64.b64decode(req.get("data") or "", validate=True)
        except (binascii.Error, TypeError, ValueError):
            raise RequestError("trajectory: data is not valid base64") from None
        if len(raw) % 8:
            raise RequestError("trajectory: data must be little-endian float64 (a multiple of 8 bytes)")
        chunk = np.frombuffer(raw, dtype="<f8")
        if len(chunk) > up["samples"] - up["received"]:
            raise RequestError(f"trajectory: {len(chunk)} more samples is not allowed: the upload announced "
                               f"{up['samples']} and has {up['received']}")
        if not np.all(np.isfinite(chunk)):
            raise RequestError("trajectory: the samples must be finite (no NaN or inf)", key="reference.file",
                               allowed="finite samples")
        at = up["bank"] * self.bank_len + up["received"]
        self.samples[at:at + len(chunk)] = chunk          # the bank not playing: the loop does not read it
        up["received"] += len(chunk)
        return {"received": up["received"], "samples": up["samples"]}

    def _check_trajectory(self, cfg, samples):
        """Check a sampled trajectory against the stroke and the slew limits of ``cfg``; its figures.

        ``y_r = reference.offset_nm + reference.amplitude_nm · sample``, played at ``reference.file_rate_hz``
        and repeated (the jump from the last sample back to the first counts). Raises RequestError naming
        the key and what is allowed.
        """
        r, s = cfg.reference, cfg.safety
        rate = r.file_rate_hz
        if not 0 < rate <= cfg.daq.sample_rate_hz:
            raise RequestError(f"reference.file_rate_hz: {rate!r} is not allowed: must be in (0, "
                               f"{cfg.daq.sample_rate_hz:g}] Hz (daq.sample_rate_hz: every sample is played)",
                               key="reference.file_rate_hz", allowed=f"in (0, {cfg.daq.sample_rate_hz:g}] Hz")
        y = r.offset_nm + r.amplitude_nm * np.asarray(samples, dtype=float)
        if not np.all(np.isfinite(y)):
            raise RequestError("reference.file: the samples must be finite", key="reference.file",
                               allowed="finite samples")
        y_min, y_max = float(y.min()), float(y.max())
        self._check_within_stroke(cfg, y_min, y_max, "reference.file")
        steps = np.abs(np.diff(np.append(y, y[0]))) if len(y) > 1 else np.zeros(1)
        max_rate = float(steps.max()) * rate
        if max_rate > r.slew_nm_s:
            allowed = f"a rate of change <= reference.slew_nm_s ({r.slew_nm_s:g} nm/s)"
            raise RequestError(f"reference.file: the trajectory changes at up to {max_rate:g} nm/s, is not allowed: "
                               f"must have {allowed}", key="reference.file", allowed=allowed)
        gain = cfg.controller.feedforward.gain_nm_per_v
        v_rate = max_rate / gain
        if v_rate > s.slew_v_per_s:
            allowed = (f"a rate of change <= safety.slew_v_per_s ({s.slew_v_per_s:g} V/s) x "
                       f"controller.feedforward.gain_nm_per_v ({gain:g} nm/V) = {s.slew_v_per_s * gain:g} nm/s")
            raise RequestError(f"reference.file: the trajectory needs the command to change at up to {v_rate:g} V/s "
                               f"({max_rate:g} nm/s), is not allowed: must have {allowed}", key="reference.file",
                               allowed=allowed)
        return {"samples": int(len(y)), "rate_hz": float(rate), "period_s": len(y) / rate, "min_nm": y_min,
                "max_nm": y_max, "max_rate_nm_s": max_rate, "command_slew_v_per_s": v_rate}

    @staticmethod
    def _check_within_stroke(cfg, y_min_nm, y_max_nm, key):
        """:func:`~piezo_rt.control.reference.check_within_stroke`, refused as a request naming ``key`` and the stroke."""
        try:
            ref.check_within_stroke(cfg, y_min_nm, y_max_nm, key)
        except C.ConfigError as exc:
            lo, hi = ref.stroke_nm(cfg)
            raise RequestError(str(exc), key=key, allowed=f"within the stroke [{lo:g}, {hi:g}] nm") from None

    def _take_upload(self, upload_id):
        up = self._upload
        if up is None or upload_id != up["id"]:
            raise RequestError("set: trajectory: no such upload (another one replaced it): upload it again",
                               key="reference.file")
        if up["received"] != up["samples"]:
            raise RequestError(f"set: trajectory: {up['received']} of {up['samples']} samples uploaded",
                               key="reference.file")
        start, _ = self._active_window()
        if up["bank"] * self.bank_len == start:
            raise RequestError("set: trajectory: its bank started playing meanwhile: upload it again",
                               key="reference.file")
        return up

    # ---------------------------------------------------------------- trip capture
    def _write_trip_capture(self):
        """After a trip: the last ``daemon.trip_capture_s`` before it, and the ramp, in a file of its own."""
        code = int(self.ctl[rl.C_TRIP])
        d = self.cfg.daemon
        if code in cl.TRIPS_NORMAL or d.trip_capture_s <= 0 or not d.telemetry or getattr(self, "ring", None) is None:
            return
        k_trip = int(self.ctl[rl.C_RAMP_START])
        rows = self.ring.tail(self.ring.capacity - 1)
        rows = rows[rows[:, rl.F_K] >= k_trip - int(round(d.trip_capture_s * self.cfg.daq.sample_rate_hz))]
        if not len(rows):
            return
        tdir = paths.secure_dir(paths.telemetry_dir(d))
        stem = os.path.basename(self.telemetry_path)[:-len(".npy")] if self.telemetry_path else \
            f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
        path = write_capture(str(tdir / f"{stem}-trip-k{k_trip}.npy"), rows, metadata={   # a taken name: a fallback
            "trip": self.trip_reason(), "trip_k": k_trip, "trip_capture_s": d.trip_capture_s,
            "sample_rate_hz": self.cfg.daq.sample_rate_hz, "config_path": self.config_path})
        self.trip_capture = path
        log.info("trip capture: %d samples (k %d..%d, the trip at %d) in %s", len(rows), int(rows[0, rl.F_K]),
                 int(rows[-1, rl.F_K]), k_trip, path)

    # ---------------------------------------------------------------- set
    def set_values(self, values, trajectory=None, restart=False):
        """Validate ``{key: value}`` and hand the new parameters to the loop (bumpless).

        ``trajectory``: the id of a complete upload (:meth:`trajectory_upload`); the reference becomes that
        trajectory (kind file), checked against the stroke and the slew limits, and starts through a
        transition from where the reference is. A change of ``reference.kind`` restarts the same way.
        """
        if not isinstance(values, dict) or (not values and trajectory is None):
            raise RequestError("set needs values: {\"key\": value, ...}")
        values = dict(values)
        for key in values:
            if key not in SETTABLE:
                what = "cannot be set while running" if _is_key(self.cfg, key) else "unknown key"
                raise RequestError(f"{key}: {what}; allowed: {', '.join(sorted(SETTABLE))}",
                                   key=key, allowed=", ".join(sorted(SETTABLE)))
        if values.get("controller.law") == "open_loop":
            raise RequestError("controller.law: 'open_loop' is not allowed while running: piezo-rt identify runs it; "
                               "allowed: a closed-loop law", key="controller.law", allowed="a closed-loop law")
        if "reference.freqs_hz" in values and isinstance(values["reference.freqs_hz"], (list, tuple)):
            if len(values["reference.freqs_hz"]) != len(self.cfg.reference.freqs_hz):
                raise RequestError(f"reference.freqs_hz: {values['reference.freqs_hz']} is not allowed: must keep "
                                   f"{len(self.cfg.reference.freqs_hz)} frequencies", key="reference.freqs_hz",
                                   allowed=f"{len(self.cfg.reference.freqs_hz)} frequencies")
        if "reference.freqs_hz" in values and not isinstance(values["reference.freqs_hz"], (list, tuple)):
            n = len(self.cfg.reference.freqs_hz)
            if n != 1:
                raise RequestError(f"reference.freqs_hz: {values['reference.freqs_hz']!r} is not allowed: must be a "
                                   f"list of {n} frequencies (Hz), one per line of the multi-sine",
                                   key="reference.freqs_hz", allowed=f"a list of {n} frequencies (Hz)")
        up = self._take_upload(trajectory) if trajectory is not None else None
        if up is None and ("reference.file" in values or
                           (values.get("reference.kind") == "file" and self.cfg.reference.kind != "file")):
            raise RequestError("reference.file: the daemon reads no files for a client: send the samples with it "
                               "(piezo-rt set reference.file=PATH reads PATH and uploads it; "
                               "Client.load_trajectory)", key="reference.file", allowed="an uploaded trajectory")
        if up is not None:
            values.setdefault("reference.file", UPLOADED)
            values["reference.kind"] = "file"
        elif self.cfg.reference.kind == "file" and values.get("reference.kind", "file") != "file":
            values = {**self._left_for_file, **values}        # back to the sine (or ...) that was there
        try:
            new = C.replace(self.cfg, **values)
        except C.ConfigError as exc:
            text = str(exc)
            head = text.split(":", 1)[0]                 # e.g. "safety.u_min_v/u_max_v" names two keys
            key = next((k for k in values if text.startswith(k)), None) or \
                next((k for k in values if k.rsplit(".", 1)[-1] in head), None)
            raise RequestError(text, key=key, allowed=text.split("is not allowed: ", 1)[1]
                               if "is not allowed: " in text else None) from None
        ctl_key = next((k for k in values if k.startswith("controller.") or k.startswith("filters.")), None)
        ref_key = next((k for k in values if k.startswith("reference.")), None)
        restart = restart or up is not None or new.reference.kind != self.cfg.reference.kind
        if ctl_key is not None and ref_key is None and not restart:   # the running learning must still converge
            try:
                learning_design.check_running(self.cfg, new, ctl_key, self._learning_period_s)
            except C.ConfigError as exc:
                raise RequestError(str(exc), key=ctl_key, allowed=str(exc).split("not allowed", 1)[1]) from None
        for key, direction in SAFETY_STRICTER.items():
            if key in values:
                sec, name = key.split(".")
                limit, now = getattr(self.cfg.safety, name), getattr(new.safety, name)
                if direction * (now - limit) > 0:
                    bound = "<=" if direction > 0 else ">="
                    raise RequestError(f"{key}: {now!r} is not allowed: safety limits may only get stricter at run "
                                       f"time: must be {bound} {limit!r}, the limit in force (restart with a "
                                       f"config to loosen it)", key=key, allowed=f"{bound} {limit!r}")
        changed = [k for k in values if k.startswith(("controller.", "filters."))]
        why = loopcheck.check_controller(new) if changed else None      # docs/tuning.md §7
        if why:
            raise RequestError(f"{changed[0]}: {values[changed[0]]!r} is not allowed: {why}; the running controller "
                               "is kept", key=changed[0], allowed=f"margins >= {loopcheck.GM_MIN_DB:g} dB, "
                               f"{loopcheck.PM_MIN_DEG:g} deg on the controller's model")
        start, n = self._active_window()
        if up is not None:
            start, n = up["bank"] * self.bank_len, up["samples"]
        info = None
        if new.reference.kind == "file":
            info = self._check_trajectory(new, self.samples[start:start + n])
        elif any(k.startswith("reference.") for k in values):
            key = next(k for k in values if k.startswith("reference."))
            if new.controller.law != "open_loop":               # as ref.check_reach
                try:
                    ref.check_raster(new, key)
                except C.ConfigError as exc:
                    raise RequestError(str(exc), key=key, allowed=str(exc).split("is not allowed: ", 1)[-1]) from None
                self._check_within_stroke(new, *ref.extent_nm(new.reference), key)
        gen = self._ref_gen + 1 if restart else self._ref_gen
        new_rp = ref.params(new.reference, new.period_s, samples_start=start, samples_n=n, generation=gen,
                            motion=new.motion)
        block, off, period = learning_design.for_set(new, new_rp, self.rp, n, ref_key)   # may refuse
        if off is not None and self._learning_off is not None:     # off already (a move after a move): kept as is
            block, self._learning_off = None, off
        if self.ctl[rl.C_STATE] != rl.STATE_RUNNING:
            raise RequestError(f"not running ({rl.STATE_NAMES.get(int(self.ctl[rl.C_STATE]))})")
        with self._stop_lock:
            seq = int(self.ctl[rl.C_PARAM_SEQ])
            self.pend_lp[:] = ctl.loop_params(new)
            self.pend_rp[:] = new_rp
            if block is not None:                    # the loop takes it with the reference
                learning_design.hand_over(self.od, block)
            self.ctl[rl.C_PARAM_SEQ] = seq + 1       # publish after the buffers are written
            deadline = time.monotonic() + 5.0
            while self.ctl[rl.C_PARAM_APPLIED] != seq + 1:
                if time.monotonic() > deadline or self._done.is_set():
                    raise RequestError("the loop did not pick up the parameters")
                time.sleep(0.0005)
        k = int(self.ctl[rl.C_SAMPLES])
        if new.reference.kind == "file" and self.cfg.reference.kind != "file":
            r = self.cfg.reference
            self._left_for_file = {"reference.amplitude_nm": r.amplitude_nm, "reference.offset_nm": r.offset_nm}
        self.cfg, self._ref_gen = new, gen
        if block is not None:
            self._learning_off, self._learning_period_s = off, period
            self._learning_blocks += 1
        if restart and new.reference.kind == "raster":     # its t = 0: k is read first, the reference's clock runs on
            self._scan_k = k - int(self.rs[ref.RS_K])
        if up is not None:
            self._upload = None
            self.trajectory = dict(info, source=new.reference.file, bank=up["bank"], loaded_k=k)
        elif info is not None and self.trajectory is not None:
            self.trajectory.update(info)
        out = {"applied": values if up is None else {**values, "trajectory": trajectory}, "sample": k}
        if restart:
            out["restart"] = True
        if new.reference.kind == "file":
            out["trajectory"] = self._trajectory_status()
        return out


def _is_key(cfg, key):
    """True when dotted ``key`` names a value of ``cfg`` (not a section, not nothing)."""
    node = C.to_dict(cfg)
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return not isinstance(node, dict)


def _notify_status(st):
    e = st["e_rms_nm"]
    sdnotify.status(f"{st['state']}: {st['samples']} samples, {st['late']} late"
                    + (f", e_rms {e:.2f} nm" if e is not None else ""))


def run_foreground(cfg, config_path=None, duration_s=None, startup_marks=(), on_ready=None):
    """``piezo-rt run``: run until the duration ends, a stop request, a trip or SIGTERM/SIGINT.

    ``startup_marks``: the start's phases before the config (:class:`Daemon`); ``on_ready(daemon)``: called
    once at READY (``piezo-rt start`` is told so: :mod:`piezo_rt.cli.gate`).

    Returns
    -------
    summary : dict
    exit_code : int
        0 (stopped: end of the duration, ``stop``, a signal), 3 (a DAQ or driver error, or 0 V could not be
        written), 4 (a safety trip). A failure on the way out that still ended at 0 V (a full disk) does not
        change the code; the summary's ``stop_errors`` names it.
    """
    d = Daemon(cfg, config_path, startup_marks)
    d.startup.mark("config")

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
        if on_ready is not None:
            on_ready(d)
        gc.enable()                    # off while ``piezo-rt run`` started (cli.daemon.run_daemon); frozen since READY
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
    return summary, d.exit_code()


#: when this module finished importing (the daemon's ``import`` phase): since the process started, CPU time
_IMPORTED = startup_point()
