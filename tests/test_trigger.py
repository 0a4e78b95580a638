"""Trigger lines (issue 17, item 3; docs/motion.md#trigger-lines): the config, the pulse kernel against analytic
indices, a raster's trigger in the sim backend's telemetry, and the same raster through the NI-DAQmx backend on the
fake driver, its DO edges read back from the driver's record, on the sample clock."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml

from piezo_rt import config as C
from piezo_rt.control import controller as ctl_
from piezo_rt.control import layout as cl
from piezo_rt.control import motion
from piezo_rt.control import reference as ref
from piezo_rt.control import safety, trigger
from piezo_rt.errors import ConfigError
from piezo_rt.fakedaq.build import do_edges, read_do_log
from piezo_rt.runtime import daqmx
from piezo_rt.runtime import layout as rl
from piezo_rt.runtime import learning_design
from piezo_rt.runtime import loop as L
from piezo_rt.runtime.ring import Ring

RATE_HZ = 20000.0
SPAN_NM = 10000.0
LINE = "Dev1/port0/line0"


# ---------------------------------------------------------------- config
@pytest.mark.parametrize("over, key", [
    ({"daq.trigger.line": "Dev1/PFI0"}, "daq.trigger.line"),
    ({"daq.trigger.line": "port0/line0"}, "daq.trigger.line"),
    ({"daq.trigger.line": LINE, "daq.trigger.events": ("bogus",)}, "daq.trigger.events[0]"),
    ({"daq.trigger.line": LINE, "daq.trigger.events": ()}, "daq.trigger.events"),
    ({"daq.trigger.line": LINE, "daq.trigger.events": ("pixel",)}, "daq.trigger.pixel_samples"),
    ({"daq.trigger.line": LINE, "daq.trigger.events": ("pixel",), "daq.trigger.pixel_samples": 4,
      "daq.trigger.pulse_samples": 4}, "daq.trigger.pulse_samples"),
    ({"daq.trigger.line": "Dev2/port0/line0", "daq.backend": "daqmx"}, "daq.trigger.line"),
    ({"daq.trigger.pulse_samples": 0}, "daq.trigger.pulse_samples"),
])
def test_a_bad_trigger_config_names_its_key(over, key):
    cfg = C.load(C.default_config())
    with pytest.raises(ConfigError) as exc:
        C.replace(cfg, **over)
    assert str(exc.value).startswith(key + ":"), exc.value
    assert "\n" not in str(exc.value)


def test_the_trigger_section_loads_from_yaml_with_its_defaults(tmp_path):
    cfg = C.load(C.default_config())
    assert cfg.daq.trigger == C.TriggerConfig() and cfg.daq.trigger.line == ""      # off by default
    p = tmp_path / "t.yaml"
    p.write_text(yaml.safe_dump({"base": str(C.default_config()), "daq": {"trigger": {
        "line": LINE, "events": ["line_start", "pixel"], "pixel_samples": 10, "pulse_samples": 3}}}))
    t = C.load(str(p)).daq.trigger
    assert (t.line, t.events, t.pixel_samples, t.pulse_samples) == (LINE, ("line_start", "pixel"), 10, 3)
    tg = trigger.configure(np.zeros(cl.TG_SIZE, dtype=np.int64), t)
    assert tg[cl.TG_ON] == cl.TRIGGER_ON_LINE_START | cl.TRIGGER_ON_PIXEL and tg[cl.TG_PIXEL_N] == 10


# ---------------------------------------------------------------- the kernel
def _pulses(events, in_line, on_target, off=None, pixel=0, pulse=1):
    tg = trigger.configure(np.zeros(cl.TG_SIZE, dtype=np.int64),
                           C.TriggerConfig(line=LINE, events=events, pixel_samples=pixel, pulse_samples=pulse))
    off = np.zeros(len(in_line), bool) if off is None else off
    out = np.array([trigger.trigger_step(tg, bool(a), bool(b), bool(c)) for a, b, c in zip(in_line, on_target, off)])
    return out, tg


def _rises(x):
    x = (np.asarray(x) != 0).astype(int)
    return np.flatnonzero(np.diff(np.concatenate([[0], x])) == 1)


def test_the_kernel_pulses_at_line_starts_pixels_and_on_target_at_analytic_samples():
    n = 120
    in_line = np.zeros(n, bool)
    in_line[10:30] = True
    in_line[50:70] = True
    ont = np.zeros(n, bool)
    ont[90:] = True
    out, tg = _pulses(("line_start",), in_line, ont, pulse=3)
    assert list(_rises(out)) == [10, 50] and np.count_nonzero(out) == 6 and list(np.flatnonzero(out)) == [
        10, 11, 12, 50, 51, 52]
    assert tg[cl.TG_EDGES] == 2
    out, _ = _pulses(("pixel",), in_line, ont, pixel=5, pulse=2)
    assert list(_rises(out)) == [10, 15, 20, 25, 50, 55, 60, 65]
    assert np.count_nonzero(out) == 16                   # every pulse 2 samples wide
    out, _ = _pulses(("on_target",), in_line, ont)
    assert list(np.flatnonzero(out)) == [90]              # the sample it comes on target, once
    out, _ = _pulses(("line_start", "pixel", "on_target"), in_line, ont, pixel=7, pulse=1)
    assert list(_rises(out)) == [10, 17, 24, 50, 57, 64, 90]


def test_the_line_is_low_while_the_loop_ramps_even_mid_pulse():
    in_line = np.zeros(40, bool)
    in_line[5:20] = True
    off = np.zeros(40, bool)
    off[7:] = True
    out, tg = _pulses(("line_start",), in_line, np.zeros(40, bool), off=off, pulse=10)
    assert list(np.flatnonzero(out)) == [5, 6] and tg[cl.TG_OUT] == 0


# ---------------------------------------------------------------- a raster: sim backend, then NI-DAQmx on the fake
def _raster_cfg(backend="sim", events=("line_start",)):
    """20 lines at 50 Hz over 10 µm; the run-in starts at rest at 0 nm, where the stage is (no start transient)."""
    cfg = C.load(C.default_config())
    r = ref.raster_figures(C.replace(cfg, **{"reference.kind": "raster", "reference.amplitude_nm": SPAN_NM,
                                             "reference.freqs_hz": (50.0,)}).reference)
    P = 1 / 50.0
    run_in_nm = 0.5 * r["line_speed_nm_s"] * 0.5 * (1 - cfg.reference.raster_usable) * P
    return C.replace(cfg, **{"reference.kind": "raster", "reference.amplitude_nm": SPAN_NM,
                             "reference.freqs_hz": (50.0,), "reference.raster_lines": 20, "reference.offset_nm": run_in_nm,
                             "daq.sample_rate_hz": RATE_HZ, "daq.backend": backend, "daq.clock": "virtual",
                             "daq.trigger.line": LINE, "daq.trigger.events": events, "daq.trigger.pulse_samples": 2})


def _run(cfg, backend, n_edges):
    """The hard loop on ``backend`` (opened here) for ``n_edges``; the telemetry ring's records, in order."""
    kind, bi, bf = backend.open()
    lp = ctl_.loop_params(cfg)
    rp, rs, smp = ref.arrays(cfg.reference, cfg.period_s, motion=cfg.motion)
    cs, ss = ctl_.new_state(), safety.new_state(lp)
    ctl, st, hist, tbuf = L.new_control()
    ctl[rl.C_MAX_SAMPLES] = n_edges
    ctl[rl.C_TELEMETRY] = 1
    ring = Ring(1 << 14)
    assert n_edges + 2000 < ring.data.shape[0]
    try:
        backend.start_clock()
        k = L.run(kind, bi, bf, lp, learning_design.design_vector(cfg), rp, rs, smp, cs, ss, ctl, st, lp.copy(),
                  rp.copy(), ring.data, ring.idx, hist, tbuf)
    finally:
        backend.close()
    return ring.data[:k], ctl


