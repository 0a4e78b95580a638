"""``piezo-rt verify``: margins measured in closed loop, against analytic loops and against brute force.

Brute force: the stage's gain raised in 0.5 dB steps until the loop rings (a trip, or the error's rms in the
last 0.3 s ten times the nominal loop's); the first gain that rings must lie within 1.5 dB of the measured
gain margin, on the simulator and on the fake NI-DAQmx driver's own plant (a stage of another class).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml

from piezo_rt import config as C
from piezo_rt.errors import ConfigError, SafetyTrip
from piezo_rt.tools import margins as mg
from piezo_rt.tools import verify as V

#: a stage of another class than the simulator's, on which the preset's controller keeps about 6 dB
UNSEEN = "resonance_hz=800,zeta=0.05,hyst=0.1,asym=0.3,creep_gain=0.02,droop=0.03,mode2_ratio=3,mode2_gain=0.03"


def _first_order_loop(f_hz, k, T, delay):
    """``L = k z^-delay / (z - 1)``: an integrator with delay, sampled at ``T``."""
    z = np.exp(2j * np.pi * f_hz * T)
    return k * z ** (-delay) / (z - 1)


def test_loop_and_sensitivity_from_line_spectra_of_an_analytic_loop():
    rng = np.random.default_rng(0)
    f = np.geomspace(10, 9000, 60)
    L = _first_order_loop(f, 0.3, 5e-5, 3)
    S = 1 / (1 + L)
    R = np.tile(np.exp(1j * rng.uniform(0, 2 * np.pi, len(f))), (8, 1))
    E = -S * R + 1e-3 * (rng.standard_normal(R.shape) + 1j * rng.standard_normal(R.shape))
    Y = E + R
    Lm, Sm, coh = V.loop_from_lines(Y, E, R)
    assert np.allclose(Sm, S, rtol=2e-3, atol=1e-3)
    assert np.all(coh > 0.99)
    ok = np.abs(L) < 30            # where E is not buried in the noise
    assert np.allclose(Lm[ok], L[ok], rtol=0.05)


def test_margins_between_lines_agree_with_the_dense_analytic_answer():
    T = 5e-5
    f_dense = np.geomspace(10, 9000, 20000)
    exact = mg.margins(_first_order_loop(f_dense, 0.3, T, 3), f_dense)
    f = np.geomspace(10, 9000, 90)
    got, _, _ = V.margins_from_lines(f, _first_order_loop(f, 0.3, T, 3))
    assert got["gain_margin_db"] == pytest.approx(exact["gain_margin_db"], abs=0.1)
    assert got["phase_margin_deg"] == pytest.approx(exact["phase_margin_deg"], abs=0.5)
    assert got["peak_sensitivity_db"] > 0


def test_reference_is_whole_periods_on_the_operating_point():
    cfg = C.load("configs/sim.yaml")
    r, start, n_per, h = V.reference_signal(cfg, lambda h, a, n: np.fft.irfft(
        np.bincount(h, a, n // 2 + 1).astype(complex), n))
    v = cfg.verify
    assert len(r) == start + v.periods * n_per
    seg = r[start:].reshape(v.periods, n_per) - v.offset_nm
    assert np.allclose(seg, seg[0]) and np.sqrt(np.mean(seg[0] ** 2)) == pytest.approx(v.amplitude_nm)
    assert r[0] == 0.0 and np.all(np.diff(r[:int(v.ramp_s * cfg.daq.sample_rate_hz)]) >= 0)


def test_a_period_that_is_not_whole_samples_is_a_config_error():
    cfg = C.replace(C.load("configs/sim.yaml"), **{"verify.f_min_hz": 7.0})
    with pytest.raises(ConfigError, match="verify.f_min_hz"):
        V.reference_lines(cfg)


def _hold(cfg, seconds=2.0):
    fs, v = cfg.daq.sample_rate_hz, cfg.verify
    n = int(v.ramp_s * fs)
    return np.concatenate([v.offset_nm * 0.5 * (1 - np.cos(np.pi * np.arange(n) / n)),
                           np.full(int(seconds * fs), v.offset_nm)])


def _tail_rms(cfg, e):
    tail = e[-int(0.3 * cfg.daq.sample_rate_hz):]
    return float(np.sqrt(np.mean(tail ** 2)))


def _first_ringing_gain_db(measured_db, run_at):
    """The first gain (dB over the stage's) from measured - 3 dB up in 0.5 dB steps at which the loop rings."""
    nominal = run_at(0.0)
    assert nominal is not None, "the nominal loop rings"
    for g in np.arange(measured_db - 3.0, measured_db + 3.01, 0.5):
        tail = run_at(g)
        if tail is None or tail > 10 * nominal:
            return g
    return np.inf


@pytest.mark.slow
def test_measured_gain_margin_agrees_with_brute_force_on_the_simulator():
    from piezo_rt.runtime import offline
    cfg = C.load("configs/sim.yaml")
    res = V.verify(cfg)
    assert res["passed"] and res["run"]["trip"] is None
    c0, r = V.verify_config(cfg), _hold(cfg)
    g0 = cfg.stage.piezo.nm_per_v

    def run_at(g_db):
        rec = offline.simulate(C.replace(c0, **{"stage.piezo.nm_per_v": g0 * 10 ** (g_db / 20)}), len(r) * cfg.period_s,
                               samples=r)
        return None if rec.tripped else _tail_rms(cfg, rec.e_nm[:len(r)])

    ring_db = _first_ringing_gain_db(res["gain_margin_db"], run_at)
    assert abs(ring_db - 0.25 - res["gain_margin_db"]) <= 1.5, (ring_db, res["gain_margin_db"])


def _daqmx_cfg(tmp_path):
    return C.replace(C.load("configs/sim.yaml"), **{
        "daq.backend": "daqmx", "daq.clock": "virtual", "daq.wait_mode": "wait_for_interrupt",
        "daemon.lock_dir": str(tmp_path), "daemon.socket_path": str(tmp_path / "s.sock"),
        "daemon.telemetry_dir": str(tmp_path / "tlm")})


@pytest.mark.slow
def test_measured_gain_margin_agrees_with_brute_force_on_the_fake_drivers_plant(tmp_path, fake_daqmx, monkeypatch):
    from piezo_rt.tools import identify_run as ir
    cfg = _daqmx_cfg(tmp_path)
    monkeypatch.setenv("FAKE_DAQMX_PLANT", UNSEEN)
    res = V.verify(cfg)
    c0, r = V.verify_config(cfg), _hold(cfg)

    def run_at(g_db):
        monkeypatch.setenv("FAKE_DAQMX_PLANT", f"{UNSEEN},gain_nm_per_v={10000 * 10 ** (g_db / 20)}")
        try:
            rec = ir.play(c0, r, "brute force")
        except SafetyTrip:
            return None
        return _tail_rms(cfg, rec.y_nm - r)

    ring_db = _first_ringing_gain_db(res["gain_margin_db"], run_at)
    assert abs(ring_db - 0.25 - res["gain_margin_db"]) <= 1.5, (ring_db, res["gain_margin_db"])


def _cli(args, env=None):
    return subprocess.run([sys.executable, "-m", "piezo_rt.cli", *args], capture_output=True, text=True, env=env,
                          timeout=900)


def test_cli_passes_on_the_preset(tmp_path):
    r = _cli(["verify", "configs/sim.yaml", "--json"])
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    for key in ("gain_margin_db", "phase_margin_deg", "peak_sensitivity_db", "predicted_gain_margin_db",
                "predicted_phase_margin_deg", "passed"):
        assert key in out
    assert out["passed"] and out["gain_margin_db"] >= 6 and out["phase_margin_deg"] >= 40


def test_cli_exits_6_below_the_bars_and_ends_at_0v(tmp_path, fake_daqmx_env):
    from piezo_rt.fakedaq.build import read_ao_log
    data = yaml.safe_load(open("configs/sim.yaml"))
    data["daq"].update(backend="daqmx", clock="virtual", wait_mode="wait_for_interrupt")
    data["daemon"].update(socket_path=str(tmp_path / "c.sock"), lock_dir=str(tmp_path),
                          telemetry_dir=str(tmp_path / "tlm"))
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(yaml.safe_dump(data))
    log = tmp_path / "ao.bin"
    plant = UNSEEN + ",gain_nm_per_v=12500"        # about 2 dB more gain: below the 6 dB bar, still stable
    r = _cli(["verify", str(cfg)], env=fake_daqmx_env(FAKE_DAQMX_PLANT=plant, FAKE_DAQMX_AO_LOG=str(log)))
    assert r.returncode == 6, r.stderr[-2000:]
    assert "gain margin" in r.stderr and "Traceback" not in r.stderr
    ao = read_ao_log(log)
    assert len(ao) > 1000 and ao[-1] == 0.0


def test_cli_bad_verify_key_is_exit_2_naming_it(tmp_path):
    data = yaml.safe_load(open("configs/sim.yaml"))
    data.setdefault("verify", {})["f_min_hz"] = 7.0
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump(data))
    r = _cli(["verify", str(cfg)])
    assert r.returncode == 2 and "verify.f_min_hz" in r.stderr and "Traceback" not in r.stderr
    assert os.path.exists(cfg)
