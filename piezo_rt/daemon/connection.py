"""The client end of the control socket: connect (bounded), check the server's credentials, then talk.

:class:`Connection` keeps one checked connection for several requests or a subscription;
:func:`request` is one request and its reply. The line format is :mod:`piezo_rt.daemon.framing`'s,
the trust rule :func:`piezo_rt.daemon.peer.daemon_trusted`.
"""

from __future__ import annotations

import json
import os
import socket
import time
from typing import Iterable

from ..errors import ClientError, DaemonNotRunning, NoReply, SocketBusy, SocketPermissionError, UntrustedDaemon
from .framing import MAX_REPLY, encode_line
from .peer import daemon_trusted, get_peer_cred

__all__ = ["Connection", "request", "CONNECT_ATTEMPTS"]

#: Client: attempts to connect while the listen backlog is full, backoff doubling from 20 ms.
CONNECT_ATTEMPTS = 6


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
            self.sock.sendall(encode_line(obj))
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
