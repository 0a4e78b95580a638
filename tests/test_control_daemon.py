"""The control socket of a real daemon: control is never locked out, a stream's memory is its queue's and goes
when it ends, a bad socket path is refused in one line, a request with a key twice is refused, a bad ``set`` of a
reference or controller key is refused naming the key and what is allowed and changes nothing, and a good one that
changes the amplitude and the offset at once moves y_r at most at reference.slew_nm_s.

The memory figures (VmRSS of the daemon before, with and after the silent subscribers) are printed (run with
``-s`` to see them); the assertions are on what cannot flake: every subscriber's queue holds at most its
budget (the daemon's status reports the bytes), and the RSS returns within 20 % (a bound far above the
subscribers' few MB, so only a leak of tens of MB trips it).
"""

import json
import os
import socket

import pytest

import numpy as np

from harness import POLL_TIMEOUT_S, cli, cli_json, load_telemetry, poll as _poll, status, wait_samples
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


# (values, the key the refusal names, part of what it says is allowed); on configs/sim.yaml's stage and limits
BAD_SETS = [
    ({"reference.nope": 1}, "reference.nope", "reference.amplitude_nm"),            # no such key
    ({"controller.nope.deeper": 1}, "controller.nope.deeper", "controller.rho2"),
    ({"reference.phase_rad": 1.0}, "reference.phase_rad", "reference.offset_nm"),   # a key, not settable running
    ({"controller.observer.xi": 1.0}, "controller.observer.xi", "controller.rho2"),
    ({"reference.amplitude_nm": 2e6}, "reference.amplitude_nm", "[-1e+06, 1e+06] (nm)"),
    ({"reference.offset_nm": "abc"}, "reference.offset_nm", "a float (nm)"),
    ({"reference.slew_nm_s": 0}, "reference.slew_nm_s", "(0, 1e+12] (nm/s)"),
    ({"reference.freqs_hz": 15000.0}, "reference.freqs_hz", "below Nyquist"),
    ({"reference.freqs_hz": [1.0, 2.0]}, "reference.freqs_hz", "1 frequencies"),
    ({"reference.kind": "bogus"}, "reference.kind", "one of sine, multisine"),
    ({"reference.kind": "file"}, "reference.file", "an uploaded trajectory"),
    ({"reference.raster_usable": 0.99}, "reference.raster_usable", "[0.05, 0.98]"),
    ({"reference.raster_lines": 1.5}, "reference.raster_lines", "an integer"),
    ({"reference.amplitude_nm": 6e4, "reference.offset_nm": 6e4}, "reference.amplitude_nm", "within the stroke"),
    ({"reference.kind": "raster", "reference.freqs_hz": 1000.0}, "reference.kind", "reference.slew_nm_s"),
    ({"motion.on_target_nm": 0}, "motion.on_target_nm", "(0, 1e+06] (nm)"),
    ({"controller.rho2": -1}, "controller.rho2", "[0, 20] (V)"),
    ({"controller.rho2": 20}, "controller.rho2", "margins >= 6 dB"),                  # unstable on the model
    ({"controller.eps": 0}, "controller.eps", "(0, 1e+15]"),
    ({"controller.law": "bogus"}, "controller.law", "one of tracking_smc"),
    ({"controller.law": "open_loop"}, "controller.law", "a closed-loop law"),
    ({"controller.law": "sgn"}, "controller.law", "margins"),                          # no linear model
    ({"controller.feedforward.enabled": "maybe"}, "controller.feedforward.enabled", "true or false"),
    ({"controller.pi.kp_v_per_nm": 2}, "controller.pi.kp_v_per_nm", "[0, 1] (V/nm)"),
    ({"controller.ki_v_per_nm_s": 1000}, "controller.ki_v_per_nm_s", "margins"),
    ({"safety.u_max_v": 12}, "safety.u_max_v", "daq.ao_min_v..ao_max_v"),
    ({"reference.amplitude_nm": 100, "controller.rho2": -1}, "controller.rho2", "[0, 20] (V)"),   # all or nothing
]
SLEW_NM_S = 1e5                   # 5 nm per sample at 20 kHz; the 1 Hz sine moves 0.1 nm per sample by itself


