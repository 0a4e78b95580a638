"""Moves that settle and raster scans (issue 17, items 1 and 2; docs/motion.md): the reference kernel's
profiles offline, then against daemons on the sim backend and through the NI-DAQmx backend on the fake driver."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from harness import cli, flags_of, load_telemetry, status

from piezo_rt import config as C
from piezo_rt.control import reference as ref
from piezo_rt.control.layout import FLAG_LINE, FLAG_SLEW, FLAG_TRIP
from piezo_rt.daemon.client import Client
from piezo_rt.errors import EXIT_GOAL, GoalNotMet

RATE_HZ = 20000.0


def _play(rp, rs, n):
    """``n`` samples of the reference (the loop's calls, plain Python): y_r, in-line flags."""
    y, line = np.empty(n), np.zeros(n, bool)
    for i in range(n):
        line[i] = ref.reference_in_line.py_func(rp, rs) if int(rp[ref.RP_KIND]) == ref.RASTER else False
        y[i] = ref.reference_value(rp, rs, np.zeros(1))
        ref.reference_advance(rp, rs, np.zeros(1))
    return y, line


def test_a_move_is_bounded_bumpless_from_a_moving_reference_and_holds_on_the_target():
    cfg = C.load(C.default_config())
    m = cfg.motion
    old = ref.params(dataclasses.replace(cfg.reference, kind="sine", offset_nm=20000.0, amplitude_nm=10000.0,
                                         freqs_hz=(5.0,)), 1 / RATE_HZ, motion=m)
    rs = ref.make_state(old)
    _play(old, rs, 300)                                  # the sine is moving fast now
    y0 = ref.reference_value(old, rs, np.zeros(1))
    v0 = (ref.reference_ahead(old, rs, np.zeros(1), 1 / RATE_HZ) - y0) * RATE_HZ
    assert abs(v0) > m.max_speed_nm_s / 2                 # a bump would show
    new = ref.params(dataclasses.replace(cfg.reference, kind="move", offset_nm=5000.0), 1 / RATE_HZ, motion=m,
                     generation=1)
    rp = old.copy()
    ref.reference_apply(rp, new, rs, np.zeros(1))
    y, _ = _play(rp, rs, 6000)
    assert y[0] == y0                                    # the move starts where y_r was ...
    v = np.diff(np.concatenate([[y0 - v0 / RATE_HZ], y])) * RATE_HZ
    a = np.diff(v) * RATE_HZ
    assert np.max(np.abs(a)) <= m.max_accel_nm_s2 * (1 + 1e-6)     # ... at its speed: no bump, a bounded change
    assert np.max(np.abs(v[200:])) <= m.max_speed_nm_s * (1 + 1e-9)
    assert y[-1] == 5000.0 and np.all(y[-100:] == 5000.0)
    assert ref.holds(rp, rs) and ref.reference_holds(rp, rs)
    assert np.min(y) >= 5000.0 - 1.0                     # no undershoot of the target beyond a nanometre


def test_on_target_counts_only_while_holding_within_the_window():
    cfg = C.load(C.default_config())
    rp = ref.params(dataclasses.replace(cfg.reference, kind="move", offset_nm=100.0), 1 / RATE_HZ, motion=cfg.motion)
    rs = ref.make_state(rp)
    tol = cfg.motion.on_target_nm
    for e in (0.0, tol, -tol):
        ref.reference_track(rp, rs, e)
    assert rs[ref.RS_ONT_S] == pytest.approx(3 / RATE_HZ)
    ref.reference_track(rp, rs, 1.5 * tol)
    assert rs[ref.RS_ONT_S] == 0.0
    ref.reference_track(rp, rs, np.nan)
    assert rs[ref.RS_ONT_S] == 0.0
    rs[ref.RS_MOVE_NM] = 50.0                              # still moving: never on target
    ref.reference_track(rp, rs, 0.0)
    assert rs[ref.RS_ONT_S] == 0.0


@pytest.mark.parametrize("shape", ["triangle", "sawtooth"])
def test_a_raster_has_bounded_speed_and_acceleration_and_flags_its_lines(shape):
    cfg = C.load(C.default_config())
    rate = 10.0 if shape == "sawtooth" else 50.0
    rc = dataclasses.replace(cfg.reference, kind="raster", offset_nm=20000.0, amplitude_nm=10000.0, freqs_hz=(rate,),
                             raster_lines=6, raster_shape=shape)
    rp = ref.params(rc, 1 / RATE_HZ, motion=cfg.motion)
    rs = ref.make_state(rp)
    fig = ref.raster_figures(rc)
    n = int(fig["duration_s"] * RATE_HZ) + 200
    y, line = _play(rp, rs, n)
    v = np.diff(y) * RATE_HZ
    a = np.diff(v) * RATE_HZ
    assert abs(v[0]) < 1e-6 * fig["line_speed_nm_s"] + fig["max_accel_nm_s2"] / RATE_HZ      # from rest
    assert np.max(np.abs(v)) <= fig["max_speed_nm_s"] * (1 + 1e-3)
    assert np.max(np.abs(a)) <= fig["max_accel_nm_s2"] * (1 + 1e-3)
    assert np.all(y[-100:] == y[-1]) and ref.holds(rp, rs)                               # the run-out: a hold
    starts = np.flatnonzero(np.diff(line.astype(int)) == 1) + 1
    assert len(starts) == 6
    # in a line: constant speed over the span
    for s0 in starts:
        e0 = s0 + np.argmax(~line[s0:])
        seg = y[s0:e0]
        assert 10000.0 * (1 - 1.5 / (e0 - s0)) <= np.ptp(seg) <= 10000.0 + 1e-6
        assert np.ptp(np.diff(seg)) < 1e-6
    lo, hi = ref.extent_nm(rc)
    assert lo <= y.min() + 1.0 and y.max() - 1.0 <= hi


def test_a_raster_beyond_the_acceleration_bound_is_refused_naming_the_key(make_cfg):
    path = make_cfg("sharp", **{"reference.kind": "raster", "reference.freqs_hz": [200.0],
                                "reference.amplitude_nm": 2000.0, "reference.offset_nm": 20000.0})
    p = cli("check", path)
    assert p.returncode == 2 and "motion.max_accel_nm_s2" in p.stderr and "Traceback" not in p.stderr, p.stderr
    p = cli("check", make_cfg("fast", **{"reference.kind": "raster", "reference.freqs_hz": [400.0],
                                         "reference.amplitude_nm": 10000.0, "reference.offset_nm": 20000.0}))
    assert p.returncode == 2 and "reference.freqs_hz: the raster moves at up to" in p.stderr, p.stderr
    slow = C.replace(C.load(C.default_config()), **{"reference.slew_nm_s": 5000.0, "reference.kind": "move"})
    assert ref.params(slow.reference, 1 / RATE_HZ, motion=slow.motion)[ref.RP_MOVE_SPEED_NM_S] == 5000.0   # clamped


# ----------------------------------------------------------------------------- against a daemon
def _moves(cfg_path, sock):
    c = Client(cfg_path)
    tol = C.load(cfg_path).motion.on_target_nm
    r = c.move(5000, wait=True, timeout_s=5)
    assert r["on_target"] and not r["already_on_target"] and abs(r["readback_nm"] - 5000) <= tol, r
    s = c.status()
    assert s.setpoint_nm == 5000 and not s.moving and s.on_target and abs(s.readback_nm - 5000) <= 2 * tol
    again = c.move(5000, wait=True, timeout_s=5)
    assert again["already_on_target"] and again["waited_s"] == 0.0, again
    r = c.move_by(-1000, wait=True, timeout_s=5)
    assert r["target_nm"] == 4000 and abs(r["readback_nm"] - 4000) <= tol
    p = cli("move", "2000", "--wait", "--config", cfg_path, "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["on_target"] and abs(out["readback_nm"] - 2000) <= tol, out
    c.set({"motion.on_target_nm": 1e-6})                # below the sensor noise: never on target
    with pytest.raises(GoalNotMet, match="residual error"):
        c.move(8000, wait=True, timeout_s=0.3)
    p = cli("move", "3000", "--wait", "--timeout", "0.3", "--config", cfg_path)
    assert p.returncode == EXIT_GOAL and "residual error" in p.stderr and "Traceback" not in p.stderr, p.stderr
    c.set({"motion.on_target_nm": tol})
    c.move(60000, wait=False)
    stop = c.stop_motion()
    assert 2000 <= stop["target_nm"] <= 60000
    r = c.wait_on_target(stop["target_nm"], 5.0)
    assert abs(r["error_nm"]) <= tol
    p = cli("move", "1e9", "--config", cfg_path)
    assert p.returncode == 2 and "target_nm" in p.stderr and "stroke" in p.stderr, p.stderr
    assert c.status().trip is None


def test_move_settles_on_target_on_the_sim_backend(make_cfg, daemons):
    path = make_cfg("mv")
    sock, _ = daemons.start(path)
    _moves(path, sock)


def test_move_settles_on_target_through_the_daqmx_backend(make_cfg, daemons, fake_daqmx_lib, monkeypatch):
    for var in ("FAKE_DAQMX_FAULTS", "FAKE_DAQMX_AO_LOG", "FAKE_DAQMX_CLOCK"):
        monkeypatch.delenv(var, raising=False)
    path = make_cfg("mvdaq", **{"daq.backend": "daqmx"})
    sock, s = daemons.start(path)
    assert s["backend"] == "daqmx"
    _moves(path, sock)


def test_a_raster_of_20_lines_at_50_hz_over_10_um_tracks_its_lines(make_cfg, daemons):
    path = make_cfg("scan", **{"daemon.ring_seconds": 20.0})
    sock, _ = daemons.start(path)
    c = Client(path)
    c.move(20000, wait=True, timeout_s=10)
    r = c.scan(amplitude_nm=10000.0, line_rate_hz=50.0, lines=20, shape="triangle", offset_nm=20000.0)
    assert r["restart"] and r["duration_s"] == pytest.approx(0.4)
    k0 = r["start_sample"]                               # the raster's t = 0 (its run-in from rest)
    s = c.status()
    while s.moving:
        assert s.state == "running" and s.trip is None, s
        s = c.status()
    rep = s.raster
    c.stop()
    d = load_telemetry(s.telemetry)
    d = d[d["k"] >= k0]
    f = flags_of(d)
    inl = (f & FLAG_LINE) != 0
    span = 10000.0
    e_max = float(np.max(np.abs(d["e_nm"][inl])))
    print(f"raster 20 lines, 50 Hz, 10 um: in-line |e| max {e_max:.1f} nm ({100 * e_max / span:.2f} % of the span), "
          f"rms {rep['line_e_rms_nm']:.1f} nm")
    assert not np.any(f & FLAG_TRIP) and not np.any(f & FLAG_SLEW)
    assert not inl[0] and np.count_nonzero(np.diff(inl.astype(int)) == 1) == 20
    assert e_max <= 0.02 * span
    assert rep["line_samples"] == np.count_nonzero(inl) and rep["line_e_max_nm"] == pytest.approx(e_max)  # the ring: all
    assert rep["line_e_percent"] <= 2.0 and rep["line_slew_samples"] == 0


def test_stop_motion_during_a_raster_brakes_from_its_speed():
    cfg = C.load(C.default_config())
    rc = dataclasses.replace(cfg.reference, kind="raster", offset_nm=20000.0, amplitude_nm=10000.0, freqs_hz=(50.0,))
    rp = ref.params(rc, 1 / RATE_HZ, motion=cfg.motion)
    rs = ref.make_state(rp)
    _play(rp, rs, 200)                                   # in the first line, at the line's speed
    x, v = ref.position_speed(rp, rs, 0.0)
    assert x == ref.reference_value(rp, rs, np.zeros(1))
    assert v == pytest.approx(ref.raster_figures(rc)["line_speed_nm_s"], rel=1e-6)
