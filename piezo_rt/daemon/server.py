"""The daemon's control-socket server: a Unix stream socket, bounded, peer credentials checked, with subscriptions.

The line format is :mod:`piezo_rt.daemon.framing`'s; who may connect is
:func:`piezo_rt.daemon.peer.peer_allowed`; the client end is :mod:`piezo_rt.daemon.connection`.

Limits (every request is answered or its connection closed within a bounded time)
---------------------------------------------------------------------------------
``max_clients`` control connections at once; when they are all open, a new one closes
the one idle longest (no request in progress), and when none is idle :data:`CONTROL_RESERVE`
more are admitted (so ``status`` and ``stop`` get in), then one more is answered ``too
many clients`` and closed. Subscriptions have a limit of their own, ``max_streams``, and
take no control connection's place. A connection with no request in progress for ``idle_timeout_s`` is closed
(a slow sender too: the clock runs from its last reply); ``max_requests_per_s``
per connection (token bucket), more are answered with an error; a request still
queued for the handler after ``request_timeout_s`` is answered ``busy``. Per idle
connection the server keeps a socket and a few hundred bytes.

Subscriptions
-------------
A handler may return :class:`Subscribe` ``(reply, subscription)``: the server sends the
reply line, and from then on the connection carries the
:class:`~piezo_rt.daemon.subscription.Subscription`'s binary
frames only (the telemetry stream, ``docs/stream.md``). Anything the client sends then is
read and discarded; its EOF ends the subscription. A subscription counts against
``max_streams`` (not ``max_clients``), is never idle-closed, and holds a bounded queue in a
memory map of its budget: its producer pushes frames from any thread, a full queue drops the
oldest (counted: :attr:`~piezo_rt.daemon.subscription.Subscription.dropped`), and the io
thread sends them one at a time from the map as the socket takes them (its kernel send
buffer is set to :data:`_SUB_SNDBUF`). After
:meth:`~piezo_rt.daemon.subscription.Subscription.end` and its last frame the server closes
the connection.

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
connection (:func:`piezo_rt.daemon.peer.peer_allowed`).
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import os
import re
import selectors
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Callable, Iterable

from .. import paths
from ..errors import ConfigError, RequestError, UsageError
from .framing import MAX_DISCARD, MAX_LINE, encode_line, error_line, parse_request
from .peer import PeerCred, get_peer_cred, peer_allowed
from .subscription import Subscription

__all__ = ["Deferred", "Subscribe", "ControlServer", "LISTEN_BACKLOG", "CONTROL_RESERVE", "SUN_PATH_MAX",
           "check_socket_path"]

log = logging.getLogger(__name__)

#: Pending connections the kernel queues for the server.
LISTEN_BACKLOG = 64
#: Control connections admitted beyond ``max_clients`` when none of those is idle (none can be closed for a new
#: one): a ``status`` or ``stop`` gets in while the others all have a request in progress.
CONTROL_RESERVE = 2
#: Bytes of a Unix socket's path at most (``sizeof(sun_path)`` is 108 on Linux, its NUL included).
SUN_PATH_MAX = 107
_LEADING_WS = re.compile(rb"[ \t\r\n]*")
_SUB_SNDBUF = 1 << 16         # a subscribed socket's kernel send buffer (bytes): the queue holds the rest
_IO_STACK = 1 << 20            # the io thread (no handler code) needs little stack; mlockall locks all of it
_stack_lock = threading.Lock()


class Deferred:
    """A handler's reply computed later on the ``control-wait`` thread: ``return Deferred(fn)``.

    ``fn() -> dict`` (or ``None``; may raise :class:`RequestError`) should only
    wait and read: it runs outside the handler's serialisation.
    """

    __slots__ = ("fn",)

    def __init__(self, fn: Callable[[], dict | None]):
        self.fn = fn


class Subscribe:
    """A handler's reply that turns the connection into a subscription: ``return Subscribe(reply, sub)``."""

    __slots__ = ("reply", "subscription")

    def __init__(self, reply: dict, subscription: Subscription):
        self.reply, self.subscription = reply, subscription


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