def test_a_bad_set_names_the_key_and_the_allowed_and_changes_nothing(make_cfg, daemons):
    sock, _ = daemons.start(make_cfg("badset", **{"reference.slew_nm_s": SLEW_NM_S}))
    before = status(sock)
    for values, key, allowed in BAD_SETS:
        reply = request(sock, {"cmd": "set", "values": values}, timeout_s=30.0)
        assert reply["ok"] is False, (values, reply)
        err = reply["error"]
        assert reply.get("key") == key and "\n" not in err, (values, reply)
        assert err.startswith(key) or key.rsplit(".", 1)[-1] in err.split(":", 1)[0], (values, reply)
        assert allowed in (reply.get("allowed") or ""), (values, reply)
    after = status(sock)
    assert after["state"] == "running" and after["trip"] is None
    assert (after["reference"], after["law"]) == (before["reference"], before["law"])     # nothing changed
    for values, key, allowed in (BAD_SETS[0], BAD_SETS[4], BAD_SETS[16], BAD_SETS[-1]):  # the CLI: exit 2, a line
        p = cli("set", "--socket", sock, *(f"{k}={v}" for k, v in values.items()))
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p
        assert p.stderr.startswith(f"piezo-rt: error: {key}") and allowed in p.stderr, p.stderr

    # to a step (held at offset + amplitude, 625 nm), through a restart's transition; then its amplitude and offset
    # at once: each slewing at the slew rate, they moved y_r at twice it
    rep = request(sock, {"cmd": "set", "values": {"reference.kind": "step"}}, timeout_s=30.0)
    assert rep["ok"] and rep.get("restart"), rep
    k_kind = rep["sample"]
    wait_samples(sock, k_kind + 2000)                       # 625 nm at most at 5 nm per sample: 125 samples
    rep = request(sock, {"cmd": "set", "values": {"reference.amplitude_nm": 412.5, "reference.offset_nm": 412.5}},
                  timeout_s=30.0)
    assert rep["ok"], rep
    k_set = rep["sample"]                                   # applied at or before it
    wait_samples(sock, k_set + 2000)
    summary = cli_json("stop", "--socket", sock, "--json")
    d = load_telemetry(summary["telemetry"])
    k, yr = d["k"], d["yr_nm"].astype(float)                # recorded as float32
    sel = k <= k_set + 2000                                 # from the start, before the ramp to 0 V at the stop
    assert np.all(np.diff(k[sel]) == 1)
    seg = yr[sel]
    f32 = 2 * float(np.spacing(np.float32(1000.0)))         # the recording's rounding
    assert np.max(np.abs(np.diff(seg))) <= SLEW_NM_S / 20000.0 * (1 + 1e-9) + f32
    assert seg[-1] == 825.0                                 # and y_r got there
    assert np.count_nonzero((seg > 625.0) & (seg < 825.0)) == 39    # 200 nm at 5 nm a sample: 40 samples, not 20


def test_a_bad_set_of_a_multisine_s_frequencies_names_what_is_allowed(make_cfg, daemons):
    sock, _ = daemons.start(make_cfg("msset", **{"reference.kind": "multisine", "reference.freqs_hz": [1.0, 10.0],
                                                 "reference.amplitude_nm": 150.0}))
    before = status(sock)["reference"]
    for value, allowed in ((5.0, "a list of 2 frequencies (Hz)"), ([5.0], "2 frequencies"),
                           ([5.0, -1.0], "[0, 250000) (Hz)")):
        p = cli("set", "--socket", sock, f"reference.freqs_hz={value}")
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p
        assert p.stderr.startswith("piezo-rt: error: reference.freqs_hz") and allowed in p.stderr, p.stderr
    assert status(sock)["reference"] == before