def _check_raster(d, ctl):
    """No trip, no slew-limited sample, 20 lines, the error in their usable part within 2 % of the span."""
    f = d[:, rl.F_FLAGS].astype(np.int64)
    assert ctl[rl.C_TRIP] in (cl.TRIP_NONE, cl.TRIP_STOP), ctl[rl.C_TRIP]
    assert not np.any(f & cl.FLAG_TRIP) and not np.any(f & cl.FLAG_SLEW)
    line_starts = _rises(f & cl.FLAG_LINE)
    assert len(line_starts) == 20
    fig = motion.line_figures(d[:, rl.F_E_NM], f, SPAN_NM)
    print(f"raster 20 lines, 50 Hz, 10 um: in-line |e| max {fig['line_e_max_nm']:.1f} nm "
          f"({fig['line_e_percent']:.2f} % of the span), rms {fig['line_e_rms_nm']:.1f} nm")
    assert fig["line_e_percent"] <= 2.0 and fig["line_slew_samples"] == 0
    return f, line_starts


def test_a_raster_pulses_the_trigger_once_per_line_in_the_sim_telemetry():
    cfg = _raster_cfg(events=("line_start", "on_target"))
    n = int(round(0.5 * RATE_HZ))                        # 0.4 s of raster, then the hold
    d, ctl = _run(cfg, L.make_backend(cfg), n)
    f, line_starts = _check_raster(d, ctl)
    trig = (f & cl.FLAG_TRIGGER) != 0
    rises = _rises(trig)
    assert list(rises[:20]) == list(line_starts)          # on the first sample of each line's usable part
    assert np.all(trig[line_starts + 1]) and not np.any(trig[line_starts + 2])       # 2 samples wide
    assert len(rises) == 21                               # and once on target, after the last line and settle_s
    k_ont = rises[20]
    last_line_end = np.flatnonzero(f & cl.FLAG_LINE)[-1]
    assert k_ont >= last_line_end + int(round(cfg.motion.settle_s * RATE_HZ)) - 1
    assert np.all(np.abs(d[k_ont - int(cfg.motion.settle_s * RATE_HZ) + 1:k_ont + 1, rl.F_E_NM])
                  <= cfg.motion.on_target_nm)
    assert not np.any(trig[(f & cl.FLAG_RAMP) != 0])        # low through the ramp to 0 V


