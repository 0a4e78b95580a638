"""The daemon's control socket: line-based JSON over a Unix stream socket, with peer credentials checked.

Protocol
--------
A Unix domain *stream* socket carrying line-based JSON: the client sends one
request object per line (UTF-8, terminated by ``\\n``, at most
:data:`MAX_LINE` bytes) and receives exactly one reply object per line.
Several requests may be sent over one connection.

A request must be a JSON object with a string ``"cmd"``; everything else in
it is up to the handler. Replies always carry ``"ok"``: ``{"ok": true, ...}``
on success, ``{"ok": false, "error": "<reason>"}`` on failure. Malformed
requests (invalid UTF-8, invalid JSON, not an object, missing or non-string
``cmd``, over-long line) are rejected by the server *before* the handler is
called, so they can never change daemon state. An over-long line is
discarded up to its newline and then answered, so the connection stays in
sync. Non-finite floats in replies (NaN, inf) are sent as ``null`` to keep
the replies strict JSON.

Access control
--------------
The socket file is created with ``mode`` (default ``0o660``) and, in
addition, every connection's peer credentials are checked with
``SO_PEERCRED`` (and ``SO_PEERGROUPS`` for supplementary groups where the
kernel supports it, Linux >= 4.13). See :func:`peer_allowed`. A refused peer
gets ``{"ok": false, "error": "permission denied: uid N not allowed"}`` and
the connection is closed.

Concurrency
-----------
Each connection is served by its own daemon thread, but handler calls are
serialised by a lock: the handler never runs concurrently with itself.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import socket
import stat
import struct
import threading
from typing import Callable, Iterable

from ..errors import UsageError

__all__ = [
    "MAX_LINE", "RequestError", "DaemonNotRunning", "ControlServer",
    "PeerCred", "peer_allowed", "get_peer_cred", "parse_request", "request",
]

log = logging.getLogger(__name__)

#: Maximum request/reply line length in bytes (newline excluded).
MAX_LINE = 64 * 1024

_UCRED = struct.Struct("3i")                    # struct ucred {pid, uid, gid}
_SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)   # Linux >= 4.13


class RequestError(UsageError):
    """A request the daemon refuses: a handler raises it to reply ``{"ok": false, "error": str(exc)}``."""


class DaemonNotRunning(UsageError, ConnectionError):
    """No daemon is listening on the control socket."""


class PeerCred(tuple):
    """Credentials of a connected peer: ``(pid, uid, gid, groups)``."""

    __slots__ = ()

    def __new__(cls, pid: int, uid: int, gid: int, groups: tuple = ()):
        return super().__new__(cls, (pid, uid, gid, tuple(groups)))

    pid = property(lambda self: self[0])
    uid = property(lambda self: self[1])
    gid = property(lambda self: self[2])
    groups = property(lambda self: self[3])


def get_peer_cred(sock: socket.socket) -> PeerCred:
    """Credentials of the process at the other end of a Unix socket.

    Parameters
    ----------
    sock : socket.socket
        A connected ``AF_UNIX`` socket.

    Returns
    -------
    PeerCred
        ``pid``, ``uid``, primary ``gid`` from ``SO_PEERCRED`` and the
        supplementary ``groups`` from ``SO_PEERGROUPS`` (empty if the kernel
        does not support it).
    """
    pid, uid, gid = _UCRED.unpack(
        sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size))
    groups: tuple = ()
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_PEERGROUPS, 4 * 256)
        groups = struct.unpack(f"{len(raw) // 4}I", raw[: len(raw) // 4 * 4])
    except OSError:
        pass
    return PeerCred(pid, uid, gid, groups)


def peer_allowed(uid: int, gids: Iterable[int], allowed_uids: Iterable[int] = (),
                 allowed_gids: Iterable[int] = (), own_uid: int | None = None) -> bool:
    """Decide whether a peer may use the control socket.

    Parameters
    ----------
    uid : int
        Peer's user id.
    gids : iterable of int
        Peer's primary gid and supplementary groups.
    allowed_uids, allowed_gids : iterable of int, optional
        Extra users / groups granted access.
    own_uid : int, optional
        The daemon's uid (default ``os.getuid()``).

    Returns
    -------
    bool
        ``True`` if ``uid == 0``, ``uid == own_uid``, ``uid`` is in
        ``allowed_uids`` or any of ``gids`` is in ``allowed_gids``.
    """
    if own_uid is None:
        own_uid = os.getuid()
    if uid == 0 or uid == own_uid or uid in set(allowed_uids):
        return True
    return bool(set(gids) & set(allowed_gids))


def _finite(obj):
    """Replace NaN/inf (not valid JSON) by None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _encode(obj: dict) -> bytes:
    """One strict-JSON line (NaN/inf become null)."""
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False)
    return text.encode("utf-8") + b"\n"


