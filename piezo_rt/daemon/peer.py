"""Who may talk to whom on the control socket: peer credentials (``SO_PEERCRED``/``SO_PEERGROUPS``) checked both ways.

The server (:class:`piezo_rt.daemon.server.ControlServer`) admits a connection only if
:func:`peer_allowed` (root, the daemon's own uid, ``daemon.allowed_uids``/``allowed_users``,
``daemon.allowed_gids``/``allowed_groups``); the client
(:class:`piezo_rt.daemon.connection.Connection`) believes a server only if
:func:`daemon_trusted` (root, ours, trusted), and checks that before it sends anything.
"""

from __future__ import annotations

import grp
import os
import pwd
import socket
import struct
from typing import Iterable

from ..errors import ConfigError

__all__ = ["PeerCred", "get_peer_cred", "peer_allowed", "daemon_trusted", "resolve_users", "resolve_groups"]

_UCRED = struct.Struct("3i")                    # struct ucred {pid, uid, gid}
_SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)   # Linux >= 4.13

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
