"""The daemon's control socket: line-based JSON over a Unix stream socket, bounded, peer credentials checked both ways.

Protocol
--------
One request object per line (UTF-8, ``\\n``-terminated, at most :data:`MAX_LINE`
bytes), exactly one reply object per line, several requests per connection. A
request is a JSON object with a string ``"cmd"``; replies carry ``"ok"``:
``{"ok": true, ...}`` or ``{"ok": false, "error": "<reason>"}``. Malformed requests
(invalid UTF-8 or JSON, nested deeper than :data:`MAX_DEPTH`, an integer beyond
Python's ``int_max_str_digits``, not an object, no string ``cmd``, over-long line)
are answered by the server *before* the handler is called. An over-long line is
discarded up to its newline and answered (the connection stays in sync); past
:data:`MAX_DISCARD` bytes it is answered and the connection closed. NaN/inf in
replies are sent as ``null``.

Limits (every request is answered or its connection closed within a bounded time)
---------------------------------------------------------------------------------
``max_clients`` connections at once (one more is answered ``too many clients`` and
closed); a connection with no request in progress for ``idle_timeout_s`` is closed
(a slow sender too: the clock runs from its last reply); ``max_requests_per_s``
per connection (token bucket), more are answered with an error; a request still
queued for the handler after ``request_timeout_s`` is answered ``busy``. Per idle
connection the server keeps a socket and a few hundred bytes.

Subscriptions
-------------
A handler may return :class:`Subscribe` ``(reply, subscription)``: the server sends the
reply line, and from then on the connection carries the :class:`Subscription`'s binary
frames only (the telemetry stream, ``docs/stream.md``). Anything the client sends then is
read and discarded; its EOF ends the subscription. A subscription counts as a client
(``max_clients``), is never idle-closed, and holds a bounded queue: its producer pushes
frames from any thread, a full queue drops the oldest frame (counted, see
:meth:`Subscription.dropped`), and the io thread sends them as the socket takes them. After
:meth:`Subscription.end` and its last frame the server closes the connection.

Threads (three, whatever the number of connections)
---------------------------------------------------
``control-io``: one ``selectors`` loop over non-blocking sockets: accepts, checks
credentials, reads, validates, writes, enforces the limits. It never calls the
handler. ``control-handler``: calls ``handler(request)`` one request at a time
(serialised). ``control-wait``: a handler that must wait (``stop`` waits for the
ramp to 0 V) returns :class:`Deferred`; its wait runs here, so ``status`` keeps
being answered meanwhile.

Access control
--------------
The server: socket file ``mode`` (0660) and ``group``, in a checked directory
(:func:`piezo_rt.paths.check_dir`), and ``SO_PEERCRED``/``SO_PEERGROUPS`` of every
connection (:func:`peer_allowed`). The client (:func:`request`) believes a server
only if its ``SO_PEERCRED`` uid is root, ours or trusted (:func:`daemon_trusted`),
and checks that before it sends anything; :class:`Connection` keeps one checked
connection for several requests or a subscription.
"""

from __future__ import annotations

import collections
import errno
import grp
import json
import logging
import math
import os
import pwd
import re
import selectors
import socket
import stat
import struct
import sys
import threading
import time
from typing import Callable, Iterable

from .. import paths
from ..errors import ConfigError, UsageError

__all__ = [
    "MAX_LINE", "MAX_DEPTH", "MAX_DISCARD", "RequestError", "ClientError", "DaemonNotRunning",
    "SocketPermissionError", "SocketBusy", "UntrustedDaemon", "NoReply", "Deferred", "Subscribe", "Subscription",
    "ControlServer", "Connection", "PeerCred", "peer_allowed", "daemon_trusted", "get_peer_cred", "parse_request",
    "request", "resolve_users", "resolve_groups", "refusal",
]

log = logging.getLogger(__name__)

#: Maximum request/reply line length in bytes (newline excluded).
MAX_LINE = 64 * 1024
#: Deepest nesting of arrays/objects in a request.
MAX_DEPTH = 32
#: Bytes of one over-long line discarded before the server answers and closes.
MAX_DISCARD = 16 * MAX_LINE
#: Longest reply line the client reads.
MAX_REPLY = 16 * MAX_LINE
#: Pending connections the kernel queues for the server.
LISTEN_BACKLOG = 64
#: Client: attempts to connect while the listen backlog is full, backoff doubling from 20 ms.
CONNECT_ATTEMPTS = 6

