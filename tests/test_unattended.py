"""Safe when nobody is watching (issue 15): latched trips, one daemon per device machine-wide, `start` that
waits out its settle time, the missed-edges warning, and a sine that comes back after a trajectory.

The machine-wide directory of the locks and latches is this test's own (``system_dir``, tests/conftest.py).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from harness import REPO, _env, cli, load_telemetry, realtime_overrides, wait_dead, wait_samples
from piezo_rt import config as C
from piezo_rt import paths
from piezo_rt.control.layout import FLAG_RAMP
from piezo_rt.daemon import latch, sched
from piezo_rt.daemon.lock import DeviceLock, device_identity, device_lock
from piezo_rt.errors import DeviceBusy, UsageError

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root to act as another user")
NOBODY = 65534


def _sock(cfg):
    return yaml.safe_load(Path(cfg).read_text())["daemon"]["socket_path"]


def _one_error_line(p):
    lines = [line for line in p.stderr.splitlines() if line.startswith("piezo-rt: error:")]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    return lines[0]


# ----------------------------------------------------------------------------- 1. latched trips
def test_a_trip_is_latched_until_an_operator_clears_it(make_cfg, daemons, system_dir):
    cfg = make_cfg("drill")
    p = cli("run", cfg, "--duration", 2, "--json", faults="range@3000")
    assert p.returncode == 4, p
    summary = json.loads(p.stdout)
    rec = json.loads((Path(system_dir) / "sim-Dev1.trip").read_text())
    assert "sensor out of range" in rec["trip"] and rec["trip_k"] == 3000 and rec["exit_code"] == 4
    assert rec["trip_capture"] == summary["trip_capture"] and os.path.exists(rec["trip_capture"])
    assert set(rec["values"]) == {"y_nm", "yr_nm", "e_nm", "u_v"} and rec["config"] == str(cfg)
    assert rec["pid"] != os.getpid() and rec["time"]

    for cmd in (("start", cfg), ("run", cfg, "--duration", 0.2)):          # both refuse, before anything runs
        p = cli(*cmd)
        assert p.returncode == 4, p
        line = _one_error_line(p)
        assert "device sim-Dev1 is latched after a safety trip: sensor out of range" in line
        assert f"piezo-rt clear --config {cfg}" in line and "capture " in line
        assert not os.path.exists(_sock(cfg))

    p = cli("status", "--config", cfg)                  # no daemon: the last one's exit and the latched trip
    assert p.returncode == 2 and "no piezo-rt daemon listening" in _one_error_line(p), p
    assert "exited with 4" in p.stdout and "trip: sensor out of range" in p.stdout, p.stdout
    assert "latched trip on device sim-Dev1" in p.stdout
    js = json.loads(cli("status", "--config", cfg, "--json").stdout)
    assert js["last_exit"]["exit_code"] == 4 and js["latched"]["trip_k"] == 3000

    p = cli("clear", "--config", cfg, check=0)
    assert "cleared the trip latched on device sim-Dev1: sensor out of range" in p.stdout
    assert "cleared the trip" in p.stderr                         # logged
    assert not (Path(system_dir) / "sim-Dev1.trip").exists()
    cleared = (Path(os.environ["STATE_DIRECTORY"]) / "trips-cleared.log").read_text().splitlines()
    assert len(cleared) == 1 and json.loads(cleared[0])["trip_k"] == 3000
    assert "no trip is latched on device sim-Dev1" in cli("clear", "--config", cfg, check=0).stdout

    sock, s = daemons.start(cfg)                        # works again
    assert s["state"] == "running" and s["trip"] is None


def test_start_waits_out_its_settle_time_and_reports_a_trip_in_it(make_cfg, system_dir, base_cfg):
    settle_s = base_cfg["daemon"]["start_settle_s"]                  # the preset's 1 s, not the harness's 0.1 s
    assert settle_s >= 1.0
    cfg = make_cfg("settle", **{"daemon.start_settle_s": settle_s})
    p = cli("start", cfg, faults="range@2000")
    assert p.returncode == 4, p
    line = _one_error_line(p)
    assert "the daemon tripped" in line and "sensor out of range" in line and "the trip is latched" in line
    assert "piezo-rt started" not in p.stdout
    assert (Path(system_dir) / "sim-Dev1.trip").exists()


def test_a_start_interrupted_while_the_daemon_settles_leaves_no_daemon(make_cfg, system_dir):
    import signal
    from harness import PIEZO_RT, poll, request
    cfg = make_cfg("interrupted", **{"daemon.start_settle_s": 60.0})
    sock = yaml.safe_load(Path(cfg).read_text())["daemon"]["socket_path"]

    def state():
        try:
            return request(sock, {"cmd": "status", "only": "state"}, timeout_s=10.0)
        except Exception:           # not listening yet
            return {}
    p = subprocess.Popen(PIEZO_RT + ["start", str(cfg)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=_env(), cwd=str(REPO))
    try:
        poll(lambda: state().get("state") == "running", "the daemon running")
        pid = state()["pid"]
        p.send_signal(signal.SIGINT)               # Ctrl-C while start waits out the settle time
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, (out, err)
    assert wait_dead(pid), "start was interrupted but its daemon runs on"
    assert "Traceback" not in err
    assert latch.last_exit("sim-Dev1")["pid"] == pid        # it ended through its ramp, not killed


def test_stopping_is_not_latched(make_cfg, system_dir):
    cfg = make_cfg("clean")
    cli("run", cfg, "--duration", 0.2, check=0)
    assert not (Path(system_dir) / "sim-Dev1.trip").exists()
    rec = latch.last_exit("sim-Dev1")
    assert rec["exit_code"] == 0 and rec["trip"] is None and "latch" not in rec


def test_a_latch_of_root_stops_another_user_and_only_root_clears_it(tmp_path, system_dir):
    cfg = C.load(REPO / "configs" / "sim.yaml")
    ident = device_identity(cfg.daq)
    latch.write_latch(ident, {"trip": "sensor out of range", "pid": 1, "config": "x.yaml"})
    os.chmod(system_dir, 0o1777)
    code = textwrap.dedent(f"""
        import os, sys
        from piezo_rt.daemon import latch
        from piezo_rt.errors import TripLatched, UsageError
        os.setgroups([]); os.setgid({NOBODY}); os.setuid({NOBODY})
        try:
            latch.refuse_if_latched({ident!r})
        except TripLatched as exc:
            print("refused:", exc)
        try:
            latch.clear_latch({ident!r})
        except UsageError as exc:
            print("clear:", exc)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=_env())
    assert "refused: device sim-Dev1 is latched after a safety trip: sensor out of range" in r.stdout, r
    assert "clear:" in r.stdout and "only that user or root may clear it" in r.stdout, r
    assert latch.read_latch(ident) is not None
    assert latch.clear_latch(ident)["trip"] == "sensor out of range"


