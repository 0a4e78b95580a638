"""The daemon commands of ``piezo-rt``: run, start, stop, status, set, record."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from .. import paths
from ..errors import EXIT_DAQ, EXIT_OK, UsageError
from .common import load_config, print_json


def _trusted_uids(daemon_cfg):
    """Uids whose daemon the CLI believes besides root and itself: ``allowed_uids`` and ``allowed_users``."""
    from ..daemon.ipc import resolve_users
    return tuple(int(u) for u in daemon_cfg.allowed_uids) + resolve_users(daemon_cfg.allowed_users, strict=False)


def _target(args):
    """The control socket (``--socket``, else the config's) and the uids trusted to serve it.

    Trusted besides root and us: the ``--config``'s ``allowed_uids``/``allowed_users``
    (with ``--socket`` alone: nobody else).
    """
    config, sock = getattr(args, "config", None), getattr(args, "socket", None)
    if sock and not config:
        return sock, ()
    cfg = load_config(config)
    return sock or str(paths.socket_path(cfg.daemon)), _trusted_uids(cfg.daemon)


def _request(args, obj, timeout_s=10.0):
    from ..daemon.ipc import DaemonNotRunning, request
    path, trusted = _target(args)
    try:
        reply = request(path, obj, timeout_s=timeout_s, trusted_uids=trusted)
    except DaemonNotRunning as exc:
        raise UsageError(f"{exc} (start one with: piezo-rt start CONFIG)") from None
    if not reply.get("ok", False):
        raise UsageError(reply.get("error", "request failed"))
    return reply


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
    if s.get("telemetry"):
        print(f"  telemetry: {s['telemetry']}")
    w = s.get("telemetry_writer") or {}
    if w.get("state") == "stopped":
        print(f"  telemetry stopped at sample {w.get('since_k')}: {w.get('reason')}")
    for err in s.get("stop_errors") or ():
        print(f"  on the way out: {err}")


def cmd_run(args):
    import errno
    from ..daemon import process
    cfg = load_config(args.config)
    try:
        summary, code = process.run_foreground(cfg, args.config, args.duration)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise UsageError(f"the control socket {paths.socket_path(cfg.daemon)} is in use by another daemon "
                             "(daemon.socket_path)") from None
        raise
    try:
        _print_summary(summary, args.json)
    except OSError:             # the terminal went away (SIGHUP): the run still ended at 0 V; the code says how
        pass
    return code


def cmd_start(args):
    """Start ``piezo-rt run CONFIG`` in the background; return once it is ready, or with its error."""
    cfg = load_config(args.config)      # a bad config fails here, before anything starts
    from ..daemon.ipc import DaemonNotRunning, request
    sock = paths.socket_path(cfg.daemon)
    if os.path.lexists(sock.parent):    # a directory someone else prepared is refused before we talk to it
        paths.secure_dir(sock.parent)   # (a missing one is the daemon's to create, of the socket's group)
    sock, trusted = str(sock), _trusted_uids(cfg.daemon)
    try:
        request(sock, {"cmd": "status"}, timeout_s=2.0, trusted_uids=trusted)
        raise UsageError(f"a piezo-rt daemon is already listening on {sock}")
    except DaemonNotRunning:
        pass
    log_dir = paths.secure_dir(paths.telemetry_dir(cfg.daemon))
    log_path = log_dir / "daemon.log"
    cmd = [sys.executable, "-m", "piezo_rt.cli", "run", args.config]
    if args.duration:
        cmd += ["--duration", str(args.duration)]
    log_fd = paths.open_file(log_path, os.O_RDWR | os.O_APPEND | os.O_CREAT)   # no symlink, ours, 0640
    try:
        return _wait_ready(args, cmd, sock, trusted, log_fd, log_path)
    finally:
        os.close(log_fd)


def _log_tail(fd, lines=5):
    size = os.fstat(fd).st_size
    text = os.pread(fd, 8192, max(0, size - 8192)).decode("utf-8", "replace")
    return text.strip().splitlines()[-lines:]


def _wait_ready(args, cmd, sock, trusted, log_fd, log_path):
    from ..daemon.ipc import DaemonNotRunning, request
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log_fd, stderr=log_fd, start_new_session=True)
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        rc = proc.poll()
        if rc is not None:
            print(f"piezo-rt: error: the daemon exited with {rc} before it was ready:", file=sys.stderr)
            for line in _log_tail(log_fd):
                print(f"  {line}", file=sys.stderr)
            return rc or EXIT_DAQ
        try:
            s = request(sock, {"cmd": "status"}, timeout_s=1.0, trusted_uids=trusted)
            if s.get("state") in ("running", "ramping to 0 V", "stopped"):
                if args.json:
                    print_json(s)
                else:
                    print(f"piezo-rt started: pid {s['pid']}, {s['backend']} backend, socket "
                          f"{sock}, telemetry {s['telemetry']}, log {log_path}")
                return EXIT_OK
        except (DaemonNotRunning, OSError):
            pass
        time.sleep(0.05)
    proc.terminate()
    print(f"piezo-rt: error: the daemon was not ready within {args.timeout:g} s (log {log_path})", file=sys.stderr)
    return EXIT_DAQ


def cmd_stop(args):
    reply = _request(args, {"cmd": "stop"}, timeout_s=60.0)
    _print_summary(reply, args.json, title="stopped")
    return EXIT_OK


def cmd_status(args):
    reply = _request(args, {"cmd": "status"})
    _print_summary(reply, args.json, title="status")
    return EXIT_OK


def cmd_set(args):
    from ..config import parse_value
    values = {}
    for item in args.assignments:
        if "=" not in item:
            raise UsageError(f"{item!r}: expected KEY=VALUE, e.g. reference.freqs_hz=10")
        k, v = item.split("=", 1)
        try:
            values[k.strip()] = parse_value(v.strip())
        except ValueError as exc:                      # e.g. an integer beyond int_max_str_digits
            raise UsageError(f"{k.strip()}: the value is not allowed: {str(exc).split(';')[0]}") from None
    reply = _request(args, {"cmd": "set", "values": values})
    if args.json:
        print_json(reply)
    else:
        print(f"applied at sample {reply['sample']}: " + ", ".join(f"{k}={v}" for k, v in values.items()))
    return EXIT_OK


def _record_out(out):
    """``record --out``: the sink (created now, so an unwritable destination fails before any wait) and the target.

    ``--out FILE`` writes FILE; ``--out DIR`` (an existing directory, or a path ending in ``/``) writes
    ``DIR/<telemetry file stem>-k<first sample>.npy`` (target None: named once the first sample is known).
    """
    from ..runtime import telemetry as tl
    is_dir = out.endswith(os.sep) or os.path.isdir(out)
    directory = out if is_dir else (os.path.dirname(out) or ".")
    if not os.path.isdir(directory):
        raise UsageError(f"--out {out}: no such directory {directory}")
    if not is_dir and os.path.lexists(out) and not os.path.isfile(out):
        raise UsageError(f"--out {out}: exists and is not a regular file")
    try:
        return tl.RecordFile(directory), (None if is_dir else out)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write in {directory}: {exc.strerror}") from None
    except UsageError as exc:
        raise UsageError(f"--out {out}: {exc}") from None


def _to_out(fn, arg, target):
    try:
        fn(arg)
    except OSError as exc:
        raise UsageError(f"--out {target}: {exc.strerror or exc}") from None


def _poll_status(args):
    """The daemon's status; None once it is gone; {} for a failed or refused request (try again)."""
    from ..daemon.ipc import DaemonNotRunning, request
    path, trusted = _target(args)
    try:
        reply = request(path, {"cmd": "status"}, timeout_s=10.0, trusted_uids=trusted)
    except (DaemonNotRunning, ConnectionError):
        return None
    except (OSError, ValueError):
        return {}
    return reply if reply.get("ok") else {}


def _stopped_text(w):
    return f"telemetry stopped since sample {w.get('since_k')}: {w.get('reason')}"


def cmd_record(args):
    """Print the telemetry file, or copy the next ``--seconds`` of telemetry into ``--out`` (``np.load`` reads it).

    Reads only the records it needs (:class:`~piezo_rt.runtime.telemetry.TelemetryReader`: the header count,
    a binary search for the first sample, then only new records), following rotated files.
    """
    from ..runtime import telemetry as tl
    if args.seconds <= 0:
        raise UsageError(f"--seconds {args.seconds:g}: must be > 0")
    sink, target = _record_out(args.out) if args.out else (None, None)
    try:
        first = _request(args, {"cmd": "record"})
        path, w = first.get("telemetry"), first.get("telemetry_writer") or {}
        if sink is not None and w.get("state") == tl.STOPPED:
            raise UsageError(_stopped_text(w) + "; nothing to record")
        if not path:
            raise UsageError(_stopped_text(w) if w else "the daemon records no telemetry (daemon.telemetry: false)")
        if sink is None:
            print(path)
            if w.get("state") == tl.STOPPED:
                print(f"piezo-rt: note: {_stopped_text(w)}", file=sys.stderr)
            return EXIT_OK
        k0 = int(first["sample"])
        k1 = k0 + int(round(args.seconds * first["sample_rate_hz"]))
        if target is None:
            stem = os.path.basename(path)[:-len(".npy")] if path.endswith(".npy") else os.path.basename(path)
            target = os.path.join(args.out, f"{stem}-k{k0}.npy")
        why = None
        try:
            reader = tl.TelemetryReader(path)
        except (OSError, ValueError) as exc:
            raise UsageError(f"{path}: cannot read the telemetry: {getattr(exc, 'strerror', None) or exc}") from None
        deadline = time.monotonic() + args.seconds + 10.0
        with reader:
            reader.seek_k(k0)
            done, daemon_gone = False, False
            while not done:
                rows = reader.read()
                if len(rows):
                    _to_out(sink.append, rows[(rows["k"] >= k0) & (rows["k"] < k1)], target)
                    done = rows["k"][-1] >= k1 - 1
                    continue
                if daemon_gone:
                    break                       # drained what it wrote before it stopped
                s = _poll_status(args)
                if s is None:
                    daemon_gone, why = True, "the daemon stopped"
                elif s:
                    tw = s.get("telemetry_writer") or {}
                    if tw.get("state") == tl.STOPPED:
                        why = _stopped_text(tw)
                        break
                    daemon_gone = s.get("state") != "running"
                    why = f"the daemon is {s.get('state')}" if daemon_gone else None
                if daemon_gone:
                    continue                    # one more pass over what it flushed
                if time.monotonic() > deadline:
                    why = "timed out waiting for the telemetry"
                    break
                time.sleep(0.1)
        _to_out(sink.commit, target, target)
    finally:
        if sink is not None:
            sink.discard()                      # nothing left after commit
    n = k1 - k0
    print(f"wrote {sink.count} samples (k {k0}..{k1 - 1}) to {target} (np.load it)")
    if sink.count < n:
        print(f"piezo-rt: note: {n - sink.count} of {n} samples missing"
              f"{': ' + why if why else ' (dropped by the daemon: see status telemetry_writer)'}", file=sys.stderr)
    return EXIT_OK


def add_commands(sub, epilog):
    """Register the daemon commands on the ``piezo-rt`` sub-parser."""
    s = sub.add_parser("run", help="run the daemon in the foreground (what systemd runs)", epilog=epilog)
    s.add_argument("config")
    s.add_argument("--duration", type=float, metavar="S", help="stop (ramp to 0 V) after S seconds")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(fn=cmd_run)

    s = sub.add_parser("start", help="start the daemon in the background; returns once it is ready", epilog=epilog)
    s.add_argument("config")
    s.add_argument("--duration", type=float, metavar="S")
    s.add_argument("--timeout", type=float, default=60.0, metavar="S", help="how long to wait for ready")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_start)

    for name, fn, hlp in (("stop", cmd_stop, "ramp to 0 V, flush telemetry, print the final summary"),
                          ("status", cmd_status, "state, counters, e_rms, latency")):
        s = sub.add_parser(name, help=hlp, epilog=epilog)
        s.add_argument("--config", help="config whose daemon.socket_path to use (default: the packaged preset "
                       "sim.yaml)")
        s.add_argument("--socket", help="control socket path")
        s.add_argument("--json", action="store_true")
        s.set_defaults(fn=fn)

    s = sub.add_parser("set", help="change parameters while running (validated, bumpless)", epilog=epilog)
    s.add_argument("assignments", nargs="+", metavar="KEY=VALUE",
                   help="e.g. reference.freqs_hz=10 reference.amplitude_nm=200 controller.rho2=0.8")
    s.add_argument("--config")
    s.add_argument("--socket")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_set)

    s = sub.add_parser("record", help="print the telemetry file, or copy the next --seconds into --out", epilog=epilog)
    s.add_argument("--seconds", type=float, default=1.0)
    s.add_argument("--out", metavar="FILE|DIR", help="output .npy; a directory gets DIR/<telemetry file stem>-k<first "
                   "sample>.npy (checked before waiting)")
    s.add_argument("--config")
    s.add_argument("--socket")
    s.set_defaults(fn=cmd_record)
