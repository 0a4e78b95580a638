"""The control socket of a real daemon: control is never locked out, a stream's memory is its queue's and goes
when it ends, a bad socket path is refused in one line, a request with a key twice is refused.

The memory figures (VmRSS of the daemon before, with and after the silent subscribers) are printed (run with
``-s`` to see them); the assertions are on what cannot flake: every subscriber's queue holds at most its
budget (the daemon's status reports the bytes), and the RSS returns within 20 % (a bound far above the
subscribers' few MB, so only a leak of tens of MB trips it).
"""

import json
import os
import socket

import pytest

from harness import POLL_TIMEOUT_S, cli, poll as _poll, status, wait_samples
from piezo_rt.daemon.connection import request


def _rss_mib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def _silent_subscriber(sock_path):
    """A stream subscriber that reads its reply line and then nothing (its receive buffer small)."""
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.settimeout(POLL_TIMEOUT_S)
    c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    c.connect(sock_path)
    c.sendall(b'{"cmd":"stream"}\n')
    line = b""
    while not line.endswith(b"\n"):
        chunk = c.recv(1)
        assert chunk, "the daemon closed the stream connection"
        line += chunk
    reply = json.loads(line)
    return c, reply


def test_control_gets_in_past_idle_connections_and_silent_subscribers(make_cfg, daemons):
    max_clients, max_streams = 4, 8
    cfg = make_cfg("limits", **{"daemon.max_clients": max_clients, "daemon.max_streams": max_streams})
    sock, st = daemons.start(cfg)
    pid = st["pid"]
    wait_samples(sock, 20000)
    warm, reply = _silent_subscriber(sock)     # a first stream (a cold numba cache compiles its copy kernel,
    assert reply["ok"] is True, reply          # with its memory locked) before the memory is measured
    assert warm.recv(1)                         # its first block: the hub has copied from the ring
    warm.close()
    _poll(lambda: status(sock)["streams"] == 0, "the first subscriber to go")
    rss_before = _rss_mib(pid)
    idle = []
    subs = []
    try:
        for _ in range(max_clients):                      # max_clients idle control connections
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.connect(sock)
            idle.append(c)
        for _ in range(max_streams):                      # and max_streams subscribers that read nothing
            c, reply = _silent_subscriber(sock)
            assert reply["ok"] is True, reply
            subs.append(c)
        extra, reply = _silent_subscriber(sock)           # one stream more is refused, in one line
        extra.close()
        assert reply["ok"] is False and "too many streams" in reply["error"] and "daemon.max_streams" in reply["error"]
        _poll(lambda: all(one["dropped"] > 0 for one in status(sock)["stream_queues"]),   # control gets in
              "every silent subscriber's queue to overflow")
        s = status(sock)
        assert s["streams"] == max_streams
        q = s["stream_queues"]
        assert len(q) == max_streams
        for one in q:                                     # each silent subscriber holds its budget and no more
            assert 0 < one["queued_bytes"] <= one["budget_bytes"], one
        rss_during = _rss_mib(pid)
        p = cli("status", "--socket", sock, "--json")     # the CLI too
        assert p.returncode == 0, p.stderr
        for c in subs:
            c.close()
        subs = []
        _poll(lambda: status(sock)["streams"] == 0, "the subscribers to go")
        wait_samples(sock, status(sock)["samples"] + 20000)
        rss_after = _rss_mib(pid)
        budget_mib = sum(one["budget_bytes"] for one in q) / 2 ** 20
        print(f"\ndaemon VmRSS with {max_streams} silent subscribers (queue budgets {budget_mib:.1f} MiB in all): "
              f"before {rss_before:.1f} MiB, during {rss_during:.1f} MiB, after {rss_after:.1f} MiB "
              f"({100 * (rss_after - rss_before) / rss_before:+.1f} %)")
        assert rss_after <= 1.2 * rss_before
        for c in idle:                                    # all idle again: stop must get in as well
            c.close()
        idle = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(max_clients)]
        for c in idle:
            c.connect(sock)
        subs = [_silent_subscriber(sock)[0] for _ in range(max_streams)]
        p = cli("stop", "--socket", sock, "--json")
        assert p.returncode == 0, p.stderr
        assert "Traceback" not in p.stderr
    finally:
        for c in idle + subs:
            c.close()


def test_a_key_given_twice_is_refused_and_does_not_stop_the_daemon(make_cfg, daemons):
    sock, _ = daemons.start(make_cfg("dup"))
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.settimeout(POLL_TIMEOUT_S)
        c.connect(sock)
        c.sendall(b'{"cmd":"status","cmd":"stop"}\n')
        buf = b""
        while not buf.endswith(b"\n"):
            buf += c.recv(65536)
    reply = json.loads(buf)
    assert reply["ok"] is False and "'cmd' given twice" in reply["error"]
    assert status(sock)["state"] == "running"
    assert request(sock, {"cmd": "status"}, timeout_s=10.0)["ok"] is True


def _bad_socket_path(kind, sockdir):
    if kind == "file":
        p = os.path.join(sockdir, "file.sock")
        with open(p, "w") as f:
            f.write("not a socket\n")
    elif kind == "symlink":
        p = os.path.join(sockdir, "link.sock")
        os.symlink(os.path.join(sockdir, "elsewhere"), p)
    elif kind == "symlinked-dir":
        os.mkdir(os.path.join(sockdir, "real"))
        os.symlink(os.path.join(sockdir, "real"), os.path.join(sockdir, "dir"))
        p = os.path.join(sockdir, "dir", "c.sock")
    else:                                                 # 108 bytes: one more than sun_path holds
        p = os.path.join(sockdir, "")
        p += "s" * (108 - len(p) - 5) + ".sock"
        assert len(p) == 108
    return p


@pytest.mark.parametrize("kind", ["file", "symlink", "symlinked-dir", "too-long"])
def test_a_bad_socket_path_exits_2_in_one_line_before_the_hardware(kind, make_cfg, sockdir):
    path = _bad_socket_path(kind, sockdir)
    before = os.lstat(path) if os.path.lexists(path) else None
    cfg = make_cfg("badsock", **{"daemon.socket_path": path})
    p = cli("run", cfg, "--duration", "0.1")
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr
    assert p.stderr.count("\n") == 1, p.stderr           # one line: nothing was locked or opened before it
    assert p.stderr.startswith("piezo-rt: error: daemon.socket_path: ") and path.split("/")[-1] in p.stderr
    if before is not None:                                # what was there is left as it was
        after = os.lstat(path)
        assert (after.st_ino, after.st_mode) == (before.st_ino, before.st_mode)