def test_a_symlink_at_the_latch_or_the_lock_is_refused_in_one_line(make_cfg, system_dir, tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("keep\n")
    cfg = make_cfg("sym")
    for name, needle in (("sim-Dev1.lock", "symbolic link"), ("sim-Dev1.trip", "symbolic link")):
        link = Path(system_dir) / name
        link.symlink_to(victim)
        p = cli("run", cfg, "--duration", 0.1)
        assert p.returncode == 2, p
        assert needle in _one_error_line(p) and str(link) in p.stderr
        link.unlink()
    assert victim.read_text() == "keep\n"


# ----------------------------------------------------------------------------- 2. one daemon per device
def test_the_lock_is_the_devices_identity_in_the_system_dir(system_dir):
    cfg = C.load(REPO / "configs" / "sim.yaml")
    lk = device_lock(cfg.daq)
    assert lk.path == os.path.join(system_dir, "sim-Dev1.lock") and lk.device == "sim-Dev1"
    assert paths.system_dir() == Path(system_dir)
    with lk:
        with pytest.raises(DeviceBusy, match=f"device sim-Dev1 is already driven by piezo-rt pid {os.getpid()}"):
            device_lock(C.replace(cfg, **{"daemon.lock_dir": "/elsewhere"}).daq).acquire()
    assert (os.stat(lk.path).st_mode & 0o777) == 0o644        # others may open it to lock it


def test_daqmx_identity_is_the_serial_number(fake_daqmx, system_dir):
    cfg = C.replace(C.load(REPO / "configs" / "sim.yaml"), **{"daq.backend": "daqmx"})
    assert device_identity(cfg.daq) == "ni-0FA4E000"           # the fake driver's DAQmx_Dev_SerialNum


def test_a_system_dir_others_may_write_and_not_sticky_is_refused(tmp_path, monkeypatch):
    d = tmp_path / "sys"
    d.mkdir(mode=0o777)
    os.chmod(d, 0o777)                                          # world-writable, not sticky
    monkeypatch.setenv(paths.SYSTEM_DIR_ENV, str(d))
    with pytest.raises(UsageError, match="the system-wide lock directory: .* not sticky.*1777"):
        DeviceLock(d / "sim-Dev1.lock").acquire()


@needs_root
def test_a_second_daemon_with_another_lock_dir_as_another_user_is_refused(make_cfg, daemons, tmp_path, sockdir):
    cfg1 = make_cfg("one", lock_dir=tmp_path / "lock-a", **realtime_overrides())
    sock1, s = daemons.start(cfg1)
    pid = s["pid"]
    k0 = wait_samples(sock1, 100)["samples"]

    cfg2 = make_cfg("two", lock_dir=tmp_path / "lock-b")       # root, another lock_dir
    p = cli("run", cfg2, "--duration", 1)
    assert p.returncode == 2 and f"already driven by piezo-rt pid {pid}" in _one_error_line(p), p

    # nobody, with its own directories and lock_dir, from another working directory
    home = Path(sockdir) / "nobody"
    home.mkdir()
    os.chmod(sockdir, 0o755)
    data = yaml.safe_load(Path(cfg2).read_text())
    data["daemon"].update(socket_path=str(home / "c.sock"), lock_dir=str(home / "lock"),
                          telemetry_dir=str(home / "tel"))
    cfg3 = home / "nobody.yaml"
    cfg3.write_text(yaml.safe_dump(data))
    os.chown(home, NOBODY, NOBODY)
    os.chmod(cfg3, 0o644)
    code = textwrap.dedent(f"""
        import os, sys
        from piezo_rt.cli.parser import main                    # imported before we lose /root (the stdlib's home)
        import fractions, piezo_rt.daemon.process, piezo_rt.daemon.latch  # noqa: F401 (lazily imported stdlib)
        os.setgroups([]); os.setgid({NOBODY}); os.setuid({NOBODY})
        os.chdir({str(home)!r})
        sys.exit(main(["run", {str(cfg3)!r}, "--duration", "1"]))
    """)
    env = dict(_env(), HOME=str(home), XDG_RUNTIME_DIR=str(home), XDG_STATE_HOME=str(home))
    env.pop("STATE_DIRECTORY", None)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env,
                       cwd=str(home))
    assert r.returncode == 2, r
    assert f"already driven by piezo-rt pid {pid}" in _one_error_line(r), r.stderr
    assert not (home / "c.sock").exists()
    s1 = wait_samples(sock1, k0 + 100)
    assert s1["state"] == "running" and s1["pid"] == pid