_UCRED = struct.Struct("3i")                    # struct ucred {pid, uid, gid}
_SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)   # Linux >= 4.13
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\[\s\S])*(?:"|\\?\Z)')   # always matches at a quote: linear
_NOT_BRACKET = bytes(b for b in range(256) if b not in b"[]{}")
_LEADING_WS = re.compile(rb"[ \t\r\n]*")
_SUB_CHUNK = 1 << 18          # bytes of a subscription's frames moved into its output at a time
_IO_STACK = 1 << 20            # the io thread (no handler code) needs little stack; mlockall locks all of it
_stack_lock = threading.Lock()


class RequestError(UsageError):
    """A request the daemon refuses: a handler raises it to reply ``{"ok": false, "error": str(exc)}``.

    ``key`` (the dotted config key refused) and ``allowed`` (what it must be, e.g. ``"must be in [0, 20]
    (V)"``) go into the reply too when given; :func:`refusal` rebuilds the exception on the client side.
    """

    def __init__(self, message, key: str | None = None, allowed: str | None = None):
        super().__init__(message)
        self.key, self.allowed = key, allowed


def refusal(reply: dict) -> RequestError:
    """The :class:`RequestError` of an ``{"ok": false, ...}`` reply (its ``error``, ``key`` and ``allowed``)."""
    return RequestError(str(reply.get("error", "request failed")), key=reply.get("key"), allowed=reply.get("allowed"))


class ClientError(UsageError):
    """:func:`request` could not get a reply it may believe (one line, exit 2)."""


class DaemonNotRunning(ClientError, ConnectionError):
    """No daemon is listening on the control socket."""


class SocketPermissionError(ClientError, PermissionError):
    """The socket file's permissions do not let this user connect."""


class SocketBusy(ClientError, ConnectionError):
    """The listen backlog stayed full: the daemon accepts no connections."""


class UntrustedDaemon(ClientError):
    """The socket is served by a process of a uid the client does not trust."""


class NoReply(ClientError, TimeoutError):
    """The daemon did not reply (in time, or at all, or with a valid line)."""


class Deferred:
    """A handler's reply computed later on the ``control-wait`` thread: ``return Deferred(fn)``.

    ``fn() -> dict`` (or ``None``; may raise :class:`RequestError`) should only
    wait and read: it runs outside the handler's serialisation.
    """

    __slots__ = ("fn",)

    def __init__(self, fn: Callable[[], dict | None]):
        self.fn = fn


class Subscription:
    """A bounded queue of binary frames the server sends on a subscribed connection (see the module docstring).

    Producer side (any thread): :meth:`push`, :meth:`end`. The io thread: :meth:`pop`. Subclasses may
    override :meth:`encode` (the bytes of an item, built when it is sent: e.g. a header carrying the
    drop count so far) and :meth:`on_drop` (called, under the lock, for each item dropped from a full queue).

    Parameters
    ----------
    max_items : int
        Items queued at most; pushing one more drops the oldest.
    """

    def __init__(self, max_items: int):
        self.max_items = max(1, int(max_items))
        self._q: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._wake: Callable[[], None] | None = None
        self.dropped = 0                  # items dropped from a full queue
        self.closed = False               # the connection is gone (the producer may stop)
        self.ended = False                # no more items will come: close after the last one

    def attach(self, wake: Callable[[], None]) -> None:
        """Called by the server once the reply is out: ``wake()`` makes its io thread look at the queue."""
        self._wake = wake
        wake()

    def push(self, item) -> bool:
        """Queue ``item`` (dropping the oldest if full); False once the connection is gone."""
        with self._lock:
            if self.closed:
                return False
            if len(self._q) >= self.max_items:
                self.on_drop(self._q.popleft())
                self.dropped += 1
            self._q.append(item)
            first = len(self._q) == 1
        if first and self._wake is not None:
            self._wake()
        return True

    def end(self) -> None:
        """No more items: the server closes the connection once the queue is sent."""
        self.ended = True
        if self._wake is not None:
            self._wake()

    def pending(self) -> bool:
        return bool(self._q)

    def pop(self) -> bytes | None:
        """The next frame's bytes, or None (io thread)."""
        with self._lock:
            if not self._q:
                return None
            item = self._q.popleft()
            return self.encode(item)

    def encode(self, item) -> bytes:
        return bytes(item)

    def on_drop(self, item) -> None:
        pass

    def close(self) -> None:
        """The connection is gone (server side); the queue is released."""
        with self._lock:
            self.closed = True
            self._q.clear()


class Subscribe:
    """A handler's reply that turns the connection into a subscription: ``return Subscribe(reply, sub)``."""

    __slots__ = ("reply", "subscription")

    def __init__(self, reply: dict, subscription: Subscription):
        self.reply, self.subscription = reply, subscription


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
        ``pid``, ``uid``, primary ``gid`` from ``SO_PEERCRED`` (for a client: those
        of the server when it called ``listen``) and the supplementary ``groups``
        from ``SO_PEERGROUPS`` (empty if the kernel does not support it).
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


def daemon_trusted(uid: int, trusted_uids: Iterable[int] = (), own_uid: int | None = None) -> bool:
    """Whether the client may believe a server running as ``uid``: root, ours (``os.geteuid()``) or trusted."""
    if own_uid is None:
        own_uid = os.geteuid()
    return uid == 0 or uid == own_uid or uid in set(trusted_uids)


def resolve_users(names: Iterable[str], key: str = "daemon.allowed_users", strict: bool = True) -> tuple:
    """Uids of user names; an unknown name is a :class:`ConfigError` naming ``key`` (skipped unless ``strict``)."""
    out = []
    for i, name in enumerate(names):
        try:
            out.append(pwd.getpwnam(name).pw_uid)
        except KeyError:
            if strict:
                raise ConfigError(f"{key}[{i}]: {name!r} is not allowed: no such user on this machine") from None
    return tuple(out)


def resolve_groups(names: Iterable[str], key: str = "daemon.allowed_groups") -> tuple:
    """Gids of group names; an unknown name is a :class:`ConfigError` naming ``key``."""
    out = []
    for i, name in enumerate(names):
        try:
            out.append(grp.getgrnam(name).gr_gid)
        except KeyError:
            raise ConfigError(f"{key}[{i}]: {name!r} is not allowed: no such group on this machine "
                              "(create it, e.g. with systemd/piezo-rt.sysusers)") from None
    return tuple(out)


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


def _error(text: str) -> bytes:
    return _encode({"ok": False, "error": text})


def _too_deep(line: bytes, limit: int = MAX_DEPTH) -> bool:
    """Whether arrays/objects in ``line`` nest deeper than ``limit`` (brackets in strings ignored); linear time."""
    if line.count(b"[") + line.count(b"{") <= limit:
        return False
    depth = 0
    for b in _JSON_STRING.sub(b"", line).translate(None, _NOT_BRACKET):
        if b == 0x5B or b == 0x7B:                 # [ {
            depth += 1
            if depth > limit:
                return True
        else:
            depth -= 1
    return False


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
    if _too_deep(line):
        raise RequestError(f"bad request: arrays/objects nested deeper than {MAX_DEPTH}")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestError(f"invalid JSON: {exc.msg} at column {exc.colno}")
    except ValueError:          # an integer beyond int_max_str_digits
        raise RequestError(f"bad request: an integer of more than {sys.get_int_max_str_digits()} digits")
    except RecursionError:      # not reached after _too_deep; kept as a guard
        raise RequestError(f"bad request: arrays/objects nested deeper than {MAX_DEPTH}")
    if not isinstance(obj, dict):
        raise RequestError(f"request must be a JSON object, got {type(obj).__name__}")
    if "cmd" not in obj:
        raise RequestError('request has no "cmd" field')
    if not isinstance(obj["cmd"], str):
        raise RequestError('"cmd" must be a string')
    return obj


def _start_thread(target, name: str, stack_size: int | None = None) -> threading.Thread:
    t = threading.Thread(target=target, name=name, daemon=True)
    if stack_size is None:
        t.start()
        return t
    with _stack_lock:                  # threading.stack_size is process-wide: set it for this start only
        old = threading.stack_size(stack_size)
        try:
            t.start()
        finally:
            threading.stack_size(old)
    return t


class _Job:
    __slots__ = ("conn", "req", "fn", "t")

    def __init__(self, conn, req, t):
        self.conn, self.req, self.fn, self.t = conn, req, None, t


class _Lane:
    """One worker thread running jobs in order; the io thread may take back jobs not yet started."""

    def __init__(self, name: str, run: Callable[[_Job], None], stack_size: int | None = None):
        self.name, self._run, self._stack = name, run, stack_size
        self._q: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._stopped = False
        self.current: _Job | None = None
        self.thread: threading.Thread | None = None

    def start(self) -> None:
        self.thread = _start_thread(self._loop, self.name, self._stack)

    def submit(self, job: _Job) -> None:
        with self._cv:
            self._q.append(job)
            self._cv.notify()

    def take_stale(self, t_before: float) -> list:
        """Queued jobs submitted before ``t_before``, removed (oldest first: the queue is in order)."""
        out = []
        with self._cv:
            while self._q and self._q[0].t < t_before:
                out.append(self._q.popleft())
        return out

    def take_all(self) -> list:
        with self._cv:
            out = list(self._q)
            self._q.clear()
        return out

    def oldest(self) -> float | None:
        with self._cv:
            return self._q[0].t if self._q else None

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify()

    def _loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._q or self._stopped)
                if self._stopped:
                    return
                job = self.current = self._q.popleft()
            try:
                self._run(job)
            except Exception:  # noqa: BLE001 - the lane must survive; _run answers its own errors
                log.exception("control %s failed", self.name)
            finally:
                self.current = job = None          # keep no request alive while waiting


