"""Test helper: another local user (uid 65534) serving a fake piezo-rt control socket.

Needs root (to drop to the other uid in a forked child). The child binds the
socket *after* setuid, so a client's ``SO_PEERCRED`` sees uid 65534.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import socket

NOBODY = 65534
FAKE_REPLY = {"ok": True, "state": "stopped", "final_output_v": 0.0, "samples": 1, "late": 0, "missed": 0,
              "pid": 1, "backend": "sim", "telemetry": None, "latency_us": {}, "trip": None}


def _child(path, uid, ready_w, log_w, reply):
    os.setgroups([])
    os.setgid(uid)
    os.setuid(uid)
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(8)
    os.write(ready_w, b"ok")
    while True:
        conn, _ = srv.accept()
        with conn:
            try:
                conn.sendall(reply)                 # answers at once, before any request
                conn.settimeout(1.0)
                data = conn.recv(65536)
            except OSError:
                data = b""
            if data:
                os.write(log_w, data)


@contextlib.contextmanager
def fake_daemon(path, uid=NOBODY, reply=None):
    """Serve ``path`` as ``uid`` with a fake reply to everything; yields a list that receives what was sent to it.

    The directory of ``path`` must be writable by ``uid`` (its own, or sticky and
    world-writable).
    """
    line = (json.dumps(reply or FAKE_REPLY) + "\n").encode()
    ready_r, ready_w = os.pipe()
    log_r, log_w = os.pipe()
    pid = os.fork()
    if pid == 0:
        code = 0
        try:
            os.close(ready_r)
            os.close(log_r)
            _child(path, uid, ready_w, log_w, line)
        except BaseException as exc:  # noqa: BLE001 - report, never return into pytest
            try:
                os.write(ready_w, f"error {exc!r}".encode())
            except OSError:
                pass
            code = 1
        finally:
            os._exit(code)
    os.close(ready_w)
    os.close(log_w)
    received = []
    try:
        status = os.read(ready_r, 4096)
        assert status == b"ok", f"fake daemon failed: {status!r}"
        yield received
    finally:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        fcntl.fcntl(log_r, fcntl.F_SETFL, os.O_NONBLOCK)
        try:
            while True:
                chunk = os.read(log_r, 65536)
                if not chunk:
                    break
                received.append(chunk)
        except BlockingIOError:
            pass
        os.close(ready_r)
        os.close(log_r)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