# ----------------------------------------------------------------------------- 4. missed clock edges
def test_the_missed_edges_warning_names_the_cause_and_the_settings():
    d = C.DaemonConfig()
    assert sched.missed_edges_warning(10, 1000, d) is None                    # 1 %: not more than 1 %
    w = sched.missed_edges_warning(11, 1000, d)
    assert w.startswith("1.1 % of the clock edges were missed (11 of 1000)")
    assert "daemon.rt_priority" in w and "daemon.cpu" in w and "did not get a CPU in time" in w
    assert sched.missed_edges_warning(500, 1000, d, clock="virtual") is None
    tuned = C.replace(C.load(REPO / "configs" / "sim.yaml"), **{"daemon.rt_priority": 40, "daemon.cpu": 1}).daemon
    w = sched.missed_edges_warning(500, 1000, tuned)
    assert "daemon.rt_priority (" not in w and "pin the loop" not in w


def test_the_summary_warns_of_missed_edges(make_cfg):
    over = realtime_overrides()
    cfg = make_cfg("miss", **over)
    p = cli("run", cfg, "--duration", 1, faults="stalls@500:20:100:30")      # 600 of ~5600 edges: > 1 %
    assert p.returncode == 0, p
    assert "warning: " in p.stdout and "% of the clock edges were missed" in p.stdout
    assert "daemon.rt_priority" in p.stdout and "daemon.cpu" in p.stdout


# ----------------------------------------------------------------------------- 5. back from a trajectory
def test_leaving_a_trajectory_restores_the_sine_bumplessly(make_cfg, daemons):
    from piezo_rt.daemon.client import Client
    cfg = make_cfg("traj")
    sock, s = daemons.start(cfg)
    c = Client(cfg)
    c.set({"reference.amplitude_nm": 300.0, "reference.offset_nm": 500.0})
    wait_samples(sock, s["samples"] + 2000)
    traj = 2000.0 + 200.0 * np.sin(2 * np.pi * np.arange(500) / 500)
    r1 = c.load_trajectory(traj, 500.0)
    wait_samples(sock, r1["sample"] + 3000)
    r2 = c.set({"reference.kind": "sine"})
    assert r2["restart"] and r2["applied"]["reference.amplitude_nm"] == 300.0
    ref = c.status().reference
    assert (ref["kind"], ref["amplitude_nm"], ref["offset_nm"]) == ("sine", 300.0, 500.0)
    k2 = r2["sample"]
    wait_samples(sock, k2 + 40000)
    summary = c.stop()
    assert wait_dead(s["pid"])
    tel = load_telemetry(summary.telemetry)
    track = (tel["flags"].astype(np.int64) & FLAG_RAMP) == 0
    yr, k = tel["yr_nm"], tel["k"]
    slew = C.load(cfg).reference.slew_nm_s / C.load(cfg).daq.sample_rate_hz
    into = (k[1:] > r1["sample"]) & track[1:]                                  # into the trajectory and back
    # bumpless (virtual clock: no gaps); 1e-3 nm: the telemetry's float32 y_r resolves ~3e-5 nm at 300 nm
    assert np.all(np.abs(np.diff(yr.astype(np.float64)))[into] <= slew + 1e-3)
    after = yr[(k > k2 + 30000) & track]                                      # the transition is over
    assert after.max() == pytest.approx(800.0, abs=5.0) and after.min() == pytest.approx(200.0, abs=5.0)


