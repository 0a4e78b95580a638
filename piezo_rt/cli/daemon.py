"""The daemon commands of ``piezo-rt``: run, start, stop, status, clear, set, record, scope.

Everything but ``run`` talks to the daemon through :class:`piezo_rt.daemon.client.Client`.
"""

from __future__ import annotations

import os
import sys
import time

from .. import paths
from ..errors import EXIT_DAQ, EXIT_OK, EXIT_TRIP, UsageError
from .common import load_config, print_json, require_matplotlib


def _client(args):
    """The :class:`~piezo_rt.daemon.client.Client` of ``--socket``/``--config`` (default: the packaged sim.yaml).

    Trusted besides root and us: the ``--config``'s ``allowed_uids``/``allowed_users`` (with ``--socket``
    alone: nobody else).
    """
    from ..daemon.client import Client
    return Client(getattr(args, "config", None), socket=getattr(args, "socket", None))


def _calling(fn):
    """Run a client call; no daemon is a one-line error with the way to start one."""
    from ..errors import DaemonNotRunning
    try:
        return fn()
    except DaemonNotRunning as exc:
        raise UsageError(f"{exc} (start one with: piezo-rt start CONFIG)") from None


def _print_summary(s, as_json, title="summary"):
    if as_json:
        print_json(s)
        return
    lat = s.get("latency_us") or {}
    e = s.get("e_rms_nm")
    print(f"{title}: state {s.get('state')}, {s.get('samples')} samples, {s.get('late')} late "
          f"({s.get('missed')} missed), e_rms {e:.2f} nm" if e is not None else
          f"{title}: state {s.get('state')}, {s.get('samples')} samples, {s.get('late')} late")
    out = s.get("final_output_v", s.get("output_v"))
    print(f"  output {out:.4f} V, trip: {s.get('trip') or 'none'}")
    if s.get("slew_limited_fraction") is not None and s.get("error_peak_hz") is not None:
        print(f"  slew-limited {100 * s['slew_limited_fraction']:.2f} %, command above 1 kHz "
              f"{1000 * (s.get('u_hf_rms_v') or 0.0):.2f} mV rms, error peak {s['error_peak_nm']:.2f} nm at "
              f"{s['error_peak_hz']:.1f} Hz, limit cycle: {'yes' if s.get('limit_cycle') else 'no'}")
    print(f"  latency µs: p50 {lat.get('p50')}, p99 {lat.get('p99')}, max {lat.get('max')}")
    if s.get("missed_warning"):
        print(f"  warning: {s['missed_warning']}")
    t = s.get("trajectory")
    if t:
        print(f"  trajectory: {t.get('samples')} samples at {t.get('rate_hz'):g} Hz from {t.get('source')} "
              f"({t.get('min_nm'):.1f}..{t.get('max_nm'):.1f} nm), {t.get('state')}, sample {t.get('index')}")
    if s.get("streams"):
        print(f"  telemetry streams: {s['streams']}")
    if s.get("telemetry"):
        print(f"  telemetry: {s['telemetry']}")
    if s.get("trip_capture"):
        print(f"  trip capture: {s['trip_capture']}")
    w = s.get("telemetry_writer") or {}
    if w.get("state") == "stopped":
        print(f"  telemetry stopped at sample {w.get('since_k')}: {w.get('reason')}")
    for err in s.get("stop_errors") or ():
        print(f"  on the way out: {err}")


def cmd_run(args):
    return run_daemon(args.config, args.duration, args.json)


def run_daemon(config, duration_s=None, as_json=False, marks=(), on_ready=None):
    """``piezo-rt run CONFIG``: the daemon in this process until it ends; its exit code.

    ``marks``: the start's phases before the config (:class:`piezo_rt.daemon.startup.StartupClock`);
    ``on_ready(daemon)``: called at READY (:func:`piezo_rt.daemon.process.run_foreground`).
    """
    import errno
    import gc
    # the start builds about a million objects (numba's registries above all) and frees few: the collector's
    # passes over them cost 5-10 % of its CPU time (measured under load). run_foreground enables it again
    # once the loop runs (after the loop thread's gc.freeze); here, if the start fails.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        from ..daemon import process
        # what the imports built (most of a start's objects) is never collected: the loop's gc.collect before
        # READY scans only what the start builds after this
        gc.freeze()
        cfg = load_config(config)
        try:
            summary, code = process.run_foreground(cfg, config, duration_s, startup_marks=marks, on_ready=on_ready)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise UsageError(f"the control socket {paths.socket_path(cfg.daemon)} is in use by another daemon "
                                 "(daemon.socket_path)") from None
            raise
    finally:
        if gc_was_enabled:
            gc.enable()
    try:
        _print_summary(summary, as_json)
    except OSError:             # the terminal went away (SIGHUP): the run still ended at 0 V; the code says how
        pass
    return code


