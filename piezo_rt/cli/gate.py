"""The gate between ``piezo-rt start`` and the daemon it spawns (:func:`piezo_rt.cli.main` spawns it first).

``start`` spawns its daemon (``python -m piezo_rt.cli --gated``) before it has loaded anything but this
module: the daemon imports what it runs (numpy, numba, the loop) on the other core while ``start`` parses
its arguments, loads and checks the config, looks for a running daemon and a latched trip and opens the
log. Until the go (a JSON line with what ``start`` parsed, and the log's file descriptor, over the socket
on the daemon's stdin) the daemon reads nothing and touches nothing; a daemon that gets no go exits 0
having done nothing. At READY it says so on the same socket, so ``start`` waits for no poll.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

#: the argument that makes ``python -m piezo_rt.cli`` the daemon a ``start`` spawned
GATED = "--gated"
#: the longest message on the gate (the go: the config's path and the options; READY: a few fields)
MESSAGE_MAX_BYTES = 1 << 16


class Spawned:
    """The daemon a ``start`` spawned, gated: its process and our end of the socket on its stdin."""

    def __init__(self):
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:        # stderr is ours until the go (an import that fails says so here), then the log's
            self.proc = subprocess.Popen([sys.executable, "-m", "piezo_rt.cli", GATED], stdin=theirs.fileno(),
                                         stdout=subprocess.DEVNULL, start_new_session=True)
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        self.sock, self.went, self._got = ours, False, b""

    def go(self, log_fd, config, duration_s, verbose=False):
        """The go: the daemon takes ``log_fd`` as its stdout and stderr and runs ``config`` (a path or preset)."""
        msg = json.dumps({"config": config, "duration_s": duration_s, "verbose": bool(verbose)}).encode() + b"\n"
        socket.send_fds(self.sock, [msg], [log_fd])
        self.went = True

    def ready(self, timeout_s):
        """READY's fields (pid, backend, telemetry) once the daemon sent them; None within ``timeout_s``;
        ``{}`` once the daemon closed its end without them (it exited, or it is not ready and never will be)."""
        self.sock.settimeout(timeout_s)
        try:
            chunk = self.sock.recv(MESSAGE_MAX_BYTES)
        except socket.timeout:
            return None
        except OSError:
            return {}
        self._got += chunk
        if chunk and b"\n" not in self._got and len(self._got) < MESSAGE_MAX_BYTES:
            return None                 # the rest of the line is on its way
        try:
            fields = json.loads(self._got.split(b"\n", 1)[0])
        except ValueError:
            return {}
        return fields if isinstance(fields, dict) and fields else {}

    def abandon(self):
        """End a daemon that has had no go (it has done nothing but import)."""
        try:
            self.proc.kill()
            self.proc.wait(5.0)
        except (OSError, subprocess.TimeoutExpired):
            pass

    def close(self):
        """Our end of the gate; a daemon that never had its go is ended first (a usage error, ``--help``)."""
        if not self.went:
            self.abandon()
        self.sock.close()


def await_go():
    """The daemon's side: wait for ``start``'s go on stdin; with it the log becomes stdout and stderr.

    Returns the go's fields (``config``, ``duration_s``, ``verbose``) and the gate (a socket, for READY), or
    None without a valid go: ``start`` refused, or went away.
    """
    try:
        gate = socket.socket(fileno=os.dup(0))
    except OSError:
        return None
    fds = []
    try:
        msg, fds, _, _ = socket.recv_fds(gate, MESSAGE_MAX_BYTES, 1)
        go = json.loads(msg)
        ok = len(fds) == 1 and isinstance(go, dict) and isinstance(go.get("config"), str)
    except (OSError, ValueError):
        ok = False
    if not ok:
        for fd in fds:
            os.close(fd)
        gate.close()
        return None
    sys.stdout.flush()
    sys.stderr.flush()
    null = os.open(os.devnull, os.O_RDONLY)
    for src, dst in ((null, 0), (fds[0], 1), (fds[0], 2)):
        os.dup2(src, dst)
    os.close(null)
    os.close(fds[0])
    return go, gate


def say_ready(gate, fields):
    """The daemon's side: READY, with ``fields``, to the ``start`` waiting on ``gate`` (gone: nothing to tell)."""
    try:
        gate.sendall(json.dumps(fields).encode() + b"\n")
    except OSError:
        pass
    gate.close()