def parse_request(line: bytes) -> dict:
    """Validate one request line (newline stripped).

    Parameters
    ----------
    line : bytes

    Returns
    -------
    dict
        The request object.

    Raises
    ------
    RequestError
        With a clear reason if the line is not a valid request.
    """
    if len(line) > MAX_LINE:
        raise RequestError(f"request line exceeds {MAX_LINE} bytes")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError(f"request is not valid UTF-8 ({exc.reason} at byte {exc.start})")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestError(f"invalid JSON: {exc.msg} at column {exc.colno}")
    if not isinstance(obj, dict):
        raise RequestError(f"request must be a JSON object, got {type(obj).__name__}")
    if "cmd" not in obj:
        raise RequestError('request has no "cmd" field')
    if not isinstance(obj["cmd"], str):
        raise RequestError('"cmd" must be a string')
    return obj


class ControlServer:
    """Serve the line-based JSON control protocol on a Unix socket.

    Parameters
    ----------
    path : str or os.PathLike
        Socket path. A stale socket file (nobody listening) is replaced; a
        live one raises ``OSError(EADDRINUSE)``; a non-socket file at the
        path raises ``FileExistsError``.
    handler : callable
        ``handler(request: dict) -> dict`` (or ``None`` for ``{}``). Raise
        :class:`RequestError` to reply an error. ``"ok": true`` is added to
        the reply unless the handler set ``"ok"``.
    allowed_uids, allowed_gids : iterable of int, optional
        Extra users / groups allowed besides root and the daemon's own uid.
    mode : int, optional
        Permission bits of the socket file (default ``0o660``).
    idle_timeout_s : float or None, optional
        Close client connections idle this long (default 300 s).

    Notes
    -----
    ``close()`` removes the socket file only if it is still the one this
    server created (so it cannot delete a successor daemon's socket).
    """

    def __init__(self, path, handler: Callable[[dict], dict | None],
                 allowed_uids: Iterable[int] = (), allowed_gids: Iterable[int] = (),
                 mode: int = 0o660, idle_timeout_s: float | None = 300.0):
        self.path = os.fspath(path)
        self.handler = handler
        self.allowed_uids = frozenset(int(u) for u in allowed_uids)
        self.allowed_gids = frozenset(int(g) for g in allowed_gids)
        self.mode = mode
        self.idle_timeout_s = idle_timeout_s
        self._handler_lock = threading.Lock()
        self._conns: set[socket.socket] = set()
        self._conns_lock = threading.Lock()
        self._inflight = 0                      # requests between parse and reply sent
        self._inflight_cv = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closed = False

        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(self.path)
            os.chmod(self.path, mode)
            self._ino = os.stat(self.path).st_ino
            sock.listen(16)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        log.info("control socket listening on %s (mode %o)", self.path, mode)

    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise FileExistsError(errno.EEXIST,
                                  "refusing to replace non-socket file", self.path)
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(self.path)
        except (ConnectionRefusedError, FileNotFoundError):
            log.warning("removing stale control socket %s", self.path)
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            return
        finally:
            probe.close()
        raise OSError(errno.EADDRINUSE,
                      "another piezo-rt daemon is listening on the control socket",
                      self.path)

    # -- lifecycle ---------------------------------------------------------

    def start(self) -> "ControlServer":
        """Start serving in a daemon thread. Returns ``self``."""
        if self._thread is not None:
            raise RuntimeError("control server already started")
        self._thread = threading.Thread(target=self._accept_loop,
                                        name="control-accept", daemon=True)
        self._thread.start()
        return self

    def close(self, drain_s: float = 2.0) -> None:
        """Stop serving, let requests in progress send their reply (up to ``drain_s``),
        close all connections and remove the socket file."""
        if self._closed:
            return
        self._closed = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)   # wakes accept() on Linux
        except OSError:
            pass
        self._sock.close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._inflight_cv:
            self._inflight_cv.wait_for(lambda: self._inflight == 0, timeout=drain_s)
        with self._conns_lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        try:
            if os.stat(self.path).st_ino == self._ino:
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        log.info("control socket %s closed", self.path)

    def __enter__(self) -> "ControlServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- serving -------------------------------------------------------------

    def _accept_loop(self) -> None:
        while not self._closed:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                if self._closed:
                    return
                log.exception("control socket accept failed")
                continue
            threading.Thread(target=self._serve_conn, args=(conn,),
                             name="control-conn", daemon=True).start()

    def _serve_conn(self, conn: socket.socket) -> None:
        with self._conns_lock:
            self._conns.add(conn)
        try:
            with conn:
                cred = get_peer_cred(conn)
                if not peer_allowed(cred.uid, (cred.gid, *cred.groups),
                                    self.allowed_uids, self.allowed_gids):
                    log.warning("control: refused pid %d uid %d gid %d",
                                cred.pid, cred.uid, cred.gid)
                    conn.sendall(_encode({
                        "ok": False,
                        "error": f"permission denied: uid {cred.uid} not allowed"}))
                    return
                conn.settimeout(self.idle_timeout_s)
                self._serve_lines(conn)
        except (OSError, TimeoutError):
            pass   # client went away or idled out
        except Exception:
            log.exception("control connection failed")
        finally:
            with self._conns_lock:
                self._conns.discard(conn)

    def _serve_lines(self, conn: socket.socket) -> None:
        buf = bytearray()
        discarding = False               # inside an over-long line
        while True:
            nl = buf.find(b"\n")
            if nl < 0:
                if len(buf) > MAX_LINE:
                    # Drop the over-long line up to its newline, then answer,
                    # so the connection stays in sync and usable.
                    discarding = True
                    buf.clear()
                chunk = conn.recv(65536)
                if not chunk:
                    return                   # EOF; an unterminated tail is ignored
                buf += chunk
                continue
            line = bytes(buf[:nl]).rstrip(b"\r")
            del buf[: nl + 1]
            if discarding:
                discarding = False
                conn.sendall(_encode({"ok": False, "error":
                                      f"request line exceeds {MAX_LINE} bytes"}))
                continue
            if not line.strip():
                continue                     # tolerate blank keep-alive lines
            with self._inflight_cv:
                self._inflight += 1
            try:
                conn.sendall(self._reply(line))
            finally:
                with self._inflight_cv:
                    self._inflight -= 1
                    self._inflight_cv.notify_all()

    def _reply(self, line: bytes) -> bytes:
        try:
            req = parse_request(line)
        except RequestError as exc:
            return _encode({"ok": False, "error": str(exc)})
        try:
            with self._handler_lock:
                reply = self.handler(req)
            if reply is None:
                reply = {}
            if not isinstance(reply, dict):
                raise TypeError(f"handler returned {type(reply).__name__}, not dict")
            reply = dict(reply)
            reply.setdefault("ok", True)
            return _encode(reply)
        except RequestError as exc:
            return _encode({"ok": False, "error": str(exc)})
        except Exception as exc:
            log.exception("control handler failed on cmd %r", req.get("cmd"))
            return _encode({"ok": False,
                            "error": f"internal error: {type(exc).__name__}: {exc}"})