def run_gated():
    """``python -m piezo_rt.cli --gated`` (:mod:`piezo_rt.cli.gate`): the daemon a ``start`` spawned. It imports
    what the daemon runs while ``start`` checks, waits for the go, then runs as ``piezo-rt run`` of its config."""
    import gc
    gc.disable()                                # run_foreground enables it again once the loop runs
    from ..daemon import process, startup      # noqa: F401 - numpy, numba, the loop: the start's import phase
    from . import gate
    from .common import guarded, setup_logging
    got = gate.await_go()
    if got is None:
        return EXIT_OK          # start refused (or ended) before the go: nothing was done
    go, sock = got
    marks = (("go", *startup.startup_point()),)
    setup_logging(go.get("verbose"))
    return guarded(run_daemon, go["config"], go.get("duration_s"), marks=marks,
                   on_ready=lambda d: gate.say_ready(sock, d.state_status()))


def cmd_start(args):
    """Start ``piezo-rt run CONFIG`` in the background; return once it is ready, or with its error.

    The daemon was spawned first (:mod:`piezo_rt.cli.gate`), before this process parsed its arguments: it
    imports its modules (numpy, numba: most of a start's CPU) while this process, on the other core, loads and
    checks the config, looks for a running daemon and a latched trip and opens the log. Until the go (with the
    config, the duration and the log file) it does nothing else: no config, no lock, no hardware; then it
    checks everything again itself. A refusal here ends it before it has done anything, so a bad config
    still starts nothing.
    """
    from .gate import Spawned
    spawned = getattr(args, "spawned", None) or Spawned()
    try:                                    # closing it ends a daemon that had no go (a refusal here)
        cfg = load_config(args.config)      # a bad config fails here, before the daemon does anything
        client, ident, log_fd, log_path = _start_checks(args, cfg)
        try:
            log_start = os.fstat(log_fd).st_size          # this start's lines come after
            try:
                spawned.go(log_fd, args.config, args.duration, getattr(args, "verbose", False))
            except OSError:                 # it died before the go: its error went to our stderr
                pass
            client.timeout_s = 1.0          # short requests while it settles
            try:
                return _wait_ready(args, spawned, client, log_fd, log_path, log_start, cfg.daemon.start_settle_s,
                                   ident)
            except BaseException:           # start fails (Ctrl-C, no reply): no daemon left behind it
                spawned.proc.terminate()    # SIGTERM: it ramps to 0 V and exits
                raise
        finally:
            os.close(log_fd)
    finally:
        spawned.close()


def _start_checks(args, cfg):
    """``start``'s checks before the go: no daemon on the socket, no latched trip; the log opened."""
    from ..daemon.client import Client
    from ..errors import DaemonNotRunning
    client = Client(cfg, timeout_s=2.0)
    sock = client.socket_path
    parent = os.path.dirname(sock)
    if os.path.lexists(parent):         # a directory someone else prepared is refused before we talk to it
        paths.secure_dir(parent)        # (a missing one is the daemon's to create, of the socket's group)
    try:
        client.state()
        raise UsageError(f"a piezo-rt daemon is already listening on {sock}")
    except DaemonNotRunning:
        pass
    from ..daemon import latch
    from ..daemon.lock import device_identity
    ident = device_identity(cfg.daq)
    latch.refuse_if_latched(ident, args.config)       # exit 4, before the daemon does anything
    log_dir = paths.secure_dir(paths.telemetry_dir(cfg.daemon))
    log_path = log_dir / "daemon.log"
    log_fd = paths.open_file(log_path, os.O_RDWR | os.O_APPEND | os.O_CREAT)   # no symlink, ours, 0640
    return client, ident, log_fd, log_path