def check_socket_path(path, group: int | None = None, key: str = "daemon.socket_path") -> Path:
    """Refuse, naming ``key`` and the path, a control socket that could not be made at ``path``; its directory.

    Checked before any hardware is touched: the path fits ``sun_path`` (:data:`SUN_PATH_MAX` bytes), its
    directory is created or trusted (:func:`piezo_rt.paths.secure_dir`: no symbolic link on the way),
    and nothing but a socket is there (a file or a symbolic link at the path is not replaced).

    Raises
    ------
    ConfigError
        One line, e.g. ``daemon.socket_path: /srv/x.sock is a symbolic link, not a socket: refusing to
        replace it`` or ``daemon.socket_path: /srv/l/x.sock: its directory /srv/l: refusing a symbolic link
        as a directory``.
    """
    path = os.fspath(path)
    n = len(os.fsencode(path))
    if n > SUN_PATH_MAX:
        raise ConfigError(f"{key}: {path} is {n} bytes long: must be at most {SUN_PATH_MAX} (a Unix socket's "
                          "sun_path); choose a shorter path")
    try:
        parent = paths.secure_dir(os.path.dirname(os.path.abspath(path)), group=group)
    except UsageError as exc:
        raise ConfigError(f"{key}: {path}: its directory {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{key}: cannot create the directory of {path}: {exc.strerror or exc}") from None
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return parent
    except OSError as exc:
        raise ConfigError(f"{key}: {path}: {exc.strerror or exc}") from None
    if stat.S_ISLNK(st.st_mode):
        raise ConfigError(f"{key}: {path} is a symbolic link, not a socket: refusing to replace it")
    if not stat.S_ISSOCK(st.st_mode):
        raise ConfigError(f"{key}: {path} is a file, not a socket: refusing to replace it")
    return parent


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
        Control connections at once (default 16; subscriptions not counted). When they are all open,
        a new one closes the one idle longest; when none is idle, :data:`CONTROL_RESERVE` more are
        admitted, then one more is refused.
    max_streams : int, optional
        Subscriptions at once (default 8); one more is answered ``too many streams``.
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
                 max_streams: int = 8, idle_timeout_s: float | None = 10.0, request_timeout_s: float = 10.0,
                 max_requests_per_s: float = 50.0):
        self.path = os.fspath(path)
        self.handler = handler
        self.allowed_uids = frozenset(int(u) for u in allowed_uids)
        self.allowed_gids = frozenset(int(g) for g in allowed_gids)
        self.mode, self.group = mode, group
        self.max_clients = int(max_clients)
        self.max_streams = int(max_streams)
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
    def control_clients(self) -> int:
        """Control connections currently open (subscriptions not included)."""
        return len(self._conns) - len(self._subs)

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
            self._reply_now(job.conn, error_line("the daemon is shutting down"))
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
            sock.send(error_line(reason))           # an empty send buffer takes this whole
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
            elif not self._make_room():
                self._refuse(sock, cred, f"too many clients: {self.max_clients} connections at once "
                                         f"(daemon.max_clients) and {CONTROL_RESERVE} more, each with a request in "
                                         "progress; try again")
            else:
                conn = _Conn(sock, cred, time.monotonic(), self.rate)
                self._conns.add(conn)
                self._update(conn)

    def _make_room(self) -> bool:
        """Whether a new control connection may come in: below ``max_clients``; else after closing the one idle
        longest (no request in progress, nothing to send); else within :data:`CONTROL_RESERVE` more."""
        n = len(self._conns) - len(self._subs)
        if n < self.max_clients:
            return True
        idle = [c for c in self._conns if c.sub is None and not (c.busy or c.out or c.closing)]
        if idle:
            self._drop(min(idle, key=lambda c: c.t_idle))
            return True
        return n < self.max_clients + CONTROL_RESERVE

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
                self._reply_now(conn, error_line(f"request line exceeds {MAX_LINE} bytes (more than {MAX_DISCARD} "
                                             "without a newline: closing the connection)"))
            return
        conn.discarded = None
        conn.inbuf += self._rview[nl + 1:n]
        self._reply_now(conn, error_line(f"request line exceeds {MAX_LINE} bytes"))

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
                self._reply_now(conn, error_line(f"too many requests: at most {self.rate:g} per second per "
                                             "connection (daemon.max_requests_per_s)"))
                continue
            try:
                req = parse_request(line)
            except RequestError as exc:
                self._reply_now(conn, error_line(str(exc)))
                continue
            conn.busy = True
            self._handler_lane.submit(_Job(conn, req, now))

    def _reply_now(self, conn: _Conn, data: bytes) -> None:
        conn.out += data
        self._flush(conn)

    def _flush(self, conn: _Conn) -> None:
        while not conn.closed:
            if conn.sub is not None and not conn.out:
                frame = conn.sub.pop()            # one frame at a time, sent from its slot
                if frame is None:
                    return
                conn.out = frame
            if not conn.out:
                return
            try:
                n = conn.sock.send(conn.out)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(conn)
                return
            if isinstance(conn.out, memoryview):
                conn.out = conn.out[n:]
            else:
                del conn.out[:n]
            if not conn.out:
                conn.out = bytearray()
                conn.t_idle = time.monotonic()
                if conn.sub is not None:
                    conn.sub.sent()
            if conn.sub is None or n == 0:
                return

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
        conn.out = bytearray()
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
            elif sub is not None and len(self._subs) >= self.max_streams:
                sub.close()
                sub = None
                data = error_line(f"too many streams: at most {self.max_streams} at once (daemon.max_streams); "
                                  "try again")
            elif sub is not None:
                conn.sub = sub
                conn.inbuf = bytearray()
                self._subs.add(conn)
                try:                              # the kernel holds little: the queue's budget holds the rest
                    conn.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SUB_SNDBUF)
                except OSError:
                    pass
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
            self._reply_now(job.conn, error_line(f"daemon busy: the request waited {self.request_timeout_s:g} s for "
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
            return encode_line(reply)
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
            return encode_line(out)
        log.error("control handler failed on cmd %r", job.req.get("cmd"), exc_info=exc)
        return error_line(f"internal error: {type(exc).__name__}: {exc}")