def test_a_raster_drives_the_daqmx_trigger_line_on_the_sample_clock(fake_daqmx):
    cfg = _raster_cfg("daqmx")
    d, ctl = _run(cfg, L.make_backend(cfg), int(round(0.45 * RATE_HZ)))
    f, line_starts = _check_raster(d, ctl)
    cycles, levels = do_edges(fake_daqmx)
    rising, falling = cycles[levels == 1], cycles[levels == 0]
    k = d[:, rl.F_K].astype(np.int64)
    assert list(rising) == list(k[line_starts])           # one edge per line, written with the line's first sample
    assert list(falling[-20:]) == list(k[line_starts] + 2)
    assert list(rising) == list(k[_rises(f & cl.FLAG_TRIGGER)])      # the driver's record is the telemetry's
    assert fake_daqmx.FakeDAQmx_DOWrites() >= len(d)      # written every sample (HWTSP), 1 more at open
    assert fake_daqmx.FakeDAQmx_DOLevel(0, 0) == 0        # low after the run


def test_the_do_level_reaches_the_line_at_the_next_clock_edge_and_zeroing_drives_it_low(fake_daqmx):
    cfg = _raster_cfg("daqmx")
    be = daqmx.DaqmxBackend(cfg.daq)
    _, bi, bf = be.open()
    assert be.do_task is not None and bi[daqmx.BI_DO_TASK] != 0
    bi[rl.IO_TRIGGER + cl.TG_OUT] = 1
    assert daqmx.daqmx_wait(bi, bf) == 0
    assert daqmx.daqmx_write(bi, bf, 0.0) == 0
    assert fake_daqmx.FakeDAQmx_DOLevel(0, 0) == 0        # written in this cycle ...
    assert daqmx.daqmx_wait(bi, bf) == 0
    assert fake_daqmx.FakeDAQmx_DOLevel(0, 0) == 1        # ... on the line from the next edge, as the AO
    be.write_zero_on_demand()
    assert fake_daqmx.FakeDAQmx_DOLevel(0, 0) == 0 and be.do_task is None