def _log_tail(fd, start, lines=5):
    """The last ``lines`` of the log at ``fd`` written since ``start`` (this start's)."""
    size = os.fstat(fd).st_size
    at = max(start, size - 8192)
    text = os.pread(fd, size - at, at).decode("utf-8", "replace")
    return text.strip().splitlines()[-lines:]


def _exited(proc, rc, log_fd, log_start, ident, ready):
    """``start``'s report of a daemon that exited while it started or settled: its trip (exit 4) or its log."""
    from ..daemon import latch
    rec = latch.last_exit(ident)
    rec = rec if rec and rec.get("pid") == proc.pid else None
    when = "within its settle time (daemon.start_settle_s)" if ready else "before it was ready"
    if rc == EXIT_TRIP and rec:
        print(f"piezo-rt: error: the daemon tripped {when}: {latch.describe(rec)}; the trip is latched: look at "
              f"it, then {latch.clear_command(rec.get('config'))}", file=sys.stderr)
        return EXIT_TRIP
    if rc == EXIT_OK:
        print(f"piezo-rt: the daemon (pid {proc.pid}) ran and stopped {when} (exit 0)")
        return EXIT_OK
    print(f"piezo-rt: error: the daemon exited with {rc} {when}:", file=sys.stderr)
    for line in _log_tail(log_fd, log_start) or ["(nothing in its log: it ended before the go; see above)"]:
        print(f"  {line}", file=sys.stderr)
    return rc or EXIT_DAQ


#: how often ``start`` asks a running daemon for its state while it settles (one request at a time)
POLL_S = 0.2
#: how often ``start`` looks at the log (for "compiling") and the process while the daemon is not ready yet
STARTING_POLL_S = 0.1


def _wait_ready(args, spawned, client, log_fd, log_path, log_start, settle_s, ident):
    """Return once the daemon has run ``settle_s`` (``daemon.start_settle_s``), or with its exit."""
    from ..errors import DaemonNotRunning, NoReply, RequestError
    proc = spawned.proc
    deadline = time.monotonic() + args.timeout
    said_compiling, ready = False, None
    while ready is None and time.monotonic() < deadline:      # READY comes on the gate: no request until then
        ready = spawned.ready(STARTING_POLL_S)
        if ready == {} or (ready is None and proc.poll() is not None):     # it exited, or closed the gate
            rc = _wait_exit(proc, deadline)
            if rc is not None:
                return _exited(proc, rc, log_fd, log_start, ident, False)
            ready = {}
        if not said_compiling and b"compiling the control loop" in os.pread(log_fd, 1 << 16, log_start):
            print("piezo-rt: compiling the control loop (the first start of this build; later starts load it "
                  "from the cache)", file=sys.stderr)
            said_compiling = True
    s = ready
    while time.monotonic() < deadline:
        state, uptime_s = (s or {}).get("state"), (s or {}).get("uptime_s") or 0.0
        if state in ("ramping to 0 V", "stopped"):       # a trip, a stop or the end of --duration: its exit says
            rc = _wait_exit(proc, deadline)
            if rc is not None:
                return _exited(proc, rc, log_fd, log_start, ident, True)
        elif state == "running" and uptime_s >= settle_s:
            if args.json:           # the whole status: its figures over the ring take a while on a busy machine
                client.timeout_s = max(1.0, deadline - time.monotonic())
                print_json(client.status().as_dict())
            else:
                print(f"piezo-rt started: pid {s['pid']}, {s['backend']} backend, socket "
                      f"{client.socket_path}, telemetry {s['telemetry']}, log {log_path}")
            return EXIT_OK
        rc = proc.poll()
        if rc is not None:
            return _exited(proc, rc, log_fd, log_start, ident, True)
        time.sleep(min(POLL_S, max(0.0, settle_s - uptime_s)) if state == "running" else POLL_S)
        try:
            s = client.state().as_dict()        # no figures over the ring: a full status costs tens of ms
        except (DaemonNotRunning, NoReply, OSError):
            s = None
        except RequestError as exc:     # a busy daemon on a loaded machine: ask again, one request at a time
            if "too many clients" not in str(exc):
                raise
            s = None
    proc.terminate()
    print(f"piezo-rt: error: the daemon was not ready within {args.timeout:g} s (log {log_path})", file=sys.stderr)
    return EXIT_DAQ


