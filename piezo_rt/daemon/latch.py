"""Latched trips and the last daemon's exit, machine-wide beside the device lock; the daemon's record for zeroing.

Files, in the system dir (:func:`piezo_rt.paths.system_dir`, the device lock's: every user's daemon on a
device sees them), named after the device identity (:func:`piezo_rt.daemon.lock.device_identity`):

``<identity>.trip``
    the latch: a safety trip (exit 4) wrote it, what tripped, when, the values at the trip, the capture
    file. While it exists ``piezo-rt run`` and ``start`` refuse the device (exit 4); ``piezo-rt clear``
    removes it, after an operator has looked, and logs what it cleared (``<state dir>/trips-cleared.log``).
    Created exclusively, 0644, by the daemon that tripped; in the sticky directory only its owner or root
    can remove it (root's latch stops a user's daemon, and only root clears it).
``<identity>.exit-<uid>.json``
    how the last daemon of that uid on the device ended (``status`` reports it when no daemon listens).

And in the state dir (:func:`piezo_rt.paths.state_dir`): ``daemons/<hash of the config's path>.json``, the
``daq:`` section the last daemon of a config ran with, written before it touched the device, so that
``piezo-rt-zero`` finds the AO when the config itself can no longer be read.

This module imports nothing but the standard library, :mod:`piezo_rt.paths` and :mod:`piezo_rt.errors`
(``piezo-rt-zero`` uses it).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time

from .. import paths
from ..errors import TripLatched, UsageError

log = logging.getLogger(__name__)

#: the most of a latch or record file that is read (they are a few hundred bytes)
MAX_RECORD_BYTES = 64 * 1024
RECORD_MODE = 0o644


def latch_path(ident):
    """The latch file of a device identity."""
    return paths.system_dir() / f"{ident}.trip"


def _read_json(path):
    """The JSON object in ``path``, or None if there is none; a symlink or an unreadable file is a UsageError."""
    try:
        fd = paths.open_read(path)
    except OSError as exc:                  # none yet is no record; anything else is the caller's to hear
        if isinstance(exc, FileNotFoundError):
            return None
        raise UsageError(f"{path}: cannot read it: {exc.strerror}") from None
    try:
        raw = os.read(fd, MAX_RECORD_BYTES)
        uid = os.fstat(fd).st_uid
    finally:
        os.close(fd)
    try:
        rec = json.loads(raw.decode("utf-8", "replace"))
    except ValueError:
        rec = None
    if not isinstance(rec, dict):
        rec = {"trip": "unknown (the record is unreadable)"}
    rec["_uid"] = uid
    return rec


def read_latch(ident):
    """The latch record of a device (a dict, its file's owner in ``_uid``), or None if no trip is latched.

    Raises
    ------
    UsageError
        For a symbolic link or something not a regular file at the latch path (refused: fails closed).
    """
    if os.path.lexists(paths.system_dir()):
        paths.check_dir(paths.system_dir())
    return _read_json(latch_path(ident))


def describe(rec):
    """One line: what tripped, when, the values, the capture file."""
    when = rec.get("time") or "?"
    vals = rec.get("values") or {}
    figures = ", ".join(f"{k} {v:.6g}" for k, v in vals.items() if isinstance(v, (int, float)))
    out = f"{rec.get('trip', '?')} at {when} (pid {rec.get('pid', '?')}, config {rec.get('config') or '?'}"
    if rec.get("trip_k") is not None:
        out += f", sample {rec['trip_k']}"
    if figures:
        out += f"; {figures}"
    if rec.get("trip_capture"):
        out += f"; capture {rec['trip_capture']}"
    return out + ")"


def clear_command(config_path):
    """The command that clears a latch, as the messages print it."""
    return "piezo-rt clear" + (f" --config {config_path}" if config_path else "")


def refuse_if_latched(ident, config_path=None):
    """Raise :class:`~piezo_rt.errors.TripLatched` (exit 4) if a trip is latched on the device."""
    rec = read_latch(ident)
    if rec is None:
        return
    raise TripLatched(f"device {ident} is latched after a safety trip: {describe(rec)}; look at it, then clear it "
                      f"with: {clear_command(config_path)}", rec)


def write_latch(ident, record):
    """Latch a trip on the device (exclusive create, 0644). Returns the latch's path, or None if one was there."""
    path = latch_path(ident)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, RECORD_MODE)
    except FileExistsError:
        log.warning("%s: a trip is latched already; it stays (the new one: %s)", path, describe(record))
        return None
    try:
        os.fchmod(fd, RECORD_MODE)
        os.write(fd, (json.dumps(record, indent=1, default=str) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    log.error("latched the trip on device %s (%s): %s", ident, path, describe(record))
    return str(path)


def clear_latch(ident):
    """Remove the device's latch; the record it held (None if none). Logged, and appended to the cleared log.

    Raises
    ------
    UsageError
        If the latch is another user's (only its owner or root may remove it from the sticky directory).
    """
    rec = read_latch(ident)
    if rec is None:
        return None
    try:
        os.unlink(latch_path(ident))
    except FileNotFoundError:
        return None
    except PermissionError:
        raise UsageError(f"{latch_path(ident)}: the trip was latched by uid {rec['_uid']}: only that user or root "
                         "may clear it") from None
    entry = dict(rec, device=ident, cleared_at=now(), cleared_by_uid=os.geteuid())
    log.warning("cleared the trip latched on device %s: %s", ident, describe(rec))
    try:
        fd = paths.open_file(paths.secure_dir(paths.state_dir()) / "trips-cleared.log",
                             os.O_WRONLY | os.O_APPEND | os.O_CREAT)
        try:
            os.write(fd, (json.dumps(entry, default=str) + "\n").encode())
        finally:
            os.close(fd)
    except (OSError, UsageError) as exc:
        log.warning("could not append to the cleared-trips log: %s", exc)
    return rec


def now():
    """Local time, ISO 8601 with the UTC offset (the records' ``time``)."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _replace(path, record):
    """Write ``record`` as JSON to ``path`` through a temporary file of ours and a rename."""
    tmp = f"{path}.tmp-{os.getpid()}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, RECORD_MODE)
    try:
        os.fchmod(fd, RECORD_MODE)
        os.write(fd, (json.dumps(record, indent=1, default=str) + "\n").encode())
    finally:
        os.close(fd)
    try:
        os.replace(tmp, path)
    except OSError:
        os.unlink(tmp)
        raise


def write_exit(ident, record):
    """Record how this daemon ended (``<identity>.exit-<uid>.json``, replacing the uid's last)."""
    _replace(paths.system_dir() / f"{ident}.exit-{os.geteuid()}.json", record)


def last_exit(ident=None, socket_path=None):
    """The newest exit record of the device (any uid's), or of the daemon of ``socket_path``; None if none."""
    base = paths.system_dir()
    try:
        names = os.listdir(base)
    except OSError:
        return None
    best = None
    for name in names:
        if ".exit-" not in name or not name.endswith(".json") or (ident and not name.startswith(f"{ident}.exit-")):
            continue
        try:
            rec = _read_json(base / name)
        except UsageError:
            continue
        if rec is None or name != f"{rec.get('device')}.exit-{rec['_uid']}.json":   # only the uid's own file counts
            continue
        if socket_path and rec.get("socket") != str(socket_path):
            continue
        if best is None or rec.get("ended_unix", 0) > best.get("ended_unix", 0):
            best = rec
    return best


# ---------------------------------------------------------------- the daemon's record for piezo-rt-zero
def daemon_record_path(config_path):
    """The state dir's record of the last daemon started with ``config_path``."""
    key = hashlib.sha256(os.path.realpath(os.fspath(config_path)).encode()).hexdigest()[:16]
    return paths.state_dir() / "daemons" / f"{key}.json"


def write_daemon_record(config_path, record):
    """Record the ``daq:`` section a daemon runs with (before it touches the device)."""
    path = daemon_record_path(config_path)
    paths.secure_dir(path.parent)
    _replace(path, dict(record, config=os.path.realpath(os.fspath(config_path))))


def read_daemon_record(config_path):
    """The last daemon's record for ``config_path`` (its ``daq`` section), or None."""
    try:
        rec = _read_json(daemon_record_path(config_path))
    except UsageError:
        return None
    if rec is None or rec.get("_uid") != os.geteuid() or rec.get("config") != os.path.realpath(config_path):
        return None
    return rec