def test_a_line_the_device_lacks_is_a_config_error_naming_it_before_any_task(fake_daqmx):
    cfg = C.replace(_raster_cfg("daqmx"), **{"daq.trigger.line": "Dev1/port0/line9"})
    with pytest.raises(ConfigError) as exc:
        daqmx.DaqmxBackend(cfg.daq).open()
    msg = str(exc.value)
    assert msg.startswith("daq.trigger.line: 'Dev1/port0/line9' is not allowed") and "Dev1/port0/line0:7" in msg
    assert fake_daqmx.FakeDAQmx_AOCount() == 0           # nothing was touched
    checks = {c.name: c for c in daqmx.device_check(cfg.daq)}
    assert not checks["trigger_line"].ok and "port0/line9" in checks["trigger_line"].message
    ok = {c.name: c for c in daqmx.device_check(_raster_cfg("daqmx").daq)}
    assert ok["trigger_line"].ok


def test_a_pfi_line_cannot_be_hardware_timed(fake_daqmx):
    cfg = C.replace(_raster_cfg("daqmx"), **{"daq.trigger.line": "Dev1/port1/line0"})
    with pytest.raises(daqmx.DaqmxError) as exc:
        daqmx.DaqmxBackend(cfg.daq).open()
    assert exc.value.code == -200452 and "port0" in str(exc.value)


def _cli_cfg(tmp_path, line):
    data = yaml.safe_load(open("configs/sim.yaml"))
    data["daq"].update(backend="daqmx", clock="virtual", trigger={"line": line})
    data["daemon"].update(socket_path=f"{tmp_path}/c.sock", telemetry_dir=str(tmp_path / "tlm"))
    p = tmp_path / "trig.yaml"
    p.write_text(yaml.safe_dump(data))
    return str(p)


def test_run_with_a_missing_line_exits_2_in_one_line(tmp_path, fake_daqmx_env):
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "run", _cli_cfg(tmp_path, "Dev1/port0/line12"),
                        "--duration", "0.1"], capture_output=True, text=True, env=fake_daqmx_env(), timeout=600)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "daq.trigger.line: 'Dev1/port0/line12' is not allowed" in r.stderr and "Traceback" not in r.stderr


def test_zero_drives_the_trigger_line_low(tmp_path, fake_daqmx_env):
    log = tmp_path / "do.bin"
    z = subprocess.run([sys.executable, "-m", "piezo_rt.daemon.zero", _cli_cfg(tmp_path, "Dev1/port0/line3")],
                       env=fake_daqmx_env(FAKE_DAQMX_DO_LOG=str(log)), capture_output=True, text=True, timeout=120)
    assert z.returncode == 0, z.stderr
    cycles, levels, lines = read_do_log(log)
    assert list(levels) == [0] and list(lines) == [3]     # one write: line 3 of port0, low
    assert "trigger line Dev1/port0/line3 low" in z.stderr


def test_a_daemon_rasters_with_the_trigger_on_the_fake_driver(tmp_path, fake_daqmx_env):
    """``piezo-rt run`` of a raster config on the NI-DAQmx backend: the driver's DO record is the telemetry's."""
    import json

    cfg = _raster_cfg("daqmx")
    data = yaml.safe_load(open(_cli_cfg(tmp_path, LINE)))
    data["reference"].update(kind="raster", amplitude_nm=SPAN_NM, freqs_hz=[50.0], raster_lines=20,
                             offset_nm=cfg.reference.offset_nm)
    data["daq"]["trigger"].update(events=["line_start"], pulse_samples=2)
    p = tmp_path / "raster.yaml"
    p.write_text(yaml.safe_dump(data))
    log = tmp_path / "do.bin"
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "run", str(p), "--duration", "0.45", "--json"],
                       capture_output=True, text=True, env=fake_daqmx_env(FAKE_DAQMX_DO_LOG=str(log)), timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["backend"] == "daqmx" and s["trip"] is None and s["final_output_v"] == 0.0
    d = np.load(s["telemetry"])
    f = d["flags"].astype(np.int64)
    starts = d["k"][_rises(f & cl.FLAG_LINE)].astype(np.int64)
    assert len(starts) == 20 and not np.any(f & cl.FLAG_SLEW) and not np.any(f & cl.FLAG_TRIP)
    cycles, levels, lines = read_do_log(log)
    assert set(lines) == {0}
    assert list(cycles[levels == 1]) == list(starts)     # one rising edge per line, on its first sample
    assert list(cycles[levels == 0][-20:]) == list(starts + 2)