def _wait_exit(proc, deadline):
    while time.monotonic() < deadline:
        rc = proc.poll()
        if rc is not None:
            return rc
        time.sleep(0.05)
    return None


def cmd_stop(args):
    summary = _calling(lambda: _client(args).stop())
    _print_summary(summary.as_dict(), args.json, title="stopped")
    return EXIT_OK


def cmd_status(args):
    from ..errors import DaemonNotRunning
    client = _client(args)
    try:
        status = client.status()
    except DaemonNotRunning as exc:
        return _status_without_daemon(args, client, exc)
    _print_summary(status.as_dict(), args.json, title="status")
    return EXIT_OK


def _status_without_daemon(args, client, exc):
    """``status`` when no daemon listens: how the last one on the device ended, and its latched trip (exit 2)."""
    from ..daemon import latch
    from ..daemon.lock import device_identity
    cfg = client.config if getattr(args, "config", None) or not getattr(args, "socket", None) else None
    ident = device_identity(cfg.daq) if cfg is not None else None
    last = latch.last_exit(ident, None if ident else client.socket_path)
    ident = ident or (last or {}).get("device")
    held = latch.read_latch(ident) if ident else None
    if args.json:
        print_json({"state": None, "daemon": str(exc), "device": ident, "last_exit": last, "latched": held})
    else:
        if last:
            print(f"last daemon on device {last.get('device')}: pid {last.get('pid')}, exited with "
                  f"{last.get('exit_code')} at {last.get('time')}, trip: {last.get('trip') or 'none'}, "
                  f"{last.get('samples')} samples, {last.get('late')} late ({last.get('missed')} missed)")
            if last.get("missed_warning"):
                print(f"  warning: {last['missed_warning']}")
        if held:
            print(f"latched trip on device {ident}: {latch.describe(held)}; clear it with: "
                  f"{latch.clear_command(getattr(args, 'config', None))}")
    raise UsageError(f"{exc} (start one with: piezo-rt start CONFIG)")


def cmd_clear(args):
    """``piezo-rt clear [--config C]``: remove the trip latched on the config's device, saying what it was."""
    from ..daemon import latch
    from ..daemon.lock import device_identity
    cfg = load_config(args.config)
    ident = device_identity(cfg.daq)
    rec = latch.clear_latch(ident)
    if rec is None:
        print(f"no trip is latched on device {ident}")
    else:
        print(f"cleared the trip latched on device {ident}: {latch.describe(rec)}")
    return EXIT_OK


def cmd_set(args):
    from ..config import parse_value
    values = {}
    for item in args.assignments:
        if "=" not in item:
            raise UsageError(f"{item!r}: expected KEY=VALUE, e.g. reference.freqs_hz=10")
        k, v = item.split("=", 1)
        k = k.strip()
        if k == "reference.file":
            values[k] = v.strip()                      # a path: read here and uploaded (Client.set)
            continue
        try:
            values[k] = parse_value(v.strip())
        except ValueError as exc:                      # e.g. an integer beyond int_max_str_digits
            raise UsageError(f"{k}: the value is not allowed: {str(exc).split(';')[0]}") from None
    reply = _calling(lambda: _client(args).set(values))
    if args.json:
        print_json(reply)
    else:
        print(f"applied at sample {reply['sample']}: " + ", ".join(f"{k}={v}" for k, v in values.items()))
        t = reply.get("trajectory")
        if t:
            print(f"  trajectory: {t['samples']} samples at {t['rate_hz']:g} Hz ({t['min_nm']:.1f}..{t['max_nm']:.1f} "
                  f"nm, up to {t['max_rate_nm_s']:.4g} nm/s), from sample {t['loaded_k']}: {t['state']}")
    return EXIT_OK