def request(path, obj: dict, timeout_s: float = 5.0) -> dict:
    """Send one request to the daemon and return its reply.

    Parameters
    ----------
    path : str or os.PathLike
        Control socket path.
    obj : dict
        Request object (must contain a string ``"cmd"`` to be accepted).
    timeout_s : float, optional
        Connect / reply timeout.

    Returns
    -------
    dict
        The reply object (check ``reply["ok"]``).

    Raises
    ------
    DaemonNotRunning
        If the socket does not exist or nobody is listening on it.
    PermissionError
        If the socket file's mode does not let this user connect.
    TimeoutError
        If no reply arrives within ``timeout_s``.
    ConnectionError
        If the daemon closes the connection without replying.
    """
    path = os.fspath(path)
    data = _encode(obj)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(path)
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise DaemonNotRunning(f"no piezo-rt daemon listening on {path}") from exc
        except PermissionError as exc:
            raise PermissionError(
                f"permission denied connecting to {path} (not in the daemon's group?)"
            ) from exc
        try:
            s.sendall(data)
            buf = bytearray()
            while b"\n" not in buf:
                chunk = s.recv(65536)
                if not chunk:
                    if buf:
                        break
                    raise ConnectionError(f"piezo-rt daemon on {path} closed the "
                                          "connection without replying")
                buf += chunk
        except socket.timeout as exc:
            raise TimeoutError(f"no reply from piezo-rt daemon on {path} within "
                               f"{timeout_s} s") from exc
    line = bytes(buf).split(b"\n", 1)[0]
    return json.loads(line.decode("utf-8"))