# ----------------------------------------------------------------------------- 3. piezo-rt-zero
def _daqmx_text():
    return ("daq:\n  backend: daqmx\n  device: Dev1\n  ao_channel: Dev1/ao1\n  ao_min_v: -2.0\n  ao_max_v: 10.0\n"
            "  timeout_s: 1.0\nsafety:\n  ramp_down_s: 0.05\n")


@pytest.mark.parametrize("how", ["over_1_mib", "truncated"])
def test_zero_reads_the_daq_section_of_a_config_it_cannot_load(tmp_path, how):
    from piezo_rt.daemon import zero
    p = tmp_path / "cfg.yaml"
    if how == "over_1_mib":
        p.write_text(_daqmx_text() + "controller:\n  law: pi\n" + ("# padding\n" * 200000))
        assert p.stat().st_size > C.MAX_CONFIG_BYTES
    else:
        p.write_text(_daqmx_text() + "controller:\n  law: pi\n  pi:\n    kp_v_per_nm: [1, 2")
    with pytest.raises(C.ConfigError):
        C.load(p)
    (t,) = zero.rescue_targets(p)
    assert (t.ao_channel, t.ao_min_v, t.ao_max_v) == ("Dev1/ao1", -2.0, 10.0)


def test_zero_reads_a_huge_file_in_bounds(tmp_path):
    from piezo_rt.daemon import zero
    p = tmp_path / "cfg.yaml"
    with open(p, "w") as f:
        f.write("controller:\n  law: pi\n")
        f.write("x" * (3 << 20) + "\n")                       # a 3 MiB line, cut into bounded pieces
        f.write(_daqmx_text())
    (t,) = zero.rescue_targets(p)
    assert t.ao_channel == "Dev1/ao1"


def test_zero_finds_the_ao_the_last_daemon_recorded(tmp_path):
    from piezo_rt.daemon import zero
    p = tmp_path / "cfg.yaml"
    p.write_text(_daqmx_text())
    cfg = C.load(p)
    latch.write_daemon_record(p, {"device": "ni-0FA4E000", "daq": C.to_dict(cfg)["daq"]})
    p.write_bytes(b"\x00" * 10)                              # the config is now garbage: nothing in it
    assert zero.rescue_targets(p) == []
    t = zero.recorded_target(p)
    assert t is not None and t.ao_channel == "Dev1/ao1" and t.ao_max_v == 10.0
    assert zero.recorded_target(tmp_path / "other.yaml") is None    # another config's record is not used


def test_zero_of_a_broken_config_zeroes_the_recorded_ao_and_exits_5(tmp_path, fake_daqmx_env):
    from piezo_rt.fakedaq.build import read_ao_log
    p = tmp_path / "cfg.yaml"
    p.write_text(_daqmx_text())
    latch.write_daemon_record(p, {"daq": C.to_dict(C.load(p))["daq"]})
    p.write_text("daq: [\n")
    log = tmp_path / "ao.bin"
    r = subprocess.run([sys.executable, "-m", "piezo_rt.daemon.zero", str(p)], capture_output=True, text=True,
                       timeout=120, env=fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_NO_INTERNAL="1"))
    assert r.returncode == 5, r.stderr
    assert "from the daq: section its last daemon recorded" in r.stderr and "Traceback" not in r.stderr
    assert read_ao_log(log).tolist() == [0.0]


def test_the_daemon_records_its_daq_section_for_zero(make_cfg):
    cfg = make_cfg("rec")
    cli("run", cfg, "--duration", 0.1, check=0)
    rec = latch.read_daemon_record(cfg)
    assert rec["daq"]["device"] == "Dev1" and rec["device"] == "sim-Dev1"