def cmd_move(args):
    """``piezo-rt move NM [--wait] [--timeout S]``: exit 0 once on target (or sent), 6 if not on target in time."""
    c = _client(args)
    if args.stop:
        reply = _calling(c.stop_motion)
    else:
        if args.wait and not args.timeout > 0:
            raise UsageError(f"--timeout {args.timeout:g}: must be > 0 (s)")
        reply = _calling(lambda: c.move(args.target_nm, wait=args.wait, timeout_s=args.timeout, relative=args.by))
    if args.json:
        print_json(reply)
    elif reply.get("already_on_target"):
        print(f"already on target at {reply['target_nm']:g} nm: nothing to wait for")
    elif "readback_nm" in reply:
        print(f"on target at {reply['target_nm']:g} nm: readback {reply['readback_nm']:.2f} nm "
              f"(error {reply['error_nm']:+.2f} nm) after {reply['waited_s']:.3f} s")
    else:
        print(f"moving to {reply['target_nm']:g} nm from sample {reply['sample']}")
    return EXIT_OK


def cmd_scan(args):
    """``piezo-rt scan``: start a raster; prints its duration (continuous: until changed)."""
    reply = _calling(lambda: _client(args).scan(args.amplitude_nm, args.line_rate_hz, args.lines, args.shape,
                                                args.offset_nm, args.usable))
    if args.json:
        print_json(reply)
    else:
        d = reply.get("duration_s")
        print(f"raster from sample {reply['sample']}: " + (f"{d:.3f} s" if d else "continuous"))
    return EXIT_OK


def _record_out(out, force=False):
    """``record --out``: the sink (created now, so an unwritable destination fails before any wait) and the target.

    ``--out FILE`` writes FILE (an existing FILE only with ``--force``); ``--out DIR`` (an existing directory,
    or a path ending in ``/``) writes ``DIR/<telemetry file stem>-k<first sample>.npy`` (target None: named
    once the first sample is known). Each gets a sidecar ``<file>.json``.
    """
    from ..runtime.recfile import sidecar_path
    from ..runtime.writer import RecordFile
    is_dir = out.endswith(os.sep) or os.path.isdir(out)
    directory = out if is_dir else (os.path.dirname(out) or ".")
    if not os.path.isdir(directory):
        raise UsageError(f"--out {out}: no such directory {directory}")
    if not is_dir and os.path.lexists(out) and not os.path.isfile(out):
        raise UsageError(f"--out {out}: exists and is not a regular file")
    if not is_dir and not force:
        for p in (out, sidecar_path(out)):
            if os.path.lexists(p):
                raise UsageError(f"--out {out}: {p} exists: not replaced (--force replaces it)")
    try:
        return RecordFile(directory), (None if is_dir else out)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write in {directory}: {exc.strerror}") from None
    except UsageError as exc:
        raise UsageError(f"--out {out}: {exc}") from None


def _to_out(fn, arg, target):
    try:
        fn(arg)
    except OSError as exc:
        raise UsageError(f"--out {target}: {exc.strerror or exc}") from None


def _commit(sink, target, force, metadata, in_dir):
    """Put the record at ``target`` (its sidecar too); returns the path written.

    A name taken meanwhile is not replaced without ``force``: in a directory the file takes the next free
    name ``<stem>-2.npy``, ``-3``...; a ``--out FILE`` that appeared while recording keeps the samples at
    such a name and ends with a one-line error naming both.
    """
    stem = target[:-len(".npy")] if target.endswith(".npy") else target
    for i in range(1, 100):
        name = target if i == 1 else f"{stem}-{i}.npy"
        try:
            sink.commit(name, force=force and i == 1, metadata=metadata)
        except FileExistsError:
            continue
        except OSError as exc:
            raise UsageError(f"--out {name}: {exc.strerror or exc}") from None
        if i > 1 and not in_dir:
            raise UsageError(f"--out {target}: created while recording: not replaced; the {sink.count} samples are "
                             f"in {name}")
        return name
    raise UsageError(f"--out {target}: no free name beside it (tried {stem}-2.npy .. -99.npy)")


class _Signals:
    """While recording: SIGTERM ends it like Ctrl-C (KeyboardInterrupt), so what was copied is kept; the
    signal's number is remembered (exit ``128 + signum``). ``hold()`` defers both during the commit."""

    def __init__(self):
        import signal
        self._signal, self.signum, self._old = signal, None, None
        try:
            self._old = signal.signal(signal.SIGTERM, self._raise)
        except ValueError:                                  # not the main thread (a test): Ctrl-C only
            pass

    def _raise(self, signum, frame):
        self.signum = signum
        raise KeyboardInterrupt

    def hold(self):
        s = self._signal
        s.pthread_sigmask(s.SIG_BLOCK, {s.SIGINT, s.SIGTERM})

    def restore(self):
        s = self._signal
        if self._old is not None:
            s.signal(s.SIGTERM, self._old)
        s.pthread_sigmask(s.SIG_UNBLOCK, {s.SIGINT, s.SIGTERM})     # a signal held meanwhile arrives now


