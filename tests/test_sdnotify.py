"""Tests for piezo_rt.daemon.sdnotify against real AF_UNIX datagram sockets."""

import logging
import os
import socket
import threading
import uuid

import pytest

from piezo_rt.daemon import sdnotify


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sdnotify, "_warned", False)


class Receiver:
    """A bound AF_UNIX datagram socket standing in for systemd."""

    def __init__(self, sock):
        self.sock = sock
        sock.settimeout(2.0)

    def recv(self):
        return self.sock.recv(4096).decode()

    def pending(self):
        """Return every datagram already queued, without waiting."""
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                out.append(self.sock.recv(4096).decode())
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(2.0)
        return out


@pytest.fixture(params=["path", "abstract"])
def receiver(request, tmp_path, monkeypatch):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        sock.bind(addr)
        monkeypatch.setenv("NOTIFY_SOCKET", addr)
    else:
        name = f"piezo-rt-test-{uuid.uuid4().hex}"
        sock.bind(b"\0" + name.encode())
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    yield Receiver(sock)
    sock.close()


def test_unset_socket_sends_nothing():
    assert sdnotify.notify("READY=1") is False
    assert sdnotify.ready("x") is False
    assert sdnotify.status("x") is False
    assert sdnotify.stopping() is False


def test_one_datagram_per_notification(receiver):
    """Path and abstract (``@``) addresses alike; a newline in a value cannot inject another field."""
    assert sdnotify.ready("loop running at 20 kHz")
    assert receiver.recv() == "READY=1\nSTATUS=loop running at 20 kHz"
    assert sdnotify.ready()
    assert receiver.recv() == "READY=1"
    assert sdnotify.status("two\nlines")
    assert receiver.recv() == "STATUS=two lines"
    assert sdnotify.stopping("ramped to 0 V")
    assert receiver.recv() == "STOPPING=1\nSTATUS=ramped to 0 V"
    assert receiver.pending() == []


def test_send_failure_warns_once_and_never_raises(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens.sock"))
    with caplog.at_level(logging.WARNING, logger="piezo_rt.daemon.sdnotify"):
        assert sdnotify.ready() is False
        assert sdnotify.status("again") is False
        monkeypatch.setenv("NOTIFY_SOCKET", "vsock:2:1234")       # an address family we do not speak
        assert sdnotify.stopping() is False
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "nobody-listens.sock" in warnings[0].getMessage()


def test_watchdog_interval(monkeypatch):
    assert sdnotify.watchdog_interval_s() is None
    assert sdnotify.Watchdog(lambda: 0).start() is False           # no interval: no thread
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert sdnotify.watchdog_interval_s() == pytest.approx(1.0)
    assert sdnotify.Watchdog(lambda: 0).interval_s == pytest.approx(1.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert sdnotify.watchdog_interval_s() == pytest.approx(1.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))     # another process's duty
    assert sdnotify.watchdog_interval_s() is None
    monkeypatch.delenv("WATCHDOG_PID")
    for bad in ("0", "-5", "abc", "", "1e6"):
        monkeypatch.setenv("WATCHDOG_USEC", bad)
        assert sdnotify.watchdog_interval_s() is None


def test_watchdog_feeds_while_advancing_and_stops_when_stalled(receiver, caplog):
    counter = [0]
    wd = sdnotify.Watchdog(lambda: counter[0], interval_s=10.0)
    assert wd.check_once() is False          # first step only primes the baseline
    assert receiver.pending() == []

    for _ in range(3):                       # loop running: one feed per check
        counter[0] += 17
        assert wd.check_once() is True
        assert wd.stalled is False
    assert receiver.pending() == ["WATCHDOG=1"] * 3

    with caplog.at_level(logging.ERROR, logger="piezo_rt.daemon.sdnotify"):
        for _ in range(3):                   # loop stalled: no feed, one error
            assert wd.check_once() is False
            assert wd.stalled is True
    assert receiver.pending() == []
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1 and "stalled" in errors[0].getMessage()

    counter[0] += 1                          # recovers before systemd gave up
    assert wd.check_once() is True
    assert wd.stalled is False
    assert receiver.pending() == ["WATCHDOG=1"]


def test_watchdog_heartbeat_exception_is_a_stall(receiver):
    state = {"n": 0, "fail": False}

    def heartbeat():
        if state["fail"]:
            raise RuntimeError("shared memory gone")
        return state["n"]

    wd = sdnotify.Watchdog(heartbeat, interval_s=10.0)
    assert wd.check_once() is False          # the baseline
    state["n"] = 1
    assert wd.check_once() is True
    state["fail"] = True
    assert wd.check_once() is False and wd.stalled
    assert receiver.pending() == ["WATCHDOG=1"]


def test_watchdog_thread_start_stop(receiver):
    # Timing-independent: only that the thread starts, feeds at least once
    # while the counter moves (heartbeat() itself advances it) and stops.
    counter = iter(range(10**9))
    wd = sdnotify.Watchdog(lambda: next(counter), interval_s=0.01)
    assert wd.start() is True
    assert receiver.recv() == "WATCHDOG=1"   # blocks up to 2 s for the first feed
    wd.stop()
    assert not any(t.name == "sd-watchdog" for t in threading.enumerate())
    receiver.pending()
    # Once stopped, nothing more arrives (the thread has been joined).
    assert receiver.pending() == []