class _Conn:
    """One client connection; touched by the io thread only."""

    __slots__ = ("sock", "cred", "inbuf", "out", "busy", "eof", "closing", "closed", "discarded",
                 "t_idle", "tokens", "t_tokens", "events", "sub")

    def __init__(self, sock, cred, now, burst):
        self.sock, self.cred = sock, cred
        self.inbuf, self.out = bytearray(), bytearray()
        self.busy = self.eof = self.closing = self.closed = False
        self.discarded = None            # bytes of an over-long line dropped so far, None when not discarding
        self.t_idle = self.t_tokens = now
        self.tokens = burst
        self.events = 0
        self.sub: Subscription | None = None       # a subscribed connection sends only its frames

    def take_token(self, now, rate):
        self.tokens = min(rate, self.tokens + (now - self.t_tokens) * rate)
        self.t_tokens = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class ControlServer:
    """Serve the line-based JSON control protocol on a Unix socket (see the module docstring).

    Parameters
    ----------
    path : str or os.PathLike
        Socket path, in a directory :func:`piezo_rt.paths.check_dir` accepts. A
        stale socket file (nobody listening) is replaced; a live one raises
        ``OSError(EADDRINUSE)``; a non-socket file raises ``FileExistsError``.
    handler : callable
        ``handler(request: dict) -> dict | None | Deferred``, called one request at
        a time on one thread. Raise :class:`RequestError` to reply an error.
        ``"ok": true`` is added unless the reply sets ``"ok"``.
    allowed_uids, allowed_gids : iterable of int, optional
        Extra users / groups allowed besides root and the daemon's own uid.
    mode : int, optional
        Permission bits of the socket file (default ``0o660``).
    group : int, optional
        Group of the socket file (we must be root or a member), so that members
        may connect; default: our primary group.
    max_clients : int, optional
        Connections at once (default 16).
    idle_timeout_s : float or None, optional
        Close a connection with no request in progress this long after its last
        reply (default 10 s; ``None``: never).
    request_timeout_s : float, optional
        Answer ``busy`` to a request still queued for the handler after this long.
    max_requests_per_s : float, optional
        Requests per connection per second (burst as many); more are answered
        with an error.

    Notes
    -----
    ``close()`` removes the socket file only if it is still the one this
    server created (so it cannot delete a successor daemon's socket).
    """

    def __init__(self, path, handler: Callable[[dict], dict | None],
                 allowed_uids: Iterable[int] = (), allowed_gids: Iterable[int] = (),
                 mode: int = 0o660, group: int | None = None, max_clients: int = 16,
                 idle_timeout_s: float | None = 10.0, request_timeout_s: float = 10.0,
                 max_requests_per_s: float = 50.0):
        self.path = os.fspath(path)
        self.handler = handler
        self.allowed_uids = frozenset(int(u) for u in allowed_uids)
        self.allowed_gids = frozenset(int(g) for g in allowed_gids)
        self.mode, self.group = mode, group
        self.max_clients = int(max_clients)
        self.idle_timeout_s = idle_timeout_s
        self.request_timeout_s = float(request_timeout_s)
        self.rate = float(max_requests_per_s)
        self._conns: set[_Conn] = set()
        self._subs: set[_Conn] = set()          # the subscribed ones among them
        self._done: collections.deque = collections.deque()      # (job, reply bytes) from the lanes
        self._handler_lane = _Lane("control-handler", self._run_handler)
        self._wait_lane = _Lane("control-wait", self._run_deferred)     # daemon code: the default stack
        self._thread: threading.Thread | None = None
        self._closed = False               # close() was called
        self._closing = False              # the io thread is draining
        self._drain_deadline = 0.0
        self._rbuf = bytearray(65536)
        self._rview = memoryview(self._rbuf)
        self._refusals, self._t_refusal_log = 0, -math.inf
        self._accept_paused_until = None

        paths.check_dir(os.path.dirname(os.path.abspath(self.path)))
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        bound = False
        try:
            sock.bind(self.path)
            bound = True
            try:
                if group is not None:
                    os.chown(self.path, -1, group)
                os.chmod(self.path, mode)
            except PermissionError as exc:
                raise UsageError(f"{self.path}: cannot give the control socket group {group}: {exc.strerror} "
                                 f"(the daemon, uid {os.geteuid()}, must be root or a member of the group)") from None
            self._ino = os.stat(self.path).st_ino
            sock.listen(LISTEN_BACKLOG)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            if bound:
                os.unlink(self.path)
            raise
        self._sock = sock
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        log.info("control socket listening on %s (mode %o%s)", self.path, mode,
                 "" if group is None else f", group {group}")

    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise FileExistsError(errno.EEXIST,
                                  "refusing to replace non-socket file", self.path)
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(self.path)
        except (ConnectionRefusedError, FileNotFoundError):
            log.warning("removing stale control socket %s", self.path)
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            return
        except OSError:
            pass                               # live but not accepting (backlog full): not ours to remove
        finally:
            probe.close()
        raise OSError(errno.EADDRINUSE,
                      "another piezo-rt daemon is listening on the control socket",
                      self.path)

    # -- lifecycle ---------------------------------------------------------

    @property
    def clients(self) -> int:
        """Connections currently open (subscriptions included)."""
        return len(self._conns)

    @property
    def subscribers(self) -> int:
        """Subscribed connections currently open."""
        return len(self._subs)

    def start(self) -> "ControlServer":
        """Start the io, handler and wait threads. Returns ``self``."""
        if self._thread is not None:
            raise RuntimeError("control server already started")
        self._sel.register(self._sock, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._handler_lane.start()
        self._wait_lane.start()
        self._thread = _start_thread(self._serve, "control-io", _IO_STACK)
        return self

    def close(self, drain_s: float = 2.0) -> None:
        """Stop accepting, let requests in progress send their reply (up to ``drain_s``),
        close all connections and remove the socket file."""
        if self._closed:
            return
        self._closed = True
        if self._thread is None:
            self._sock.close()
            self._close_io()
        else:
            self._drain_deadline = time.monotonic() + drain_s
            self._wake()
            self._thread.join(timeout=drain_s + 5.0)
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

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass                        # full (a wake-up is pending anyway) or closed

    def _close_io(self) -> None:
        self._handler_lane.stop()
        self._wait_lane.stop()
        for s in (self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    # -- the io thread -----------------------------------------------------

    def _serve(self) -> None:
        try:
            while True:
                now = time.monotonic()
                if self._closed and not self._closing:
                    self._begin_drain()
                if self._closing and (now >= self._drain_deadline or
                                      not any(c.busy or c.out or (c.sub is not None and c.sub.pending())
                                              for c in self._conns)):
                    return
                for key, mask in self._sel.select(self._timeout(now)):
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        try:
                            self._wake_r.recv(4096)
                        except OSError:
                            pass
                        for conn in list(self._subs):      # a producer queued frames, or ended
                            self._after_io(conn)
                    else:
                        conn = key.data
                        if mask & selectors.EVENT_WRITE:
                            self._flush(conn)
                        if mask & selectors.EVENT_READ and not conn.closed:
                            self._read(conn)
                        self._after_io(conn)
                self._collect()
                self._expire(time.monotonic())
        except Exception:  # noqa: BLE001 - logged; close() still cleans up
            log.exception("control socket server failed")
        finally:
            for conn in list(self._conns):
                self._drop(conn)
            self._sock.close()
            self._close_io()

    def _begin_drain(self) -> None:
        self._closing = True
        if self._accept_paused_until is None:
            self._sel.unregister(self._sock)
        self._sock.close()                     # new connections are refused from now on
        for job in self._handler_lane.take_all():
            job.conn.busy = False
            self._reply_now(job.conn, _error("the daemon is shutting down"))
        for conn in list(self._conns):
            self._after_io(conn)

    def _timeout(self, now: float) -> float:
        t = now + 1.0
        if self.idle_timeout_s is not None:
            for c in self._conns:
                if not c.busy and c.sub is None:
                    t = min(t, c.t_idle + self.idle_timeout_s)
        oldest = self._handler_lane.oldest()
        if oldest is not None:
            t = min(t, oldest + self.request_timeout_s)
        if self._closing:
            t = min(t, self._drain_deadline)
        if self._accept_paused_until is not None:
            t = min(t, self._accept_paused_until)
        return max(0.0, t - now)

    def _refuse(self, sock: socket.socket, cred: PeerCred, reason: str) -> None:
        try:
            sock.send(_error(reason))           # an empty send buffer takes this whole
        except OSError:
            pass
        sock.close()
        self._refusals += 1
        now = time.monotonic()
        if now - self._t_refusal_log >= 5.0:    # a flood of connections must not flood the log
            log.warning("control: refused pid %d uid %d: %s (%d refusals)", cred.pid, cred.uid, reason,
                        self._refusals)
            self._t_refusal_log, self._refusals = now, 0

    def _accept(self) -> None:
        for _ in range(64):                     # then let the other sockets have their turn
            try:
                sock, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    log.warning("control socket: accept failed: %s; pausing accepts for 0.1 s", exc.strerror)
                    self._sel.unregister(self._sock)
                    self._accept_paused_until = time.monotonic() + 0.1
                return
            sock.setblocking(False)
            try:
                cred = get_peer_cred(sock)
            except OSError:
                sock.close()
                continue
            if not peer_allowed(cred.uid, (cred.gid, *cred.groups), self.allowed_uids, self.allowed_gids):
                self._refuse(sock, cred, f"permission denied: uid {cred.uid} not allowed")
            elif len(self._conns) >= self.max_clients:
                self._refuse(sock, cred, f"too many clients: at most {self.max_clients} connections at once "
                                         "(daemon.max_clients); try again")
            else:
                conn = _Conn(sock, cred, time.monotonic(), self.rate)
                self._conns.add(conn)
                self._update(conn)

    def _read(self, conn: _Conn) -> None:
        try:
            n = conn.sock.recv_into(self._rbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if n == 0:
            conn.eof = True
            return
        if conn.sub is not None:
            return                              # a subscriber has nothing to say: read and discarded
        if conn.discarded is None:
            conn.inbuf += self._rview[:n]
            return
        nl = self._rbuf.find(b"\n", 0, n)
        if nl < 0:
            conn.discarded += n
            if conn.discarded > MAX_DISCARD:
                conn.closing = True
                self._reply_now(conn, _error(f"request line exceeds {MAX_LINE} bytes (more than {MAX_DISCARD} "
                                             "without a newline: closing the connection)"))
            return
        conn.discarded = None
        conn.inbuf += self._rview[nl + 1:n]
        self._reply_now(conn, _error(f"request line exceeds {MAX_LINE} bytes"))

    def _process(self, conn: _Conn) -> None:
        """Dispatch or answer the complete lines of the buffer while nothing is in progress."""
        if conn.sub is not None:
            sub = conn.sub
            if conn.eof or conn.closing or (sub.ended and not sub.pending() and not conn.out):
                self._drop(conn)                # unsubscribed (EOF), or the stream is over and sent
            elif self._closing and not sub.pending() and not conn.out:
                self._drop(conn)
            return
        while not (conn.closed or conn.busy or conn.out):
            if conn.closing or self._closing:
                self._drop(conn)
                return
            if conn.discarded is not None:
                return
            skip = _LEADING_WS.match(conn.inbuf).end()         # blank keep-alive lines
            if skip:
                del conn.inbuf[:skip]
            nl = conn.inbuf.find(b"\n")
            if nl < 0:
                if len(conn.inbuf) > MAX_LINE:      # drop the over-long line up to its newline, then answer
                    conn.discarded = len(conn.inbuf)
                    conn.inbuf = bytearray()
                elif conn.eof:
                    self._drop(conn)                # EOF: an unterminated tail is ignored
                elif not conn.inbuf:
                    conn.inbuf = bytearray()        # give back the memory of a long request
                return
            line = bytes(conn.inbuf[:nl]).rstrip(b"\r")
            del conn.inbuf[: nl + 1]
            now = time.monotonic()
            if not conn.take_token(now, self.rate):
                self._reply_now(conn, _error(f"too many requests: at most {self.rate:g} per second per "
                                             "connection (daemon.max_requests_per_s)"))
                continue
            try:
                req = parse_request(line)
            except RequestError as exc:
                self._reply_now(conn, _error(str(exc)))
                continue
            conn.busy = True
            self._handler_lane.submit(_Job(conn, req, now))

    def _reply_now(self, conn: _Conn, data: bytes) -> None:
        conn.out += data
        self._flush(conn)

    def _flush(self, conn: _Conn) -> None:
        while not conn.closed:
            if conn.sub is not None and len(conn.out) < _SUB_CHUNK:
                self._refill(conn)
            if not conn.out:
                return
            try:
                n = conn.sock.send(conn.out)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(conn)
                return
            del conn.out[:n]
            if not conn.out:
                conn.out = bytearray()
                conn.t_idle = time.monotonic()
            if conn.sub is None or n == 0:
                return

    @staticmethod
    def _refill(conn: _Conn) -> None:
        """Move a subscription's frames into the connection's output, up to about _SUB_CHUNK bytes."""
        while len(conn.out) < _SUB_CHUNK:
            frame = conn.sub.pop()
            if frame is None:
                return
            conn.out += frame

    def _after_io(self, conn: _Conn) -> None:
        if not conn.closed and not conn.out:
            self._process(conn)
        if not conn.closed:
            self._update(conn)

    def _update(self, conn: _Conn) -> None:
        if conn.sub is not None:
            reading = not conn.eof
            writing = bool(conn.out) or conn.sub.pending()
        else:
            reading = not (conn.eof or conn.closing or self._closing) and \
                (conn.discarded is not None or len(conn.inbuf) <= MAX_LINE)
            writing = bool(conn.out)
        events = (selectors.EVENT_READ if reading else 0) | (selectors.EVENT_WRITE if writing else 0)
        if events == conn.events:
            return
        if not conn.events:
            self._sel.register(conn.sock, events, conn)
        elif not events:
            self._sel.unregister(conn.sock)
        else:
            self._sel.modify(conn.sock, events, conn)
        conn.events = events

    def _drop(self, conn: _Conn) -> None:
        if conn.closed:
            return
        conn.closed = True
        if conn.events:
            self._sel.unregister(conn.sock)
            conn.events = 0
        conn.sock.close()
        self._conns.discard(conn)
        if conn.sub is not None:
            self._subs.discard(conn)
            conn.sub.close()

    def _collect(self) -> None:
        while self._done:
            job, data, sub = self._done.popleft()
            conn = job.conn
            conn.busy = False
            if conn.closed or self._closing:
                if sub is not None:
                    sub.close()
                if conn.closed:
                    continue
            elif sub is not None:
                conn.sub = sub
                conn.inbuf = bytearray()
                self._subs.add(conn)
            self._reply_now(conn, data)
            if conn.sub is not None and not conn.closed:
                conn.sub.attach(self._wake)
            if not conn.closed:
                self._after_io(conn)

    def _expire(self, now: float) -> None:
        for job in self._handler_lane.take_stale(now - self.request_timeout_s):
            job.conn.busy = False
            running = self._handler_lane.current
            what = f" (running {running.req.get('cmd')!r})" if running is not None else ""
            self._reply_now(job.conn, _error(f"daemon busy: the request waited {self.request_timeout_s:g} s for "
                                             f"the handler{what}; try again"))
            self._after_io(job.conn)
        if self.idle_timeout_s is not None:
            for conn in [c for c in self._conns
                         if not c.busy and c.sub is None and now - c.t_idle >= self.idle_timeout_s]:
                self._drop(conn)
        if self._accept_paused_until is not None and now >= self._accept_paused_until and not self._closing:
            self._accept_paused_until = None
            self._sel.register(self._sock, selectors.EVENT_READ, "listen")

    # -- the handler and wait threads --------------------------------------

    def _post(self, job: _Job, data: bytes, sub: Subscription | None = None) -> None:
        self._done.append((job, data, sub))
        self._wake()

    def _run_handler(self, job: _Job) -> None:
        try:
            reply = self.handler(job.req)
        except Exception as exc:  # noqa: BLE001 - every request gets a reply
            self._post(job, self._failure(job, exc))
            return
        if isinstance(reply, Deferred):
            job.fn = reply.fn
            self._wait_lane.submit(job)
            return
        if isinstance(reply, Subscribe):
            data = self._finish(job, {"ok": True, **(reply.reply or {})})
            ok = data.startswith(b'{"ok":true')
            self._post(job, data, reply.subscription if ok else None)
            if not ok:
                reply.subscription.close()
            return
        self._post(job, self._finish(job, reply))

    def _run_deferred(self, job: _Job) -> None:
        try:
            reply = job.fn()
        except Exception as exc:  # noqa: BLE001
            self._post(job, self._failure(job, exc))
            return
        self._post(job, self._finish(job, reply))

    def _finish(self, job: _Job, reply) -> bytes:
        try:
            if reply is None:
                reply = {}
            if not isinstance(reply, dict):
                raise TypeError(f"handler returned {type(reply).__name__}, not dict")
            reply = dict(reply)
            reply.setdefault("ok", True)
            return _encode(reply)
        except Exception as exc:  # noqa: BLE001
            return self._failure(job, exc)

    @staticmethod
    def _failure(job: _Job, exc: Exception) -> bytes:
        if isinstance(exc, RequestError):
            out = {"ok": False, "error": str(exc)}
            if exc.key is not None:
                out["key"] = exc.key
            if exc.allowed is not None:
                out["allowed"] = exc.allowed
            return _encode(out)
        log.error("control handler failed on cmd %r", job.req.get("cmd"), exc_info=exc)
        return _error(f"internal error: {type(exc).__name__}: {exc}")


# -- the client ------------------------------------------------------------------

def _connect(path: str, deadline: float) -> socket.socket:
    wait = 0.02
    for _ in range(CONNECT_ATTEMPTS):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(max(deadline - time.monotonic(), 0.001))
        try:
            s.connect(path)
            return s
        except BlockingIOError:             # EAGAIN: the listen backlog is full
            s.close()
        except (FileNotFoundError, ConnectionRefusedError):
            s.close()
            raise DaemonNotRunning(f"no piezo-rt daemon listening on {path}") from None
        except PermissionError:
            s.close()
            raise SocketPermissionError(f"permission denied connecting to {path} (not in the daemon's group, "
                                        "daemon.allowed_groups?)") from None
        except TimeoutError:
            s.close()
            raise NoReply(f"the piezo-rt daemon on {path} did not accept the connection in time") from None
        except OSError as exc:
            s.close()
            raise ClientError(f"cannot connect to {path}: {exc.strerror or exc}") from None
        if time.monotonic() + wait > deadline:
            break
        time.sleep(wait)
        wait *= 2
    raise SocketBusy(f"the control socket {path} accepts no connections (its listen backlog stayed full): "
                     "the daemon is overloaded or hung")


class Connection:
    """One connection to the daemon, its server's credentials checked once: several requests, or a subscription.

    Parameters
    ----------
    path : str or os.PathLike
        Control socket path.
    timeout_s : float, optional
        Bound on connecting.
    trusted_uids : iterable of int, optional
        Uids of a daemon we believe besides root and our own (as :func:`request`).

    Raises
    ------
    ClientError
        As :func:`request`: :class:`DaemonNotRunning`, :class:`SocketPermissionError`, :class:`SocketBusy`,
        :class:`UntrustedDaemon` (nothing is sent), :class:`NoReply`.
    """

    def __init__(self, path, timeout_s: float = 5.0, trusted_uids: Iterable[int] = ()):
        self.path = os.fspath(path)
        self.sock = _connect(self.path, time.monotonic() + timeout_s)
        try:
            cred = get_peer_cred(self.sock)
            if not daemon_trusted(cred.uid, trusted_uids):
                raise UntrustedDaemon(f"refusing the control socket {self.path}: it is served by uid {cred.uid} (pid "
                                      f"{cred.pid}), not by root, by us (uid {os.geteuid()}) or by "
                                      "daemon.allowed_uids/allowed_users")
        except BaseException:
            self.sock.close()
            raise
        self.peer = cred
        self._buf = bytearray()

    def call(self, obj: dict, timeout_s: float = 5.0) -> dict:
        """Send one request and return its reply object (check ``reply["ok"]``); ``timeout_s`` bounds both."""
        deadline = time.monotonic() + timeout_s
        try:
            self.sock.settimeout(max(deadline - time.monotonic(), 0.001))
            self.sock.sendall(_encode(obj))
        except TimeoutError:
            raise NoReply(f"the piezo-rt daemon on {self.path} did not take the request within {timeout_s:g} s") \
                from None
        except OSError:
            pass                         # it may have answered and closed (a refusal): read that
        line = self._line(deadline, timeout_s)
        try:
            reply = json.loads(line.decode("utf-8"))
        except ValueError:
            raise NoReply(f"the piezo-rt daemon on {self.path} sent an invalid reply") from None
        if not isinstance(reply, dict):
            raise NoReply(f"the piezo-rt daemon on {self.path} sent a reply that is not an object")
        return reply

    def _recv(self, deadline: float, what: str, timeout_s: float) -> bytes:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise NoReply(f"no {what} from the piezo-rt daemon on {self.path} within {timeout_s:g} s")
            self.sock.settimeout(remaining)
            try:
                return self.sock.recv(1 << 18)
            except TimeoutError:
                continue
            except ConnectionResetError:
                return b""

    def _line(self, deadline: float, timeout_s: float) -> bytes:
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[:nl + 1]
                return line
            if len(self._buf) > MAX_REPLY:
                raise NoReply(f"the reply of the piezo-rt daemon on {self.path} exceeds {MAX_REPLY} bytes")
            chunk = self._recv(deadline, "reply", timeout_s)
            if not chunk:
                raise NoReply(f"the piezo-rt daemon on {self.path} closed the connection without replying")
            self._buf += chunk

    def read_exact(self, n: int, timeout_s: float = 5.0) -> bytes | None:
        """The next ``n`` bytes of a subscription; None if the daemon closed the connection before the first.

        Raises :class:`NoReply` on a timeout or a connection closed within the ``n`` bytes.
        """
        deadline = time.monotonic() + timeout_s
        while len(self._buf) < n:
            chunk = self._recv(deadline, "data", timeout_s)
            if not chunk:
                if not self._buf:
                    return None
                raise NoReply(f"the piezo-rt daemon on {self.path} closed the connection within a frame")
            self._buf += chunk
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "Connection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def request(path, obj: dict, timeout_s: float = 5.0, trusted_uids: Iterable[int] = ()) -> dict:
    """Send one request to the daemon and return its reply, if the daemon is one we trust.

    Parameters
    ----------
    path : str or os.PathLike
        Control socket path.
    obj : dict
        Request object (must contain a string ``"cmd"`` to be accepted).
    timeout_s : float, optional
        Bound on the whole exchange (connect, send, reply).
    trusted_uids : iterable of int, optional
        Uids of a daemon we believe besides root and our own (the config's
        ``daemon.allowed_uids`` and ``allowed_users``).

    Returns
    -------
    dict
        The reply object (check ``reply["ok"]``).

    Raises
    ------
    ClientError
        One-line reasons (exit 2): :class:`DaemonNotRunning` (no socket, nobody
        listening), :class:`SocketPermissionError`, :class:`SocketBusy` (the listen
        backlog stayed full over a few attempts with backoff),
        :class:`UntrustedDaemon` (``SO_PEERCRED`` uid not trusted: nothing is
        sent), :class:`NoReply` (timeout, closed, invalid reply).
    """
    deadline = time.monotonic() + timeout_s
    with Connection(path, timeout_s, trusted_uids) as conn:
        reply = conn.call(obj, timeout_s=max(deadline - time.monotonic(), 0.001))
    return reply