def _stem(path):
    name = os.path.basename(path or "capture")
    return name[:-len(".npy")] if name.endswith(".npy") else name


def cmd_record(args):
    """Print the telemetry file, copy the next ``--seconds`` of sample-clock time into ``--out`` (``np.load``
    reads it, a ``.json`` sidecar describes it), or with ``--trigger`` keep the samples around the next event.

    Without a trigger it reads only the records it needs (:class:`~piezo_rt.daemon.client.Recording`: the
    header count, a binary search for the first sample, then only new records), following rotated files.
    Interrupted (Ctrl-C, SIGTERM), it writes what it copied so far and exits ``128 + signal``.
    """
    from ..daemon.client import check_seconds
    from ..runtime.writer import STOPPED
    if getattr(args, "trigger", None) is not None:
        return _record_trigger(args)
    seconds = check_seconds(args.seconds)
    force = bool(getattr(args, "force", False))
    sink, target = _record_out(args.out, force) if args.out else (None, None)
    rec, sig = None, (_Signals() if sink is not None else None)
    try:
        client = _client(args)
        if sink is None:
            first = _calling(client.telemetry_info)
            path, w = first.get("telemetry"), first.get("telemetry_writer") or {}
            if not path:
                raise UsageError(f"telemetry stopped since sample {w.get('since_k')}: {w.get('reason')}" if w else
                                 "the daemon records no telemetry (daemon.telemetry: false)")
            print(path)
            if w.get("state") == STOPPED:
                print(f"piezo-rt: note: telemetry stopped since sample {w.get('since_k')}: {w.get('reason')}",
                      file=sys.stderr)
            return EXIT_OK
        try:
            rec = _calling(lambda: client.recording(seconds))
            for rows in rec:
                _to_out(sink.append, rows, target or args.out)
        except KeyboardInterrupt:
            sig.signum = sig.signum or 2
            if rec is None or sink.count == 0:
                print(f"piezo-rt: interrupted (signal {sig.signum}) before any sample: nothing written",
                      file=sys.stderr)
                return 128 + sig.signum
        sig.hold()
        in_dir = target is None
        if in_dir:
            target = os.path.join(args.out, f"{_stem(rec.path)}-k{rec.k_first if rec.k_first is not None else rec.k0}"
                                  f".npy")
        meta = {"source": rec.path, "seconds": rec.seconds, "sample_rate_hz": rec.sample_rate_hz,
                "clock_edges": rec.n_edges, "first_edge": rec.edge0, "k_first": rec.k_first, "k_last": rec.k_last,
                "missed_edges": rec.missed, "lost_samples": rec.lost, "why": rec.why,
                "interrupted_by_signal": sig.signum}
        target = _commit(sink, target, force, meta, in_dir)
    finally:
        if sink is not None:
            sink.discard()                      # nothing left after commit
        if sig is not None:
            sig.restore()
    span = f"k {rec.k_first}..{rec.k_last}" if rec.count else "none"
    print(f"wrote {sink.count} samples ({span}) of {rec.seconds:g} s of sample-clock time to {target} (np.load it; "
          f"{os.path.basename(target)}.json describes it)")
    if sig.signum:
        print(f"piezo-rt: note: interrupted (signal {sig.signum}) after {sink.count} samples: the file holds them",
              file=sys.stderr)
        return 128 + sig.signum
    for note in rec.notes():
        print(f"piezo-rt: note: {note}", file=sys.stderr)
    return EXIT_OK


