"""End-to-end tests of the piezo-rt daemon on the simulated DAQ backend.

Every test drives the real command line (``piezo-rt run/start/status/set/stop``)
in subprocesses, with its own config written into ``tmp_path`` (socket, lock and
telemetry directories private to the test, so nothing collides with another
test or with a daemon someone else runs on ``/tmp/piezo-rt``).

Clocks:

* ``daq.clock: virtual`` for the deterministic tests (``run --duration``): the
  loop runs as fast as the CPU allows and waits for the telemetry writer instead
  of dropping records, so sample counts and telemetry are exact.
* ``daq.clock: realtime`` where the test must talk to a running daemon. This VM
  has tens of ms of scheduling jitter and misses many deadlines, so those
  configs (see :func:`realtime_overrides`) run the PI law (the tuned SMC is
  sensitive to missed samples, the PI is not), disable the late-sample trips,
  sleep on the clock instead of spinning (2 cores: a spinning loop starves the
  test process and the CLI subprocesses) and run at 5 kHz (at 20 kHz roughly
  every second sample is late here: the wake-up slack is one period).

Nothing here is asserted on the clock: waits poll the daemon's sample counter
with generous timeouts.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from piezo_rt import config as C
from piezo_rt.control.layout import FLAG_LATE, FLAG_SLEW, FLAG_TRIP
from piezo_rt.daemon.connection import request
from piezo_rt.errors import DaemonNotRunning
from piezo_rt.runtime import reader as trd
from piezo_rt.runtime import recfile as trf
from piezo_rt.runtime import writer as twr

from harness import (RT_RATE_HZ, alive, assert_contiguous, assert_ends_in_ramp_to_zero, cli, cli_json, flags_of,
                     load_telemetry, realtime_overrides, status, wait_dead, wait_samples)


# ----------------------------------------------------------------------------- 1. lifecycle
def test_cli_lifecycle_start_status_set_stop(make_cfg, daemons, base_cfg):
    cfg = make_cfg("life", **realtime_overrides())
    sock, started = daemons.start(cfg)
    pid = started["pid"]

    s = cli_json("status", "--socket", sock, "--json")
    assert s["state"] == "running"
    assert s["pid"] == pid and alive(pid)
    assert s["clock"] == "realtime" and s["sample_rate_hz"] == RT_RATE_HZ
    assert s["trip"] is None
    assert s["telemetry"] and os.path.exists(s["telemetry"])
    tpath = s["telemetry"]
    # what start polls: the state and the counters, none of the figures over the ring
    brief = request(sock, {"cmd": "status", "only": "state"})
    assert brief["ok"] and brief["state"] == "running" and brief["pid"] == pid and brief["telemetry"] == tpath
    assert isinstance(brief["uptime_s"], float) and "total_wall_s" in brief["startup"] and brief["trip"] is None
    assert "e_rms_nm" not in brief and "latency_us" not in brief and set(brief) < set(s) | {"ok"}
    bad_only = request(sock, {"cmd": "status", "only": "figures"})
    assert not bad_only["ok"] and bad_only.get("key") == "only" and "'motion' or 'state'" in bad_only["error"]
    wait_samples(sock, 1)
    assert status(sock)["samples"] > 0

    # run a while at 1 Hz, then change the reference and the PI gain while running
    wait_samples(sock, 3000)
    rep = cli_json("set", "--socket", sock, "reference.freqs_hz=10", "controller.pi.kp_v_per_nm=1e-6", "--json")
    assert rep["ok"] and rep["applied"] == {"reference.freqs_hz": 10, "controller.pi.kp_v_per_nm": 1e-6}
    k_set = rep["sample"]           # read after the loop acknowledged: the set applied at or before it
    wait_samples(sock, k_set + 1500)

    # a bad value rejects the whole request: amplitude 100 nm must not be applied with it
    bad = cli("set", "--socket", sock, "reference.amplitude_nm=100", "controller.rho2=-1")
    assert bad.returncode == 2, bad
    assert "controller.rho2" in bad.stderr and "not allowed" in bad.stderr
    unknown = cli("set", "--socket", sock, "controller.nope=1")
    assert unknown.returncode == 2, unknown
    assert "controller.nope" in unknown.stderr
    # a reference beyond the stroke is refused, naming the key and the stroke
    far = cli("set", "--socket", sock, "reference.amplitude_nm=60000", "reference.offset_nm=60000")
    assert far.returncode == 2 and "reference.amplitude_nm" in far.stderr, far
    assert "within the stroke [-10000, 99900] nm" in far.stderr, far.stderr
    # safety limits: tightened at run time, never loosened (not even back toward the config's)
    tight = cli_json("set", "--socket", sock, "safety.u_max_v=5", "safety.u_min_v=-0.5", "--json")
    assert tight["ok"] and tight["applied"] == {"safety.u_max_v": 5, "safety.u_min_v": -0.5}
    for loose, allowed in (("safety.u_max_v=8", "<= 5"), ("safety.u_max_v=10", "<= 5"),
                           ("safety.u_min_v=-1", ">= -0.5")):
        p = cli("set", "--socket", sock, loose)
        assert p.returncode == 2 and loose.split("=")[0] in p.stderr and "stricter" in p.stderr, p
        assert allowed in p.stderr, p.stderr
    s = status(sock)
    assert s["state"] == "running" and s["trip"] is None
    k_bad = s["samples"]            # the rejected sets happened before this sample
    wait_samples(sock, k_bad + 1500)  # three periods of the 10 Hz reference

    summary = cli_json("stop", "--socket", sock, "--json")
    assert summary["state"] == "stopped"
    assert summary["final_output_v"] == 0.0
    assert summary["trip"] is None
    # a quiet command: no chatter (docs/safety.md), and the error above 100 Hz far below its trip
    assert summary["chatter"] is False and 0.0 <= summary["run_chatter_max_s"] < 0.5, summary
    assert 0.0 <= summary["e_hf_rms_nm"] < 500.0                  # safety.max_e_hf_rms_nm
    assert summary["telemetry"] == tpath
    assert wait_dead(pid), "daemon still alive after stop"

    d = load_telemetry(tpath)
    assert_contiguous(d)
    assert len(d) == summary["samples"] == summary["telemetry_records"]
    r0 = assert_ends_in_ramp_to_zero(d)
    u, f = d["u_v"], flags_of(d)

    # bumpless: around the sample where the set was applied the output moves no more than the
    # slew limit allows, the slew limiter never had to act, and there is no step at all
    # (u is ~0.06 V at 625 nm here; an integral reset would jump by ~0.03 V)
    slew_step = base_cfg["safety"]["slew_v_per_s"] / RT_RATE_HZ
    lo, hi = max(1, k_set - 3000), min(r0, k_set + 50)
    du = np.abs(np.diff(u[lo - 1:hi]))
    assert du.max() <= slew_step * (1 + 1e-9)
    assert not np.any(f[lo:hi] & FLAG_SLEW), "slew limiter acted around the set: not bumpless"
    assert du.max() < 5e-3, f"output step {du.max():.3g} V around the set at sample {k_set}"
    # the set did apply: the reference runs at 10 Hz after it (sign changes of yr - offset)
    yr = d["yr_nm"]
    seg = yr[k_set:k_set + 1000] - 312.5
    crossings = np.count_nonzero(np.diff(np.sign(seg)) != 0)
    assert crossings >= 3, "reference.freqs_hz=10 was not applied"
    # ... and the rejected set changed nothing: the amplitude is still 312.5 nm
    after = yr[k_bad:r0]
    assert len(after) >= 1000
    assert np.ptp(after) > 600.0, f"amplitude changed by a rejected set (p-p {np.ptp(after):.1f} nm)"


# ----------------------------------------------------------------------------- 2. run (virtual)
def test_run_virtual_one_second(make_cfg, base_cfg):
    cfg = make_cfg("run1", **{"experiment.settle_s": 0.5})
    s = cli_json("run", cfg, "--duration", 1, "--json")
    rate = int(base_cfg["daq"]["sample_rate_hz"])
    ramp = int(round(base_cfg["safety"]["ramp_down_s"] * rate))
    assert s["trip"] is None and s["state"] == "stopped"
    assert rate < s["samples"] <= rate + ramp + 5       # 20000 tracking samples + the ramp and the 0 V hold
    assert s["final_output_v"] == 0.0
    assert s["late"] == 0 and s["telemetry_overruns"] == 0
    e = s["e_rms_nm"]
    assert e is not None and math.isfinite(e) and e < 200.0

    # the offline simulation of the same config (same kernels, same seed) over the same window
    from piezo_rt.runtime.offline import Simulation
    r = Simulation(C.load(cfg)).run(1.0)
    assert r.trip == 0
    e_off = r.e_rms_nm(0.5, 1.0)
    assert e_off / 1.5 <= e <= e_off * 1.5, (e, e_off)

    d = load_telemetry(s["telemetry"])
    assert_contiguous(d)
    assert len(d) == s["samples"] == s["telemetry_records"]
    r0 = assert_ends_in_ramp_to_zero(d)
    assert r0 == rate, "the ramp starts right after the duration"


def test_a_reference_beyond_the_stroke_is_refused_before_anything_runs(make_cfg, tmp_path):
    cfg = make_cfg("far", **{"reference.offset_nm": 60000.0, "reference.amplitude_nm": 60000.0})
    for cmd in (("check", cfg), ("run", cfg, "--duration", 1)):
        p = cli(*cmd)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p
        assert "reference.offset_nm: the reference spans [0, 120000] nm" in p.stderr, p.stderr
        assert "within the stroke [-10000, 99900] nm" in p.stderr
    assert not (tmp_path / "tel-far").exists() or not os.listdir(tmp_path / "tel-far")   # no telemetry: nothing ran


# ----------------------------------------------------------------------------- 3. fault drills
@pytest.mark.parametrize("faults, at, text, extra", [
    ("range@5000", 5000, "sensor out of range", {}),
    ("nan@3000", 3000, "NaN", {}),
    ("missed@4000:50", 4000, "late samples in a row (safety.max_late_in_row=10)", {"safety.max_late_in_row": 10}),
], ids=["range", "nan", "missed"])
def test_fault_drill_trips_and_ramps_to_zero(make_cfg, base_cfg, faults, at, text, extra):
    cfg = make_cfg("fault", **extra)
    p = cli("run", cfg, "--duration", 2, "--json", faults=faults)
    assert p.returncode == 4, f"exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    s = json.loads(p.stdout)
    assert s["trip"] and text in s["trip"], s["trip"]
    assert s["final_output_v"] == 0.0
    assert s["samples"] < 2 * base_cfg["daq"]["sample_rate_hz"], "the trip ends the run before the duration"
    if faults.startswith("missed"):
        assert s["late"] >= 1 and s["missed"] >= 50

    d = load_telemetry(s["telemetry"])
    assert_contiguous(d)
    assert len(d) == s["samples"]
    r0 = assert_ends_in_ramp_to_zero(d)
    assert r0 == at, f"ramp starts at {r0}, the fault is at {at}"
    f = flags_of(d)
    assert not np.any(f[:at] & FLAG_TRIP)
    assert np.all(f[at:] & FLAG_TRIP), "every sample from the trip on carries FLAG_TRIP"
    assert np.all(np.isfinite(d["u_v"])), "the output stays finite through the trip"
    if faults.startswith("missed"):
        assert f[at] & FLAG_LATE


# ----------------------------------------------------------------------------- 4. SIGTERM
def test_sigterm_ramps_to_zero(make_cfg, daemons):
    cfg = make_cfg("term", **realtime_overrides())
    sock, s = daemons.start(cfg)
    pid, tpath = s["pid"], s["telemetry"]
    wait_samples(sock, 1000)
    os.kill(pid, signal.SIGTERM)
    assert wait_dead(pid), "daemon did not exit after SIGTERM"
    with pytest.raises(DaemonNotRunning):
        request(sock, {"cmd": "status"}, timeout_s=2.0)

    d = load_telemetry(tpath)
    assert_contiguous(d)
    assert len(d) >= 1000
    assert_ends_in_ramp_to_zero(d)
    log_text = (Path(tpath).parent / "daemon.log").read_text(errors="replace")
    assert "SIGTERM" in log_text


# ----------------------------------------------------------------------------- 5. SIGKILL
def test_sigkill_keeps_telemetry_and_releases_lock(make_cfg, daemons):
    cfg = make_cfg("kill", **realtime_overrides())
    flush_s = yaml.safe_load(cfg.read_text())["daemon"]["flush_interval_s"]
    sock, s = daemons.start(cfg)
    pid, tpath = s["pid"], s["telemetry"]
    lost_max = int(2 * flush_s * RT_RATE_HZ)
    s = wait_samples(sock, 3 * lost_max)
    n_at_kill = s["samples"]       # the loop only runs on after this
    os.kill(pid, signal.SIGKILL)
    assert wait_dead(pid), "daemon survived SIGKILL"

    d = np.load(tpath)             # the header points at the last complete flush
    assert len(d) > 0
    assert_contiguous(d)
    assert len(d) >= n_at_kill - lost_max, (len(d), n_at_kill)

    # the device lock died with the process: a new daemon on the same config starts
    sock2, s2 = daemons.start(cfg)
    assert sock2 == sock and s2["pid"] != pid
    wait_samples(sock, 100)
    summary = cli_json("stop", "--socket", sock, "--json")
    assert summary["final_output_v"] == 0.0 and summary["trip"] is None


# ----------------------------------------------------------------------------- 6. malformed requests
def _raw_request(sock_path, line):
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.settimeout(10.0)
        c.connect(sock_path)
        c.sendall(line)
        buf = b""
        while b"\n" not in buf:
            chunk = c.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf.split(b"\n", 1)[0])


def test_malformed_socket_requests_are_rejected(make_cfg, daemons):
    cfg = make_cfg("bad", **realtime_overrides())
    sock, s = daemons.start(cfg)
    s0 = wait_samples(sock, 100)
    for line, needle in ((b"not json\n", "invalid JSON"),
                         (b'{"cmd": 5}\n', "cmd"),
                         (b'{"cmd":"set","values":{"nope":1}}\n', "nope"),
                         (b'{"cmd":"set","values":{"controller.rho2":' + b"9" * 4000 + b'}}\n',
                          "controller.rho2: an integer of about 4000 digits is not allowed: must be in [0, 20]"),
                         (b'{"cmd":"set","values":{"controller.rho2":' + b"9" * 5000 + b'}}\n', "bad request"),
                         (b'{"cmd":"set","values":' + b"[" * 20000 + b"}\n", "nested deeper than")):
        rep = _raw_request(sock, line)
        assert rep["ok"] is False, (line, rep)
        assert isinstance(rep.get("error"), str) and needle in rep["error"], (line, rep)
        assert "internal error" not in rep["error"]
    p = cli("set", "--socket", sock, "controller.rho2=" + "9" * 5000)      # the CLI's own parsing
    assert p.returncode == 2 and "Traceback" not in p.stderr and "controller.rho2" in p.stderr, p
    s1 = status(sock)
    assert s1["state"] == "running" and s1["trip"] is None and s1["pid"] == s["pid"]
    wait_samples(sock, s1["samples"] + 100)   # and the loop keeps running
    assert s1["samples"] >= s0["samples"]


# ----------------------------------------------------------------------------- 7. device lock
def test_second_daemon_on_same_device_is_refused(make_cfg, daemons, tmp_path):
    lock_dir = tmp_path / "shared-lock"
    cfg1 = make_cfg("one", lock_dir=lock_dir, **realtime_overrides())
    cfg2 = make_cfg("two", lock_dir=lock_dir)                  # same daq.device, other socket
    sock1, s = daemons.start(cfg1)
    pid = s["pid"]
    sock2 = yaml.safe_load(cfg2.read_text())["daemon"]["socket_path"]
    assert sock2 != sock1
    k0 = wait_samples(sock1, 100)["samples"]

    p = cli("run", cfg2, "--duration", 1)
    assert p.returncode == 2, f"exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    assert f"already driven by piezo-rt pid {pid}" in p.stderr, p.stderr
    assert not os.path.exists(sock2), "the refused daemon must not open its socket"

    s1 = wait_samples(sock1, k0 + 100)
    assert s1["state"] == "running" and s1["pid"] == pid and s1["trip"] is None


# ----------------------------------------------------------------------------- 8. months on a lab PC: telemetry
def test_run_rotates_telemetry_and_keeps_the_directory_under_the_cap(make_cfg, base_cfg):
    cap_mb = 2.0
    cfg = make_cfg("rot", **{"daemon.telemetry_file_mb": 1.0, "daemon.telemetry_max_total_mb": cap_mb})
    s = cli_json("run", cfg, "--duration", 4, "--json")      # up to 81 000 records of 58 B: 4.5 MiB in 1 MiB files
    w = s["telemetry_writer"]
    assert s["trip"] is None and w["state"] == "writing" and w["closed"] and w["reason"] is None
    assert w["records_written"] == s["samples"] == s["telemetry_records"]
    assert w["dropped"] == 0 and w["overruns"] == 0
    tdir = Path(s["telemetry"]).parent
    files = twr.telemetry_files(tdir)
    assert w["dir_bytes"] == sum(f["bytes"] for f in files) <= cap_mb * 2**20
    names = [Path(f["path"]).name for f in files]
    stem = names[-1].split(".")[0]
    idx = [int(n.split(".")[-2]) for n in names]
    assert idx == list(range(idx[0], idx[0] + len(idx))) and idx[0] > 1, names      # consecutive, the oldest deleted
    assert all(n.startswith(stem + ".") for n in names) and s["telemetry"] == files[-1]["path"]
    assert "daemon.log" not in names
    for f in files:
        assert os.stat(f["path"]).st_mode & 0o777 == 0o640
        assert os.stat(f["path"] + ".json").st_mode & 0o777 == 0o640
    d = np.concatenate([load_telemetry(f["path"]) for f in files])
    np.testing.assert_array_equal(d["k"], np.arange(s["samples"] - len(d), s["samples"], dtype=float))
    assert_ends_in_ramp_to_zero(d)


def test_run_below_min_free_space_keeps_control_and_reports_telemetry_stopped(make_cfg):
    cfg = make_cfg("full", **{"daemon.telemetry_min_free_mb": 1e7})       # 10 TiB: more than any disk here
    p = cli("run", cfg, "--duration", 1, "--json", check=0)
    assert "Traceback" not in p.stderr
    assert p.stderr.count("telemetry stopped") == 1, p.stderr             # one line, not one per flush
    s = json.loads(p.stdout)
    assert s["trip"] is None and s["final_output_v"] == 0.0 and s["samples"] > 20000
    w = s["telemetry_writer"]
    assert w["state"] == "stopped" and "low free space" in w["reason"] and w["since_k"] == 0
    assert w["records_written"] == 0 and w["dropped"] == s["samples"] and s["telemetry"] is None
    assert s["e_rms_nm"] is not None                                        # from the ring instead


@pytest.fixture
def immutable_dir(tmp_path):
    """A directory nobody may create files in (root too: chattr +i; else mode 0500)."""
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(d)], capture_output=True).returncode != 0:
            pytest.skip("chattr +i is not available here")
    else:
        os.chmod(d, 0o500)
    yield d
    if os.geteuid() == 0:
        subprocess.run(["chattr", "-i", str(d)], capture_output=True)
    else:
        os.chmod(d, 0o700)


def test_unwritable_telemetry_dir_is_one_line_not_a_traceback(make_cfg, immutable_dir):
    cfg = make_cfg("ro", **{"daemon.telemetry_dir": str(immutable_dir)})
    p = cli("run", cfg, "--duration", 1)
    assert p.returncode == 2, f"exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    assert "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("piezo-rt: error: ") and "cannot write telemetry" in last, p.stderr


def test_record_follows_rotation_on_a_running_daemon(make_cfg, daemons, tmp_path):
    cfg = make_cfg("rec", **{**realtime_overrides(), "daemon.telemetry_file_mb": 1.0,
                             "daemon.telemetry_max_total_mb": 4.0})      # 1 MiB: 18 078 records of 58 B
    sock, s = daemons.start(cfg)
    # the window must hold more records than a file, wherever it starts: sized by the rate the loop keeps here
    # (a loaded VM misses edges), not asserted on
    per_file = int(2**20 // trf.RECORD_DTYPE.itemsize)
    wait_samples(sock, 1000)
    t0, n0 = time.monotonic(), status(sock)["samples"]
    n1 = wait_samples(sock, n0 + RT_RATE_HZ)["samples"]
    rate = (n1 - n0) / (time.monotonic() - t0)
    seconds = int(min(30, math.ceil(1.25 * per_file / min(rate, RT_RATE_HZ))))
    out = tmp_path / "rec-out"
    out.mkdir()
    p = cli("record", "--socket", sock, "--seconds", seconds, "--out", out, check=0)
    (name,) = [f for f in os.listdir(out) if f.endswith(".npy")]
    assert sorted(os.listdir(out)) == [name, name + ".json"]                # with its sidecar
    k0 = int(name.rsplit("-k", 1)[1][:-len(".npy")])
    assert f"to {out / name}" in p.stdout
    d = load_telemetry(out / name)
    st = status(sock)
    assert len(d), (p.stdout, p.stderr, st)
    lost = st["telemetry_writer"]["dropped"] + st["telemetry_overruns"]
    edge = np.rint(d["t_s"] * RT_RATE_HZ).astype(np.int64)               # `seconds` of sample-clock time
    missed = int(np.sum(np.diff(edge)[np.diff(d["k"]) == 1] - 1))         # edges the loop took no sample at
    n = seconds * RT_RATE_HZ
    assert d["k"][0] >= k0 and d["k"][-1] <= k0 + n - 1 and edge[-1] - edge[0] < n
    assert len(d) >= n - lost - missed - (n - 1 - (edge[-1] - edge[0]))
    assert np.all(np.diff(d["k"]) > 0)
    if lost == 0 and np.all(np.diff(edge) == 1):
        np.testing.assert_array_equal(d["k"], np.arange(k0, k0 + len(d)))
    # the window spanned a rotation: the samples are in at least two telemetry files
    firsts = [float(np.load(f["path"], mmap_mode="r")["k"][0]) for f in twr.telemetry_files(Path(st["telemetry"]).parent)
              if trd.read_header_count(f["path"]) > 0]
    assert any(d["k"][0] < k <= d["k"][-1] for k in firsts), (firsts, d["k"][[0, -1]])


# ----------------------------------------------------------------------------- 8. a hostile runtime directory
def _victim(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("root only\n")
    victim.chmod(0o600)
    return victim


def test_start_refuses_a_symlinked_daemon_log(make_cfg, tmp_path):
    cfg = make_cfg("symlog")
    tel = Path(yaml.safe_load(cfg.read_text())["daemon"]["telemetry_dir"])
    tel.mkdir(mode=0o750)
    victim = _victim(tmp_path)
    (tel / "daemon.log").symlink_to(victim)
    p = cli("start", cfg)
    assert p.returncode == 2, p
    assert "daemon.log: refusing to open a symbolic link" in p.stderr and "Traceback" not in p.stderr
    assert victim.read_text() == "root only\n" and (victim.stat().st_mode & 0o777) == 0o600
    assert not os.path.exists(yaml.safe_load(cfg.read_text())["daemon"]["socket_path"])


def test_start_log_is_0640_and_shows_the_daemon_error(make_cfg, tmp_path):
    cfg = make_cfg("log0640", **{"daemon.allowed_groups": ["no-such-group-here"]})   # the daemon exits at once
    tel = Path(yaml.safe_load(cfg.read_text())["daemon"]["telemetry_dir"])
    tel.mkdir(mode=0o750)
    fd = os.open(tel / "daemon.log", os.O_WRONLY | os.O_CREAT, 0o666)
    os.fchmod(fd, 0o666)                 # a wider log of an older version is narrowed
    os.close(fd)
    p = cli("start", cfg)
    assert p.returncode == 2 and "the daemon exited with 2" in p.stderr and "no such group" in p.stderr, p
    assert (os.stat(tel / "daemon.log").st_mode & 0o777) == 0o640


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to make a directory of another uid")
def test_start_refuses_a_runtime_directory_of_another_user(make_cfg, sockdir):
    run = Path(sockdir) / "run"
    run.mkdir(mode=0o755)
    os.chown(run, 65534, 65534)
    cfg = make_cfg("hostile", **{"daemon.socket_path": str(run / "control.sock"), "daemon.lock_dir": str(run)})
    p = cli("start", cfg)
    assert p.returncode == 2, p
    assert f"{run}: owned by uid 65534" in p.stderr and "Traceback" not in p.stderr
    assert os.listdir(run) == []


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to serve a socket as another uid")
def test_start_and_stop_refuse_a_fake_daemon_of_another_user(make_cfg, sockdir):
    from hostile import fake_daemon
    os.chmod(sockdir, 0o1777)                      # sticky and world-writable, like /tmp: a trusted directory
    cfg = make_cfg("fake")
    sock = yaml.safe_load(cfg.read_text())["daemon"]["socket_path"]
    with fake_daemon(sock) as received:
        p = cli("start", cfg)
        assert p.returncode == 2, p
        assert "refusing the control socket" in p.stderr and "served by uid 65534" in p.stderr
        assert "already listening" not in p.stderr and "Traceback" not in p.stderr
        p = cli("stop", "--config", cfg)
        assert p.returncode == 2 and "refusing the control socket" in p.stderr and "stopped" not in p.stdout, p
    assert b"".join(received) == b""


def test_unknown_group_is_a_clear_error(make_cfg):
    cfg = make_cfg("nogrp", **{"daemon.allowed_groups": ["no-such-group-here"]})
    p = cli("run", cfg, "--duration", 0.1)
    assert p.returncode == 2, p
    assert "daemon.allowed_groups[0]: 'no-such-group-here' is not allowed: no such group" in p.stderr
    assert "Traceback" not in p.stderr


def _request_as(uid, gid, sock):
    """Fork, become uid:gid (gid also the only supplementary group), send status; the reply or the error."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.close(r)
            os.setgroups([gid])
            os.setgid(gid)
            os.setuid(uid)
            try:
                reply = request(sock, {"cmd": "status"}, timeout_s=30.0)
            except Exception as exc:  # noqa: BLE001 - report, never raise in the child
                reply = {"exception": type(exc).__name__, "msg": str(exc)}
            os.write(w, json.dumps(reply).encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 65536):
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return json.loads(data)


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to act as a group member")
def test_allowed_group_members_use_the_socket(make_cfg, daemons, sockdir):
    """The README's recipe: daemon.allowed_groups names the operators' group; its members connect."""
    os.chmod(sockdir, 0o755)
    run = Path(sockdir) / "run"                    # created by the daemon: 0750, of the socket's group
    cfg = make_cfg("grp", **{"daemon.socket_path": str(run / "control.sock"), "daemon.allowed_groups": ["nogroup"]},
                   **realtime_overrides())
    sock, s = daemons.start(cfg)
    st_dir, st_sock = os.stat(run), os.stat(sock)
    assert (st_dir.st_gid, st_dir.st_mode & 0o777) == (65534, 0o750)
    assert (st_sock.st_gid, st_sock.st_mode & 0o777) == (65534, 0o660)
    lock = os.path.join(os.environ["PIEZO_RT_SYSTEM_DIR"], "sim-Dev1.lock")      # machine-wide (tests/conftest.py)
    assert os.stat(lock).st_mode & 0o777 == 0o644                                 # others may lock it too
    rep = _request_as(65534, 65534, sock)                      # a member of the group
    assert rep.get("ok") is True and rep["pid"] == s["pid"], rep
    rep = _request_as(65534, 100, sock)                        # not a member (gid 100: users)
    assert rep.get("exception") == "SocketPermissionError", rep
