"""The operator's tools against a running daemon: the Python Client, the telemetry stream, the scope,
triggered captures, trip captures and trajectories loaded at run time — on the simulated backend and
through the NI-DAQmx backend on the fake driver.

Daemons are started as in tests/test_daemon.py (own socket, lock and telemetry directories in tmp_path,
a --duration, always cleaned up); nothing is asserted on the clock: waits poll with generous timeouts.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import pydoc
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import piezo_rt
from piezo_rt import config as C
from piezo_rt.daemon.client import Capture, Client, Status, Summary
from piezo_rt.errors import EXIT_USAGE, NoEvent, RequestError
from piezo_rt.runtime import recfile as trf
from piezo_rt.runtime import writer as twr

from piezo_rt.control.layout import FLAG_RAMP, FLAG_TRIP

from harness import (RT_RATE_HZ, assert_contiguous, cli, cli_json, load_telemetry, realtime_overrides, wait_dead,
                     wait_samples)

TIMEOUT_S = 60.0


def _read_until(stream, n):
    blocks, got = [], 0
    while got < n:
        b = stream.read(timeout_s=TIMEOUT_S)
        assert b is not None, "the stream ended early"
        blocks.append(b)
        got += len(b)
    return np.concatenate(blocks)


def _rows_at(d, k):
    """Telemetry records at the samples k (all must be there)."""
    idx = np.searchsorted(d["k"], k)
    assert np.all(d["k"][idx] == k)
    return d[idx]


def _exercise(cfg, sock, pid, backend, tmp_path):
    """Status, set, stream, record, capture, scope, a trajectory and stop through one Client; checks each."""
    c = Client(cfg)
    assert c.socket_path == sock
    wait_samples(sock, 2000)

    # status: a typed object with the fields of `status --json`
    s = c.status()
    assert isinstance(s, Status) and s.state == "running" and s.pid == pid and s.backend == backend
    assert s.extra == {} and s["e_rms_nm"] == s.e_rms_nm
    js = cli_json("status", "--config", cfg, "--json")
    assert set(js) == {f.name for f in dataclasses.fields(Status)} - {"extra"}
    assert s.loop_busy_ns > 0 and s.loop_busy_ns_per_sample > 0 and s.trip_capture is None

    # set: dotted keys, validated; a refusal names the key and the range and changes nothing
    rep = c.set(**{"controller.pi.kp_v_per_nm": 1e-6})
    assert rep["applied"] == {"controller.pi.kp_v_per_nm": 1e-6} and rep["sample"] > 0
    assert c.set(reference__freqs_hz=2.0)["applied"] == {"reference.freqs_hz": 2.0}
    with pytest.raises(RequestError) as ei:
        c.set({"controller.rho2": -1, "reference.amplitude_nm": 100})
    assert ei.value.key == "controller.rho2" and ei.value.allowed == "must be in [0, 20] (V)"
    assert ei.value.exit_code == EXIT_USAGE
    assert c.status().reference["amplitude_nm"] == 312.5

    # stream: decimated blocks of the channels asked for, k first
    st = c.stream(["y_nm", "yr_nm", "u_v"], decimate=10)
    assert st.fields == ("k", "y_nm", "yr_nm", "u_v") and st.sample_rate_hz == RT_RATE_HZ
    early = _read_until(st, 300)
    assert np.all(early["k"] % 10 == 0) and np.all(np.diff(early["k"]) > 0)
    if st.lost_blocks == 0:
        np.testing.assert_array_equal(np.diff(early["k"]), 10.0)
    assert c.status().streams == 1

    # record: the next 0.5 s of sample-clock time, lossless from the files (fewer samples if the loop misses edges)
    d = c.record(0.5)
    edge = np.rint(d["t_s"] * RT_RATE_HZ).astype(np.int64)
    assert d.dtype == trf.RECORD_DTYPE and edge[-1] - edge[0] < RT_RATE_HZ // 2
    np.testing.assert_array_equal(d["k"], np.arange(d["k"][0], d["k"][0] + len(d)))
    if np.all(np.diff(edge) == 1):                      # no edge missed (the loop kept up)
        assert len(d) == RT_RATE_HZ // 2

    # a triggered capture of the next sample with yr > 500 nm, 0.1 s before and 0.05 s after
    cap = c.capture("yr_nm>500", pre_s=0.1, post_s=0.05, timeout_s=TIMEOUT_S)
    assert isinstance(cap, Capture) and cap.complete and cap.reason is None
    assert cap.data.dtype == trf.RECORD_DTYPE
    i_trig = int(np.searchsorted(cap.data["k"], cap.trigger_k))
    assert cap.data["yr_nm"][i_trig] > 500.0
    if cap.lost_samples == 0:                           # the stream kept up (it does, unless the VM stalls)
        np.testing.assert_array_equal(cap.data["k"], np.arange(cap.trigger_k - 500, cap.trigger_k + 251, dtype=float))
    with pytest.raises(NoEvent):
        c.capture("yr_nm>1e6", pre_s=0.0, post_s=0.0, timeout_s=0.5)
    cli_cap = tmp_path / "cap.npy"
    p = cli("record", "--config", cfg, "--trigger", "yr_nm<100", "--pre", 0.05, "--post", 0.02, "--out", cli_cap,
            "--timeout", TIMEOUT_S, check=0)
    cd = np.load(cli_cap)
    assert f"to {cli_cap}" in p.stdout and cd.dtype == trf.RECORD_DTYPE and (cli_cap.stat().st_mode & 0o777) == 0o640
    side = json.loads(Path(str(cli_cap) + ".json").read_text())          # every file record writes: a sidecar
    assert side["kind"] == "record" and side["file"] == "cap.npy" and side["metadata"]["trigger"] == "yr_nm<100"
    k_trig = int(p.stdout.split(" at sample ")[1].split(":")[0])
    assert cd["yr_nm"][cd["k"] == k_trig][0] < 100.0
    if "lost" not in p.stderr:
        assert len(cd) == 250 + 100 + 1 and cd["k"][250] == k_trig
    bad = cli("record", "--config", cfg, "--trigger", "__import__('os')>1", "--out", tmp_path / "x.npy")
    assert bad.returncode == 2 and "not allowed" in bad.stderr and not (tmp_path / "x.npy").exists()

    # the scope: one PNG without a display, its lines are the streamed data
    from piezo_rt.tools import scope
    snap = scope.snapshot(c, tmp_path / "scope.png", seconds=0.5, decimate=2)
    data = snap["data"]
    assert snap["samples"] == len(data) == 1250 and np.all(data["k"] % 2 == 0)
    for f in ("y_nm", "yr_nm", "e_nm", "u_v", "latency_us"):
        x, y = snap["lines"][f].get_data()
        assert len(y) == len(data) and np.array_equal(y, data[f]) and np.array_equal(x, data["t_s"])
    png = tmp_path / "scope.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    p = cli("scope", "--config", cfg, "--png", tmp_path / "cli.png", "--seconds", 0.3, check=0)
    assert "wrote" in p.stdout and (tmp_path / "cli.png").stat().st_size > 1000
    import matplotlib.image
    img = matplotlib.image.imread(str(tmp_path / "cli.png"))
    assert (img[..., :3] < 0.5).any(), "the PNG has no traces"

    # a trajectory: 2000 nm away from the sine, so only the transition keeps it bumpless
    traj = 2000.0 + 200.0 * np.sin(2 * np.pi * np.arange(500) / 500)         # 1 s at 500 Hz
    r1 = c.load_trajectory(traj, 500.0)
    assert r1["restart"] and r1["trajectory"]["bank"] == 1 and r1["trajectory"]["samples"] == 500
    k1 = r1["sample"]
    t = c.status().trajectory
    assert t["samples"] == 500 and t["rate_hz"] == 500.0 and t["source"] == "<uploaded>"
    assert t["min_nm"] == pytest.approx(1800.0) and t["state"] in ("transition", "playing")
    for bad, needle in ((traj + 2e5, "stroke"), (np.array([2000.0, 9000.0]), "reference.slew_nm_s")):
        with pytest.raises(RequestError, match=needle) as ei:
            c.load_trajectory(bad, 500.0)
        assert ei.value.key == "reference.file" and ei.value.allowed
    with pytest.raises(RequestError, match="daq.sample_rate_hz"):
        c.load_trajectory(traj, 10 * RT_RATE_HZ)
    with pytest.raises(RequestError, match="max_trajectory_samples"):
        c.load_trajectory(np.full(5001, 2000.0), 500.0)
    assert c.status().trajectory["bank"] == 1           # the refusals changed nothing
    wait_samples(sock, k1 + RT_RATE_HZ)
    # the command slew through the feedforward gain: tighten the limit, then a trajectory above it is refused
    c.set({"safety.slew_v_per_s": 0.5})                 # 0.5 V/s x 10000 nm/V = 5000 nm/s
    with pytest.raises(RequestError, match="safety.slew_v_per_s"):
        c.load_trajectory(np.array([2000.0, 2020.0]), 500.0)       # 10 000 nm/s
    # from a file, through the CLI (read by the CLI and uploaded): bank 0
    f = tmp_path / "traj.txt"
    f.write_text("\n".join(str(v) for v in (2100.0, 2104.0, 2108.0, 2104.0)) + "\n")
    p = cli("set", "--config", cfg, f"reference.file={f}", "reference.file_rate_hz=250", check=0)
    assert "trajectory: 4 samples at 250 Hz" in p.stdout
    t2 = c.status().trajectory
    assert t2["bank"] == 0 and t2["source"] == str(f)
    k2 = t2["loaded_k"]
    wait_samples(sock, k2 + RT_RATE_HZ // 2)
    r3 = c.set({"reference.kind": "sine", "reference.offset_nm": 312.5, "reference.amplitude_nm": 312.5})
    assert r3["restart"] and c.status().trajectory is None
    k3 = r3["sample"]
    wait_samples(sock, k3 + RT_RATE_HZ // 2)

    # stop: the summary, and the open stream ends after the last samples
    summary = c.stop()
    assert isinstance(summary, Summary) and summary.state == "stopped" and summary.final_output_v == 0.0
    assert summary.trip is None and summary.trip_capture is None
    rest = []
    while (b := st.read(timeout_s=TIMEOUT_S)) is not None:
        rest.append(b)
    assert st.ended
    streamed = np.concatenate([early] + rest)
    assert wait_dead(pid)

    tel = load_telemetry(summary.telemetry)
    assert_contiguous(tel)
    # everything streamed is the telemetry, exactly
    for name in ("y_nm", "yr_nm", "u_v"):
        want = _rows_at(tel, streamed["k"])[name]                       # the file's float32 of the same sample
        np.testing.assert_array_equal(streamed[name].astype(want.dtype), want)
    if st.lost_blocks == 0 and st.skipped == 0:
        assert streamed["k"][-1] == (summary.samples - 1) // 10 * 10
    for f_ in ("y_nm", "yr_nm", "e_nm", "u_v", "latency_us"):
        want = _rows_at(tel, data["k"])[f_]
        np.testing.assert_array_equal(data[f_].astype(want.dtype), want)
    np.testing.assert_array_equal(d, _rows_at(tel, d["k"]))
    np.testing.assert_array_equal(cap.data, _rows_at(tel, cap.data["k"]))

    # bumpless: y_r never steps by more than the transition's slew (40 nm a clock edge at 2e5 nm/s), though the
    # trajectory starts 1400 nm above the sine and the sine comes back from 2100 nm (late samples: the
    # reference keeps time with the sample clock, so a sample after missed edges moves as far as they allow)
    yr = tel["yr_nm"]
    slew_step = 2e5 / RT_RATE_HZ
    edges = np.round(np.diff(tel["t_s"]) * RT_RATE_HZ)
    track = (tel["flags"].astype(int)[1:] & FLAG_RAMP) == 0
    ulp = 2 * float(np.spacing(np.abs(yr).max()))                 # the file's y_r is a float32: its resolution
    assert np.all(np.abs(np.diff(yr.astype(np.float64)))[track] <= slew_step * edges[track] * (1 + 1e-9) + ulp)
    # after its transition the trajectory plays from its first sample, each held 10 clock edges (its time is
    # the sample clock's: t_s, which jumps over missed edges)
    def played(start, stop, values, edges_per_sample):
        """yr[start:stop] is the trajectory from its first sample on the sample clock: its index is
        (edges since it started) // edges_per_sample; the edges missed just before `start` (a stall across the
        transition's end) may already have been spent on it, so the first sample may have been skipped."""
        t = tel["t_s"]
        e = np.round((t[start:stop] - t[start]) * RT_RATE_HZ).astype(np.int64)
        missed = max(int(round((t[start] - t[start - 1]) * RT_RATE_HZ)) - 1, 0)
        values = np.asarray(values).astype(yr.dtype)               # as the file holds them (float32)
        fits = [o for o in range(edges_per_sample + missed)
                if np.array_equal(yr[start:stop], values[((e + o) // edges_per_sample) % len(values)])]
        assert fits, (start, stop, missed)
        assert stop - start > 1000

    def transition_end(k_from, values):
        """The first row from k_from on whose y_r is one of the trajectory's samples."""
        return int(np.flatnonzero((tel["k"] >= k_from) & np.isin(yr, np.asarray(values).astype(yr.dtype)))[0])

    start = transition_end(k1 - 200, traj)
    assert start <= k1 + 2 * 1500 / slew_step
    played(start, k2 - 200, traj, 10)
    file_values = np.array([2100.0, 2104.0, 2108.0, 2104.0])     # the file's: 4 samples at 250 Hz
    start2 = transition_end(k2 - 200, file_values)
    assert start2 <= k2 + 100
    played(start2, k3 - 200, file_values, 20)
    return summary


def test_client_stream_scope_capture_and_trajectories_on_the_simulated_backend(make_cfg, daemons, tmp_path):
    cfg = make_cfg("op", **realtime_overrides(), **{"reference.slew_nm_s": 2e5,
                                                    "daemon.max_trajectory_samples": 5000})
    sock, s = daemons.start(cfg)
    _exercise(cfg, sock, s["pid"], "sim", tmp_path)


def test_client_stream_scope_capture_and_trajectories_through_the_daqmx_backend(make_cfg, daemons, tmp_path,
                                                                              fake_daqmx_lib, monkeypatch):
    monkeypatch.setenv("FAKE_DAQMX_CLOCK", "realtime")          # the fake driver paces its sample clock
    for var in ("FAKE_DAQMX_FAULTS", "FAKE_DAQMX_AO_LOG"):
        monkeypatch.delenv(var, raising=False)
    cfg = make_cfg("opdaq", **realtime_overrides(), **{"daq.backend": "daqmx", "reference.slew_nm_s": 2e5,
                                                       "daemon.max_trajectory_samples": 5000})
    sock, s = daemons.start(cfg)
    assert s["backend"] == "daqmx"
    _exercise(cfg, sock, s["pid"], "daqmx", tmp_path)


# ----------------------------------------------------------------------------- trip captures
def _check_trip_capture(summary, at, rate, pre_s=0.5):
    path = summary["trip_capture"]
    assert path and Path(path).parent == Path(summary["telemetry"]).parent, summary
    assert Path(path).name == Path(summary["telemetry"]).name[:-4] + f"-trip-k{at}.npy"
    assert os.stat(path).st_mode & 0o777 == 0o640 and os.stat(path + ".json").st_mode & 0o777 == 0o640
    d = np.load(path)
    assert d.dtype == trf.RECORD_DTYPE
    np.testing.assert_array_equal(d["k"], np.arange(at - int(pre_s * rate), summary["samples"], dtype=float))
    f = d["flags"].astype(np.int64)
    i = int(np.searchsorted(d["k"], at))
    assert not np.any(f[:i] & FLAG_TRIP) and np.all(f[i:] & FLAG_TRIP) and d["u_v"][-1] == 0.0
    np.testing.assert_array_equal(d.view("u1"), load_telemetry(summary["telemetry"])[-len(d):].view("u1"))   # bytes
    side = json.loads(Path(path + ".json").read_text())
    assert side["file"] == Path(path).name and side["metadata"]["trip_k"] == at
    assert path in [x["path"] for x in twr.telemetry_files(Path(path).parent)]    # retention counts it


def test_a_trip_leaves_its_last_half_second_in_a_file(make_cfg, base_cfg):
    cfg = make_cfg("tripcap")
    p = cli("run", cfg, "--duration", 2, "--json", faults="range@15000")
    assert p.returncode == 4, p.stderr[-2000:]
    s = json.loads(p.stdout)
    assert "sensor out of range" in s["trip"]
    _check_trip_capture(s, 15000, base_cfg["daq"]["sample_rate_hz"])


def test_a_driver_error_trip_leaves_a_capture_through_the_daqmx_backend(make_cfg, base_cfg, fake_daqmx_lib,
                                                                       monkeypatch):
    monkeypatch.setenv("FAKE_DAQMX_FAULTS", "read_error@15000")
    monkeypatch.setenv("FAKE_DAQMX_CLOCK", "virtual")
    cfg = make_cfg("tripdaq", **{"daq.backend": "daqmx", "daemon.trip_capture_s": 0.25})
    p = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "run", str(cfg), "--duration", "2", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 3, p.stderr[-2000:]
    s = json.loads(p.stdout)
    assert "-200279" in s["trip"]
    _check_trip_capture(s, 15000, base_cfg["daq"]["sample_rate_hz"], pre_s=0.25)


def test_no_trip_capture_when_disabled_or_after_a_normal_stop(make_cfg):
    s = cli_json("run", make_cfg("nocap"), "--duration", 0.5, "--json")
    assert s["trip"] is None and s["trip_capture"] is None
    p = cli("run", make_cfg("nocap0", **{"daemon.trip_capture_s": 0.0}), "--duration", 1, "--json", faults="nan@3000")
    s = json.loads(p.stdout)
    assert p.returncode == 4 and s["trip_capture"] is None
    assert [f for f in os.listdir(Path(s["telemetry"]).parent) if "-trip-" in f] == []


# ----------------------------------------------------------------------------- config and start-up checks
def test_trip_capture_is_at_most_the_ring(tmp_path):
    with pytest.raises(C.ConfigError, match="daemon.trip_capture_s: 5.0 is not allowed: must be <= daemon.ring_seconds"):
        C.replace(C.load(C.default_config()), **{"daemon.trip_capture_s": 5.0})


def test_a_start_file_is_checked_like_an_upload(make_cfg, tmp_path):
    f = tmp_path / "far.txt"
    f.write_text("0\n1e6\n")
    p = cli("run", make_cfg("farfile", **{"reference.kind": "file", "reference.file": str(f),
                                          "reference.file_rate_hz": 100.0, "reference.amplitude_nm": 1.0,
                                          "reference.offset_nm": 0.0}), "--duration", 0.1)
    assert p.returncode == 2 and "reference.file" in p.stderr and "stroke" in p.stderr and "Traceback" not in p.stderr
    f.write_text("\n".join(["100"] * 30) + "\n")
    p = cli("run", make_cfg("longfile", **{"reference.kind": "file", "reference.file": str(f),
                                           "reference.file_rate_hz": 100.0, "daemon.max_trajectory_samples": 20}),
            "--duration", 0.1)
    assert p.returncode == 2 and "daemon.max_trajectory_samples (20)" in p.stderr
    f.write_text("0.2\n0.4\n0.6\n")                     # scaled by amplitude_nm 312.5 and offset 312.5: fine
    s = cli_json("run", make_cfg("okfile", **{"reference.kind": "file", "reference.file": str(f),
                                              "reference.file_rate_hz": 100.0}), "--duration", 0.2, "--json")
    assert s["trip"] is None and s["trajectory"]["samples"] == 3 and s["trajectory"]["source"] == str(f)


def test_set_reference_file_without_samples_is_refused(make_cfg, daemons):
    """A raw request naming a file: the daemon reads no files for a client (it may be root)."""
    from piezo_rt.daemon.connection import request
    cfg = make_cfg("nofile", **realtime_overrides())
    sock, _ = daemons.start(cfg)
    rep = request(sock, {"cmd": "set", "values": {"reference.file": "/etc/shadow", "reference.file_rate_hz": 10}})
    assert rep["ok"] is False and rep["key"] == "reference.file" and "reads no files" in rep["error"]
    rep = request(sock, {"cmd": "set", "values": {"reference.kind": "file"}})
    assert rep["ok"] is False and rep["key"] == "reference.file"


# ----------------------------------------------------------------------------- the public API
def test_import_piezo_rt_stays_cheap_and_exposes_client():
    code = ("import sys, piezo_rt; heavy = [m for m in ('numpy', 'numba', 'scipy', 'yaml', 'piezo_rt.daemon') "
            "if m in sys.modules]; print(heavy); from piezo_rt import Client; print(Client.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout.split()
    assert out == ["[]", "piezo_rt.daemon.client"]
    assert piezo_rt.Client is Client and "Client" in dir(piezo_rt)


def test_help_documents_every_method_with_units():
    text = pydoc.render_doc(piezo_rt.Client, renderer=pydoc.plaintext)
    units = {"status": None, "state": "(s)", "set": "Hz", "record": "(s)", "recording": "(s)", "stream": "(s", "capture": "(s",
             "load_trajectory": "(Hz)", "stop": "0 V", "telemetry_info": "(Hz)", "close": None,
             "move": "(nm)", "move_by": "(nm)", "wait_on_target": "(s)", "stop_motion": "(nm)", "scan": "(Hz)",
             "motion": "(nm)", "learning_table": "(V)", "save_learning_table": None, "load_learning_table": None}
    public = {n for n, m in inspect.getmembers(Client, inspect.isfunction) if not n.startswith("_")}
    assert public == set(units)
    for name, unit in units.items():
        doc = inspect.getdoc(getattr(Client, name))
        assert doc and len(doc) > 40, name
        assert name in text
        if unit:
            assert unit in doc, (name, unit)
    assert "nm" in inspect.getdoc(Client.load_trajectory) and "µs" in inspect.getdoc(Client.record)


def test_client_without_a_daemon_is_a_one_line_error(tmp_path):
    from piezo_rt.errors import DaemonNotRunning
    with pytest.raises(DaemonNotRunning):
        Client(socket=tmp_path / "none.sock").status()
    p = cli("status", "--socket", tmp_path / "none.sock")
    assert p.returncode == 2 and "no piezo-rt daemon" in p.stderr and "piezo-rt start" in p.stderr


def test_the_readmes_notebook_example_records_and_plots(make_cfg, daemons):
    """The README's example, as written, against a daemon (its config path swapped in; Agg: no display)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    code = text.split("**From Python**", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert 'Client("configs/sim.yaml")' in code and "c.record(2.0)" in code
    cfg = make_cfg("readme", **realtime_overrides())
    sock, _ = daemons.start(cfg)
    wait_samples(sock, 100)
    ns = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # Agg's "non-interactive" notice from plt.show()
        exec(compile(code.replace('"configs/sim.yaml"', repr(str(cfg))), "README.md", "exec"), ns)
    d, ax = ns["d"], ns["ax"]
    edge = np.rint(d["t_s"] * RT_RATE_HZ).astype(np.int64)                # 2 s of sample-clock time
    assert d.dtype == trf.RECORD_DTYPE and edge[-1] - edge[0] < 2 * RT_RATE_HZ
    assert len(d) == 2 * RT_RATE_HZ or not np.all(np.diff(edge) == 1)
    plotted = {line.get_label(): line.get_ydata() for a in ax for line in a.get_lines()}
    np.testing.assert_array_equal(plotted["y"], d["y_nm"])
    np.testing.assert_array_equal(plotted["y_r"], d["yr_nm"])
    assert [len(a.get_lines()) for a in ax] == [2, 1, 1]
    np.testing.assert_array_equal(ax[1].get_lines()[0].get_ydata(), d["e_nm"])
    np.testing.assert_array_equal(ax[2].get_lines()[0].get_ydata(), d["u_v"])
    plt.close("all")