def _record_trigger(args):
    """``record --trigger COND --pre S --post S --out FILE``: the samples around the next event."""
    from ..daemon.client import Trigger
    Trigger(args.trigger)                       # a bad condition fails before anything waits
    if not args.out:
        raise UsageError("record --trigger needs --out FILE (or DIR)")
    force = bool(getattr(args, "force", False))
    sink, target = _record_out(args.out, force)
    sig = _Signals()
    try:
        client = _client(args)
        print(f"waiting for {args.trigger!r} (--pre {args.pre:g} s, --post {args.post:g} s)", file=sys.stderr)
        try:
            cap = _calling(lambda: client.capture(args.trigger, pre_s=args.pre, post_s=args.post,
                                                  timeout_s=args.timeout))
        except KeyboardInterrupt:
            sig.signum = sig.signum or 2
            print(f"piezo-rt: interrupted (signal {sig.signum}) before the event: nothing written", file=sys.stderr)
            return 128 + sig.signum
        sig.hold()
        if cap.trigger_k is None:
            raise UsageError(f"no {args.trigger!r} event before {cap.reason or 'the stream ended'}")
        in_dir = target is None
        if in_dir:
            target = os.path.join(args.out, f"capture-k{cap.trigger_k}.npy")
        _to_out(sink.append, cap.data, target)
        meta = {"trigger": cap.trigger, "trigger_k": cap.trigger_k, "pre_s": cap.pre_s, "post_s": cap.post_s,
                "complete": cap.complete, "reason": cap.reason, "lost_samples": cap.lost_samples}
        target = _commit(sink, target, force, meta, in_dir)
    finally:
        sink.discard()
        sig.restore()
    k = cap.data["k"]
    print(f"trigger {cap.trigger!r} at sample {cap.trigger_k}: wrote {len(k)} samples (k {int(k[0])}..{int(k[-1])}) "
          f"to {target} (np.load it; {os.path.basename(target)}.json describes it)")
    if not cap.complete:
        print(f"piezo-rt: note: the capture is shorter than --pre/--post: {cap.reason}", file=sys.stderr)
    if cap.lost_samples:
        print(f"piezo-rt: note: the stream lost {cap.lost_samples} samples meanwhile", file=sys.stderr)
    return EXIT_OK


def cmd_scope(args):
    """``piezo-rt scope``: a live view of the stream, or with ``--png`` one snapshot without a display."""
    require_matplotlib("piezo-rt scope")
    from ..tools import scope
    client = _client(args)
    if args.png:
        res = _calling(lambda: scope.snapshot(client, args.png, seconds=args.seconds, decimate=args.decimate))
        print(f"wrote {args.png}: {res['samples']} samples (k {res['k'][0]}..{res['k'][1]}, decimate "
              f"{res['decimate']}) of y, y_r, e, u and latency")
        return EXIT_OK
    _calling(lambda: scope.live(client, window_s=args.window, decimate=args.decimate))
    return EXIT_OK


def _daemon_options(s, json=True):
    """The options of a command that talks to a running daemon: how to find it, and JSON output."""
    s.add_argument("--config", help="config whose daemon.socket_path to use (default: the packaged preset sim.yaml)")
    s.add_argument("--socket", help="control socket path")
    if json:
        s.add_argument("--json", action="store_true")


def add_commands(sub, epilog, config_help="YAML config"):
    """Register the daemon commands on the ``piezo-rt`` sub-parser; ``config_help`` describes a config argument."""
    s = sub.add_parser("run", help="run the daemon in the foreground (what systemd runs)", epilog=epilog)
    s.add_argument("config", help=config_help)
    s.add_argument("--duration", type=float, metavar="S", help="stop (ramp to 0 V) after S seconds")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(fn=cmd_run)

    s = sub.add_parser("start", help="start the daemon in the background; returns once it is ready", epilog=epilog)
    s.add_argument("config", help=config_help)
    s.add_argument("--duration", type=float, metavar="S")
    s.add_argument("--timeout", type=float, default=60.0, metavar="S", help="how long to wait for ready")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_start)

    s = sub.add_parser("clear", help="clear the safety trip latched on the config's device (after looking at it)",
                       epilog=epilog)
    s.add_argument("--config", help="config whose daq device to clear (default: the packaged preset sim.yaml)")
    s.set_defaults(fn=cmd_clear)

    for name, fn, hlp in (("stop", cmd_stop, "ramp to 0 V, flush telemetry, print the final summary"),
                          ("status", cmd_status, "state, counters, e_rms, latency")):
        s = sub.add_parser(name, help=hlp, epilog=epilog)
        _daemon_options(s)
        s.set_defaults(fn=fn)

    s = sub.add_parser("set", help="change parameters while running (validated, bumpless)", epilog=epilog)
    s.add_argument("assignments", nargs="+", metavar="KEY=VALUE",
                   help="e.g. reference.freqs_hz=10 reference.amplitude_nm=200 controller.rho2=0.8; "
                   "reference.file=PATH reads PATH here and uploads it as a trajectory (with reference.file_rate_hz)")
    _daemon_options(s)
    s.set_defaults(fn=cmd_set)

    s = sub.add_parser("move", help="move to NM (nm) along a bounded profile and hold; --wait: until on target "
                       "(exit 6 if not within --timeout)", epilog=epilog)
    s.add_argument("target_nm", type=float, metavar="NM")
    s.add_argument("--by", action="store_true", help="NM is relative to the setpoint")
    s.add_argument("--wait", action="store_true", help="return once on target (motion.on_target_nm for settle_s)")
    s.add_argument("--timeout", type=float, default=10.0, metavar="S", help="bound on --wait (s, default 10)")
    s.add_argument("--stop", action="store_true", help="ignore NM: hold where the reference can stop")
    _daemon_options(s)
    s.set_defaults(fn=cmd_move)

    s = sub.add_parser("scan", help="start a raster now (reference kind raster): lines of --amplitude-nm at "
                       "--line-rate-hz", epilog=epilog)
    s.add_argument("--amplitude-nm", type=float, metavar="NM", help="the usable part's span (nm)")
    s.add_argument("--line-rate-hz", type=float, metavar="HZ", help="lines per second (Hz)")
    s.add_argument("--lines", type=int, metavar="N", help="lines, then a hold (0: continuous)")
    s.add_argument("--shape", choices=("triangle", "sawtooth"))
    s.add_argument("--offset-nm", type=float, metavar="NM", help="where a line starts (nm)")
    s.add_argument("--usable", type=float, metavar="F", help="fraction of a line at constant speed")
    _daemon_options(s)
    s.set_defaults(fn=cmd_scan)

    s = sub.add_parser("record", help="print the telemetry file, copy the next --seconds into --out, or keep the "
                       "samples around the next --trigger event", epilog=epilog)
    s.add_argument("--seconds", type=float, default=1.0, metavar="S",
                   help="seconds of sample-clock time to copy (> 0, finite): the S * sample_rate_hz clock edges from "
                   "now, fewer samples if the loop misses edges (default 1)")
    s.add_argument("--out", metavar="FILE|DIR", help="output .npy, with a .json sidecar; a directory gets "
                   "DIR/<telemetry file stem>-k<first sample>.npy, or DIR/capture-k<trigger sample>.npy (checked "
                   "before waiting; an existing FILE is refused without --force). Ctrl-C or SIGTERM ends it with "
                   "what was copied")
    s.add_argument("--force", action="store_true", help="--out FILE: replace an existing FILE")
    s.add_argument("--trigger", metavar="COND", help="trip, late, or FIELD<OP>NUMBER on a telemetry field, e.g. "
                   "'e_nm>50' (one of < <= > >= == !=)")
    s.add_argument("--pre", type=float, default=0.5, metavar="S", help="--trigger: seconds before the event "
                   "(at most daemon.ring_seconds come at once)")
    s.add_argument("--post", type=float, default=0.5, metavar="S", help="--trigger: seconds after the event")
    s.add_argument("--timeout", type=float, metavar="S", help="--trigger: give up after S s without the event (exit 2)")
    _daemon_options(s, json=False)
    s.set_defaults(fn=cmd_record)

    s = sub.add_parser("scope", help="live plot of y and y_r, e, u and latency from the telemetry stream "
                       "(space: pause, a: autoscale); --png FILE --seconds S: one snapshot, no display",
                       epilog=epilog)
    s.add_argument("--png", metavar="FILE", help="write one snapshot of the last --seconds to FILE (Agg) and exit")
    s.add_argument("--seconds", type=float, default=2.0, metavar="S", help="--png: seconds shown")
    s.add_argument("--window", type=float, default=5.0, metavar="S", help="live: the rolling window (s)")
    s.add_argument("--decimate", type=int, metavar="N", help="every N-th sample (default: at most 20000 points a "
                   "trace)")
    _daemon_options(s, json=False)
    s.set_defaults(fn=cmd_scope)
