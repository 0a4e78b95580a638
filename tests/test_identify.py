"""Tests of piezo_rt.tools.identify (``piezo-rt identify``): on simulated stages across the box the issue names
(resonance 300-2000 Hz, damping 0.01-0.3, gain x0.5-x2, amplifier 1-6 kHz, sensor 2-10 kHz, either hysteresis
model) the fitted resonance is within 5 % and the static gain within 10 % of the truth; the excitation never
trips and is never slew-limited; MODEL.yaml validates and drops into configs/sim.yaml; the fitted stage's
linear model agrees with the measured response; the CLI; the same identification through the NI-DAQmx
backend on the fake driver."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from piezo_rt import config as C
from piezo_rt.control import layout as cl
from piezo_rt.daemon.lock import DeviceBusy, DeviceLock, device_lock
from piezo_rt.errors import ConfigError, SafetyTrip
from piezo_rt.plant import model as pm
from piezo_rt.tools import identify as I
from piezo_rt.tools import identify_bias as ib
from piezo_rt.tools import identify_excitation as ex
from piezo_rt.tools import identify_linear as lf
from piezo_rt.tools import identify_run as ir
from piezo_rt.tools import identify_yaml as iy

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "sim.yaml"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# resonance Hz, damping, gain (x piezo.nm_per_v), amplifier Hz, sensor Hz, hysteresis: the corners of the box
STAGES = [
    (300, 0.01, 0.5, 1000, 2000, "prandtl_ishlinskii"),
    (300, 0.3, 2.0, 6000, 10000, "bouc_wen"),
    (2000, 0.01, 2.0, 1000, 10000, "prandtl_ishlinskii"),
    (2000, 0.3, 0.5, 6000, 2000, "bouc_wen"),
    (300, 0.01, 2.0, 6000, 2000, "bouc_wen"),
    (2000, 0.01, 0.5, 6000, 10000, "bouc_wen"),
    (300, 0.3, 0.5, 1000, 10000, "prandtl_ishlinskii"),
    (2000, 0.3, 2.0, 1000, 2000, "prandtl_ishlinskii"),
    (1000, 0.1, 1.4, 2000, 4000, "prandtl_ishlinskii"),
    (700, 0.05, 1.0, 3000, 5000, "bouc_wen"),
]


def _stage_id(s):
    return f"{s[0]}Hz-z{s[1]}-x{s[2]}-amp{s[3]}-sens{s[4]}-{'pi' if s[5] == 'prandtl_ishlinskii' else 'bw'}"


@pytest.fixture(scope="module")
def sim_cfg():
    return C.load(SIM_YAML)


def _truth(base, fn, zeta, gain, amp_hz, sens_hz, hyst):
    return C.replace(base, **{"stage.mechanics.resonance_hz": fn, "stage.mechanics.damping_ratio": zeta,
                              "stage.piezo.nm_per_v": base.stage.piezo.nm_per_v * gain,
                              "stage.amplifier.bandwidth_hz": amp_hz, "stage.sensor.bandwidth_hz": sens_hz,
                              "stage.piezo.hysteresis.model": hyst})


@pytest.fixture(scope="module")
def default_run(sim_cfg):
    """The identification of configs/sim.yaml's stage (shared by the tests below)."""
    return I.identify(sim_cfg)


def _assert_safe(res, cfg):
    """No trip, no slew-limited or clamped sample, the command's rms above 1 kHz well inside the trip."""
    assert res["trip"] is None
    for run in res["runs"]:
        assert run["trip"] is None and run["trip_code"] in cl.TRIPS_NORMAL
        assert run["slew_limited"] == 0 and run["clamped"] == 0
        assert run["late"] == 0 and run["missed"] == 0
        assert run["u_hf_rms_max_v"] <= ex.HF_FRACTION * cfg.safety.max_u_hf_rms_v * 1.001
    exc = res["excitation"]
    assert exc["max_step_v"] <= ex.SLEW_FRACTION * cfg.safety.slew_v_per_s * cfg.period_s


# ----------------------------------------------------------------- accuracy over the box
@pytest.mark.slow
@pytest.mark.parametrize("stage", STAGES, ids=_stage_id)
def test_resonance_and_static_gain_across_the_box(sim_cfg, stage):
    truth = _truth(sim_cfg, *stage)
    res = I.identify(truth)
    _assert_safe(res, truth)
    assert res["resonance_hz"] == pytest.approx(stage[0], rel=0.05)
    assert res["dc_gain_nm_per_v"] == pytest.approx(pm.static_gain_nm_per_v(truth), rel=0.10)
    # the model that fits the triangles better is the stage's own
    assert res["hysteresis_model"] == stage[5]
    if stage[5] == "prandtl_ishlinskii":           # its σ with the threshold grid's part (docs/identify.md)
        _within(res, "static_gain_nm_per_v", pm.static_gain_nm_per_v(truth))
    b = res["bias"]          # the linear fit's own figures (the written, corrected part: test_measured_response...)
    assert b["fit_error_db_uncorrected"] < 0.5 and b["phase_error_deg_uncorrected"] < 4.0
    assert res["coherence_min"] >= lf.COHERENCE_MIN and res["lines_used"] >= 40
    assert 0 <= res["extra_delay_samples"] <= lf.MAX_DELAY
    assert res["structure"]["modes"] == 1
    lags = [b for b in (res["amplifier_bandwidth_hz"], res["sensor_bandwidth_hz"]) if b is not None]
    assert lags == sorted(lags)
    # the linear part, corrected for the fit's bias, within 3 σ of the truth; the lags where the structure has
    # both (one lag chosen stands for the two in series: no key-by-key truth)
    _within(res, "mechanics.resonance_hz", stage[0])
    _within(res, "mechanics.damping_ratio", stage[1])
    if res["structure"]["lags"] == 2:
        _within(res, "amplifier.bandwidth_hz", min(stage[3:5]))
        _within(res, "sensor.bandwidth_hz", max(stage[3:5]))


def test_default_stage(sim_cfg, default_run):
    res = default_run
    _assert_safe(res, sim_cfg)
    st = sim_cfg.stage
    assert res["resonance_hz"] == pytest.approx(st.mechanics.resonance_hz, rel=0.01)
    assert res["damping_ratio"] == pytest.approx(st.mechanics.damping_ratio, rel=0.2)
    assert res["dc_gain_nm_per_v"] == pytest.approx(pm.static_gain_nm_per_v(sim_cfg), rel=0.02)
    assert res["extra_delay_samples"] == st.extra_delay_samples
    # the creep model fitted on the hold leaves the noise: 0.1-100 s lags, measured over a 2 s hold
    assert res["noise_nm_rms"] == pytest.approx(st.sensor.noise_nm_rms, rel=0.1)
    assert 1 <= res["structure"]["creep_lags"] <= 2 and res["creep_gamma"] > 0
    # one mode, found on held-out lines, with its uncertainty
    assert res["structure"]["modes"] == 1 and res["second_resonance_hz"] is None
    assert abs(res["resonance_hz"] - 700.0) <= 3 * res["sigma"]["resonance_hz"] + 1e-9
    # the linear part, corrected for the fit's bias (the hysteresis' lag), within 3 σ of the truth
    _within(res, "mechanics.resonance_hz", st.mechanics.resonance_hz)
    _within(res, "mechanics.damping_ratio", st.mechanics.damping_ratio)
    _within(res, "amplifier.bandwidth_hz", st.amplifier.bandwidth_hz)
    _within(res, "sensor.bandwidth_hz", st.sensor.bandwidth_hz)
    assert res["measured"]["amplifier.bandwidth_hz"]["bias"] < 0          # the fit read it low
    _gain_within(res, sim_cfg)
    # identified: carries the σ the tuner's family spans (docs/tuning.md §3)
    idf = res["identified"]
    assert idf["resonance_sigma_hz"] == res["sigma"]["resonance_hz"] > 0
    assert idf["static_gain_sigma_nm_per_v"] == res["sigma"]["dc_gain_nm_per_v"] > 0
    assert idf["amplifier_bandwidth_sigma_hz"] == res["sigma"]["amplifier_bandwidth_hz"] > 0
    # what was not measured is listed with its reason; everything else was measured, with a σ
    assert {"amplifier.gain", "substeps", "seed", "sensor.nm_per_v"} <= set(res["from_prior"])
    assert "piezo.creep.time_constants_s" in res["measured"] and "piezo.creep.time_constants_s" not in res["from_prior"]
    for key, m in res["measured"].items():
        assert key not in res["from_prior"]
        if isinstance(m["value"], float):
            assert m["sigma"] is not None and m["sigma"] >= 0.0, key
    assert res["hysteresis_model"] == "prandtl_ishlinskii"
    # the minor loop: sized by the small-signal gain, its width as the fitted model predicts it
    assert res["minor_span_nm"] == pytest.approx(sim_cfg.identify.minor_span_nm, rel=0.15)
    assert res["hysteresis_percent"] == pytest.approx(res["hysteresis_percent_model"], abs=0.5)
    assert 0.0 < res["hysteresis_percent"] < 20.0


def _within(res, key, truth, n=3.0):
    m = res["measured"][key]
    assert abs(m["value"] - truth) <= n * m["sigma"], f"{key}: {m['value']} ± {m['sigma']} against {truth}"


def _gain_within(res, truth):
    """The static gain of a Prandtl-Ishlinskii stage within 3 σ, its σ with the systematic part (the threshold
    grid's and the creep's, from refits: docs/identify.md) and, on the preset and the first-order stage, not blown
    up: at most 3 x the statistical."""
    sy = res["static_gain_systematic"]
    assert res["hysteresis_model"] == "prandtl_ishlinskii" and sy["grid_nm_per_v"] > 0
    stat = sy["statistical_nm_per_v"]
    total = float(np.sqrt(stat ** 2 + sy["grid_nm_per_v"] ** 2 + sy["creep_nm_per_v"] ** 2))
    m = res["measured"]
    assert m["piezo.nm_per_v"]["sigma"] == pytest.approx(total, rel=1e-12)
    assert m["static_gain_nm_per_v"]["sigma"] == pytest.approx(total / res["piezo_nm_per_v"]
                                                               * res["dc_gain_nm_per_v"], rel=1e-12)
    assert stat < total <= 3.0 * stat
    _within(res, "static_gain_nm_per_v", pm.static_gain_nm_per_v(truth))


@pytest.fixture(scope="module")
def first_order_stage(sim_cfg):
    """A plain first-order 2 kHz stage: no resonance, one lag."""
    return C.replace(sim_cfg, **{"stage.mechanics.resonance_hz": None, "stage.amplifier.bandwidth_hz": 2000.0,
                                 "stage.sensor.bandwidth_hz": None})


def test_first_order_stage_has_no_mode(first_order_stage, tmp_path):
    truth = first_order_stage
    res = I.identify(truth)
    _assert_safe(res, truth)
    assert res["structure"]["modes"] == 0 and res["resonance_hz"] is None
    assert res["measured"]["mechanics.resonance_hz"] == {"value": None, "sigma": None}
    assert "mechanics.damping_ratio" in res["from_prior"]             # unused: no mode
    assert res["structure"]["lags"] == 1 and res["sensor_bandwidth_hz"] is None
    # the Prandtl-Ishlinskii stage's best linear approximation lags more than its linear part: the fit reads the
    # lag low, the bootstrap's correction (tools/identify_bias.py, docs/identify.md) brings it within 3 σ
    _within(res, "amplifier.bandwidth_hz", 2000.0)
    b = res["bias"]["parameters"]["amplifier_bandwidth_hz"]
    assert b["fit"] < 2000.0 - 3 * b["sigma_fit"] and b["bias"] < 0
    assert res["amplifier_bandwidth_hz"] == res["measured"]["amplifier.bandwidth_hz"]["value"] == b["value"]
    assert res["stage"]["amplifier"]["bandwidth_hz"] == b["value"]
    # the written stage, simulated with its hysteresis, reproduces the measured response better than the fit's
    rp = res["bias"]["replayed"]
    assert rp["corrected"]["fit_error_db"] < 0.5 * rp["fitted"]["fit_error_db"]
    assert rp["corrected"]["phase_error_deg"] < 0.5 * rp["fitted"]["phase_error_deg"]
    # a known answer: the replica of the true stage, refitted from its true linear part, reads the lag as low as
    # the measurement did (the bias the bootstrap estimates is the measurement's)
    ms = ex.multisine(truth)
    refit, _ = ib.bootstrap(truth, C.to_dict(truth)["stage"], _linear_of(truth, (0, 1, 0)), ms,
                            ex.first_sequence(truth, ms), np.asarray(res["identified"]["coherence"]))
    assert abs(refit["amplifier_bandwidth_hz"] - b["fit"]) <= 3 * np.hypot(b["sigma_fit"], refit["sigma"][
        "amplifier_bandwidth_hz"])
    assert refit["amplifier_bandwidth_hz"] < 2000.0 - 3 * refit["sigma"]["amplifier_bandwidth_hz"]
    assert res["dc_gain_nm_per_v"] == pytest.approx(pm.static_gain_nm_per_v(truth), rel=0.01)
    _gain_within(res, truth)
    # MODEL.yaml says so in the schema a tuner reads: resonance_hz null
    frag = yaml.safe_load(iy.model_yaml(res))
    assert frag["stage"]["mechanics"]["resonance_hz"] is None
    assert C.from_dict({**frag, "daq": {"backend": "sim"}}).stage.mechanics.resonance_hz is None


def _linear_of(cfg, structure):
    """The linear part of ``cfg``'s stage as a fit of ``structure`` (modes, lags, delay) would give it (no σ)."""
    st, m = cfg.stage, cfg.stage.mechanics
    lags = [b for b in (st.amplifier.bandwidth_hz, st.sensor.bandwidth_hz) if b is not None]
    assert len(lags) == structure[1] and (m.resonance_hz is not None) == (structure[0] >= 1)
    two = structure[0] == 2
    return {"gain_nm_per_v": pm.static_gain_nm_per_v(cfg), "resonance_hz": m.resonance_hz,
            "damping_ratio": m.damping_ratio if structure[0] else None,
            "second_resonance_hz": m.second_resonance_hz if two else None,
            "second_damping_ratio": m.second_damping_ratio if two else None,
            "second_gain_fraction": m.second_gain_fraction if two else 0.0,
            "amplifier_bandwidth_hz": min(lags) if lags else None,
            "sensor_bandwidth_hz": max(lags) if len(lags) > 1 else None,
            "extra_delay_samples": st.extra_delay_samples, "hysteresis_phase_rad": 0.0,
            "structure": {"modes": structure[0], "lags": structure[1], "extra_delay_samples": structure[2]}}


def test_bias_of_a_hysteresis_free_model_is_nil(sim_cfg):
    """The bootstrap on a model without hysteresis, started at its own linear part: its refit finds that part
    again, the bias is within the refit's 3 σ, and the corrected value within its σ of the truth."""
    cfg = C.replace(sim_cfg, **{"stage.piezo.hysteresis.model": "none"})
    start = _linear_of(cfg, (1, 2, 0))
    ms = ex.multisine(cfg)
    coh = np.where(ms.freqs_hz <= 5000.0, 1.0, 0.0)            # the lines a measurement of this stage keeps
    refit, _ = ib.bootstrap(cfg, C.to_dict(cfg)["stage"], start, ms, ex.first_sequence(cfg, ms), coh)
    assert refit["structure"] == start["structure"] and refit["lines_used"] == np.count_nonzero(coh)
    corr = ib.correct({**start, "sigma": refit["sigma"]}, refit)
    for name in ("resonance_hz", "damping_ratio", "amplifier_bandwidth_hz", "sensor_bandwidth_hz"):
        c = corr[name]
        assert c["corrected"] and c["sigma_refit"] > 0, name
        assert abs(c["bias"]) <= 3 * c["sigma_refit"], (name, c)
        assert abs(c["value"] - start[name]) <= 3 * c["sigma"], (name, c)
        assert c["sigma"] == pytest.approx(np.hypot(c["sigma_fit"], c["sigma_refit"]))
    assert not corr["gain_nm_per_v"]["corrected"] and corr["gain_nm_per_v"]["value"] == start["gain_nm_per_v"]


def test_bias_not_corrected_where_the_replica_trips(sim_cfg):
    """A fitted stage whose simulation trips the safety chain (here: a sensor trip level below the operating
    point's output) leaves the fit as it is, and the report says why."""
    cfg = C.replace(sim_cfg, **{"safety.sensor_max_v": 1.0})
    fit = {**_linear_of(cfg, (1, 2, 0)), "fit_error_db": 0.2, "phase_error_deg": 1.0, "sigma": {}}
    ms = ex.multisine(cfg)
    lin, report = ib.corrected(cfg, fit, lambda p: C.to_dict(cfg)["stage"], ms, ex.first_sequence(cfg, ms),
                               np.ones(len(ms.freqs_hz), dtype=complex), np.ones(len(ms.freqs_hz)))
    assert lin is fit and report["parameters"] is None and report["replayed"] is None
    assert "tripped" in report["skipped"] and "sensor out of range" in report["skipped"]


def test_bias_correction_arithmetic():
    """``bias = refit - fit`` in logarithms for a positive parameter, linearly for the share; ``value = fit -
    bias``; σ the fit's and the refit's in quadrature."""
    fit = {"amplifier_bandwidth_hz": 1800.0, "second_gain_fraction": 0.04, "hysteresis_phase_rad": 0.01,
           "sigma": {"amplifier_bandwidth_hz": 50.0, "second_gain_fraction": 0.001, "hysteresis_phase_rad": 0.01}}
    refit = {"amplifier_bandwidth_hz": 1600.0, "second_gain_fraction": 0.05, "hysteresis_phase_rad": 0.02,
             "sigma": {"amplifier_bandwidth_hz": 40.0, "second_gain_fraction": 0.002, "hysteresis_phase_rad": 0.01}}
    c = ib.correct(fit, refit)
    a = c["amplifier_bandwidth_hz"]
    assert a["value"] == pytest.approx(1800.0 ** 2 / 1600.0) and a["bias"] == pytest.approx(1800.0 - a["value"])
    assert a["sigma"] == pytest.approx(np.hypot(50.0, 40.0)) and a["corrected"]
    g = c["second_gain_fraction"]
    assert g["value"] == pytest.approx(0.03) and g["bias"] == pytest.approx(0.01)
    h = c["hysteresis_phase_rad"]                       # the nuisance: reported with its bias, not corrected
    assert not h["corrected"] and h["value"] == 0.01 and h["sigma"] == 0.01 and h["bias"] == pytest.approx(0.01)


def test_two_mode_bouc_wen_stage_with_one_creep_lag(sim_cfg):
    """A second mode at 3 x the first with 4 % of the gain, Bouc-Wen hysteresis, creep of one 0.3 s lag: two
    modes chosen, the modes, the Bouc-Wen parameters and the creep within 3 σ."""
    truth = C.replace(sim_cfg, **{"stage.mechanics.second_resonance_hz": 2100.0,
                                  "stage.mechanics.second_damping_ratio": 0.02,
                                  "stage.mechanics.second_gain_fraction": 0.04,
                                  "stage.piezo.hysteresis.model": "bouc_wen",
                                  "stage.piezo.creep.time_constants_s": [0.3], "stage.piezo.creep.gamma": 0.03})
    res = I.identify(truth)
    _assert_safe(res, truth)
    assert res["structure"]["modes"] == 2
    m = truth.stage.mechanics
    _within(res, "mechanics.resonance_hz", m.resonance_hz)
    _within(res, "mechanics.second_resonance_hz", m.second_resonance_hz)
    _within(res, "mechanics.second_gain_fraction", m.second_gain_fraction)
    assert res["hysteresis_model"] == "bouc_wen"
    h = truth.stage.piezo.hysteresis
    _within(res, "piezo.hysteresis.bw_a", h.bw_a / h.bw_dp)          # written with d_p = 1
    assert res["stage"]["piezo"]["hysteresis"]["bw_dp"] == 1.0
    assert res["structure"]["creep_lags"] == 1
    _within(res, "piezo.creep.gamma", 0.03)
    m = res["measured"]["piezo.creep.time_constants_s"]
    assert abs(m["value"][0] - 0.3) <= 3 * m["sigma"][0]
    _within(res, "static_gain_nm_per_v", pm.static_gain_nm_per_v(truth))
    assert res["static_gain_systematic"] is None            # Bouc-Wen: no threshold grid


def test_extra_delay_is_found(sim_cfg):
    truth = C.replace(sim_cfg, **{"stage.extra_delay_samples": 2})
    res = I.identify(truth)
    assert res["extra_delay_samples"] == 2
    assert res["resonance_hz"] == pytest.approx(700.0, rel=0.01)


# ----------------------------------------------------------------- the excitation
def test_multisine_design(sim_cfg):
    ms = ex.multisine(sim_cfg)
    idf = sim_cfg.identify
    f = ms.freqs_hz
    assert len(f) >= ex.MIN_LINES and len(np.unique(f)) == len(f) and np.all(np.diff(f) > 0)
    np.testing.assert_allclose(f / idf.f_min_hz, np.round(f / idf.f_min_hz))
    assert f[0] == idf.f_min_hz and f[-1] <= idf.f_max_fraction * sim_cfg.daq.sample_rate_hz
    assert len(ms.u_v) == round(sim_cfg.daq.sample_rate_hz / idf.f_min_hz)
    assert np.sqrt(np.mean(ms.u_v ** 2)) == pytest.approx(idf.amplitude_v, rel=1e-9)
    assert abs(np.mean(ms.u_v)) < 1e-12
    # only the lines are excited
    X = np.abs(np.fft.rfft(ms.u_v))
    other = np.ones(len(X), dtype=bool)
    other[ms.harmonics] = False
    assert X[other].max() < 1e-9 * X[ms.harmonics].max()
    assert ms.crest_factor < 3.0      # Schroeder phases and clipping iterations (a random-phase multi-sine: ~3.5)
    assert ms.max_step_v <= ex.SLEW_FRACTION * sim_cfg.safety.slew_v_per_s * sim_cfg.period_s
    assert ex.hf_rms_peak(sim_cfg, np.tile(ms.u_v, 3)) <= ex.HF_FRACTION * sim_cfg.safety.max_u_hf_rms_v
    assert abs(ms.u_v[0]) <= ms.max_step_v          # starts near the operating point


def test_multisine_follows_tighter_safety_limits(sim_cfg):
    tight = C.replace(sim_cfg, **{"safety.slew_v_per_s": 300.0, "safety.max_u_hf_rms_v": 0.02})
    ms, ms0 = ex.multisine(tight), ex.multisine(sim_cfg)
    assert ms.corner_hz < ms0.corner_hz
    assert ms.max_step_v <= ex.SLEW_FRACTION * 300.0 * tight.period_s
    assert ex.hf_rms_peak(tight, np.tile(ms.u_v, 3)) <= ex.HF_FRACTION * 0.02
    with pytest.raises(ConfigError, match="identify.amplitude_v"):
        ex.multisine(C.replace(sim_cfg, **{"identify.amplitude_v": 2.0, "safety.slew_v_per_s": 10.0}))


def test_excitation_refused_before_anything_runs(sim_cfg):
    with pytest.raises(ConfigError, match="identify.lines"):
        ex.multisine(C.replace(sim_cfg, **{"identify.lines": 40}))
    with pytest.raises(ConfigError, match="identify.operating_point_v"):
        I.identify(C.replace(sim_cfg, **{"identify.operating_point_v": 9.95}))
    with pytest.raises(ConfigError, match="identify.large_min_v"):
        I.identify(C.replace(sim_cfg, **{"identify.large_max_v": 11.0}))
    with pytest.raises(ConfigError, match="identify.triangle_hz"):
        I.identify(C.replace(sim_cfg, **{"identify.triangle_hz": 100.0, "safety.slew_v_per_s": 2000.0}))


def test_the_safety_chain_stays_active(sim_cfg):
    """A sensor trip level below the operating point's output stops the run (exit 4) at 0 V."""
    cfg = C.replace(sim_cfg, **{"safety.sensor_max_v": 1.0})
    with pytest.raises(SafetyTrip, match="sensor out of range"):
        I.identify(cfg)
    ms = ex.multisine(sim_cfg)
    seq = ex.first_sequence(sim_cfg, ms)
    with pytest.raises(SafetyTrip):
        ir.play_sequence(cfg, seq.u_v)


def test_large_loop_stays_inside_the_sensor_range(sim_cfg):
    """On a x2 stage the large loop's top is lowered so the output stays below the sensor trip level."""
    truth = _truth(sim_cfg, 700, 0.05, 2.0, 3000, 5000, "prandtl_ishlinskii")
    creep = {"y_hold_nm": 2.0 * 15705.0}
    top = ex.large_loop_top(truth, creep, 2 * 5922.0)
    assert 2.0 < top < truth.identify.large_max_v
    g_up = ex.GAIN_MARGIN * 2 * 15705.0 / 2.0
    assert 2 * 15705.0 + g_up * (top - 2.0) <= ex.SENSOR_FRACTION * 9.99 * 10000.0 * (1 + 1e-9)
    assert ex.large_loop_top(sim_cfg, {"y_hold_nm": 15705.0}, 5922.0) == sim_cfg.identify.large_max_v


def test_daqmx_identification_takes_the_device_lock(sim_cfg, tmp_path):
    cfg = C.replace(sim_cfg, **{"daq.backend": "daqmx", "daemon.lock_dir": str(tmp_path)})
    with device_lock(cfg.daq):                      # the daemon's machine-wide lock of the device
        with pytest.raises(DeviceBusy):
            I.identify(cfg)


# ----------------------------------------------------------------- MODEL.yaml
def test_model_yaml_drops_into_sim_yaml(sim_cfg, default_run, tmp_path):
    text = iy.model_yaml(default_run, str(SIM_YAML))
    head = text.split("\nstage:")[0]
    assert all(line.startswith("#") for line in head.strip().splitlines())
    assert "measured:" in head and str(SIM_YAML) in head and default_run["started"] in head
    frag = yaml.safe_load(text)                    # plain YAML 1.1: every number reads back as a number
    assert set(frag) == {"stage", "identified"}
    assert frag["stage"] == default_run["stage"]
    alone = C.from_dict({**frag, "daq": {"backend": "sim"}})   # the fragment and a backend: a config
    assert alone.stage.mechanics.resonance_hz == default_run["resonance_hz"]      # full precision
    data = C.to_dict(sim_cfg)
    data.update(frag)
    merged = C.from_dict(data)                     # ... and drops into configs/sim.yaml as it is
    before, rest = SIM_YAML.read_text().split("\nstage:", 1)        # sim.yaml with MODEL.yaml for its stage:
    path = tmp_path / "merged.yaml"
    path.write_text(before + "\n" + text + "\ndaemon:" + rest.split("\ndaemon:", 1)[1])
    from_file = C.load(path)
    assert from_file.stage == merged.stage and from_file.identified == merged.identified
    assert pm.static_gain_nm_per_v(merged) == pytest.approx(default_run["dc_gain_nm_per_v"], rel=1e-12)
    assert merged.stage.sensor.nm_per_v == sim_cfg.sensor.nm_per_v
    assert merged.stage.amplifier.gain == sim_cfg.stage.amplifier.gain
    assert merged.identified.small_signal_gain_nm_per_v == default_run["small_signal_gain_nm_per_v"]


def test_measured_response_agrees_with_the_fitted_stage(sim_cfg, default_run):
    """plant.model.linear_model of the stage in MODEL.yaml, scaled to the small-signal gain, reproduces the
    measured response stored beside it."""
    frag = yaml.safe_load(iy.model_yaml(default_run))
    data = C.to_dict(sim_cfg)
    data.update(frag)
    cfg = C.from_dict(data)
    idf = cfg.identified
    f, coh = np.asarray(idf.freqs_hz), np.asarray(idf.coherence)
    H = np.asarray(idf.magnitude_nm_per_v) * np.exp(1j * np.radians(idf.phase_deg))
    scale = idf.small_signal_gain_nm_per_v / pm.static_gain_nm_per_v(cfg)
    Hm = pm.linear_model(cfg, gain_scale=scale).frequency_response(f)
    use = coh >= 0.9
    err = np.log(Hm[use] / H[use])
    db = 20 / np.log(10) * np.sqrt(np.mean(err.real ** 2))
    deg = np.degrees(np.sqrt(np.mean(np.angle(np.exp(1j * err.imag)) ** 2)))
    # the linear part alone, corrected for the fit's bias: the hysteresis' lag and droop at the multi-sine's
    # amplitude stay in the difference (docs/identify.md); the fit itself matched the lines closer
    assert db == pytest.approx(idf.fit_error_db, rel=1e-3, abs=1e-3) and db < 1.0
    assert deg < 4.0
    b = default_run["bias"]
    assert b["fit_error_db_uncorrected"] < 0.5 and b["phase_error_deg_uncorrected"] < 3.0 and b["skipped"] is None
    # the written stage with its hysteresis, simulated under run 1, reproduces the measurement, closer than the fit's
    rp = default_run["bias"]["replayed"]
    assert rp["corrected"]["fit_error_db"] < 0.5 and rp["corrected"]["phase_error_deg"] < 3.0
    assert rp["corrected"]["fit_error_db"] < rp["fitted"]["fit_error_db"]
    assert rp["corrected"]["phase_error_deg"] < rp["fitted"]["phase_error_deg"]
    # the stored phase is continuous along the model's (no 360° jumps between lines)
    assert np.max(np.abs(np.degrees(np.unwrap(np.angle(Hm[use]))) - np.asarray(idf.phase_deg)[use])) < 20.0
    # and the margins tool reads it
    from piezo_rt.tools import margins
    assert margins.measured_margins(cfg) is not None


# ----------------------------------------------------------------- the CLI
def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "piezo_rt.cli", *args], capture_output=True, text=True,
                          timeout=600, env=env, cwd=ROOT)


JSON_KEYS = {"resonance_hz", "damping_ratio", "dc_gain_nm_per_v", "fit_error_db", "coherence_min",
             "hysteresis_percent", "amplifier_bandwidth_hz", "sensor_bandwidth_hz", "extra_delay_samples",
             "small_signal_gain_nm_per_v", "hysteresis_model", "creep_gamma", "noise_nm_rms", "runs", "trip",
             "excitation", "stage", "identified", "out"}


def test_cli_json_model_and_plots(tmp_path, default_run, monkeypatch, capsys):
    """``piezo-rt identify --json --out --plot`` (in this process): the identification of configs/sim.yaml is
    ``default_run``'s (the same config, deterministic), so it is not run twice; the whole command runs through
    the NI-DAQmx backend below (test_daqmx_backend_on_the_fake_driver)."""
    import copy
    from piezo_rt.cli.parser import main
    pytest.importorskip("matplotlib")
    asked = []

    def identify(cfg, log=print):
        asked.append(cfg)
        return copy.deepcopy(default_run)

    monkeypatch.setattr(I, "identify", identify)
    monkeypatch.chdir(ROOT)
    out = tmp_path / "MODEL.yaml"
    assert main(["identify", "configs/sim.yaml", "--out", str(out), "--json", "--plot", str(tmp_path / "png")]) == 0
    assert asked == [C.load(SIM_YAML)]
    d = json.loads(capsys.readouterr().out)
    assert JSON_KEYS <= set(d)
    assert d["trip"] is None and all(run["trip"] is None for run in d["runs"])
    assert d["resonance_hz"] == pytest.approx(700.0, rel=0.05)
    assert d["dc_gain_nm_per_v"] == pytest.approx(10000.0, rel=0.10)
    frag = yaml.safe_load(out.read_text())
    assert C.from_dict({**frag, "daq": {"backend": "sim"}}).stage.mechanics.resonance_hz == d["resonance_hz"]
    assert [Path(p).name for p in d["plots"]] == ["identify_bode.png", "identify_hysteresis.png"]
    for p in d["plots"]:
        assert Path(p).read_bytes()[:8] == PNG_SIGNATURE and Path(p).stat().st_size > 1000


def test_cli_trip_exits_4(tmp_path):
    from piezo_rt.cli.parser import main
    data = yaml.safe_load(SIM_YAML.read_text().replace("sensor_max_v: 9.99", "sensor_max_v: 1.0"))
    cfg = tmp_path / "trip.yaml"
    cfg.write_text(yaml.safe_dump(data))
    assert main(["identify", str(cfg), "--out", str(tmp_path / "m.yaml")]) == 4
    assert not (tmp_path / "m.yaml").exists()
    assert main(["identify", str(cfg), "--out", str(tmp_path / "no" / "m.yaml")]) == 2


# ----------------------------------------------------------------- through NI-DAQmx (the fake driver)
def test_daqmx_backend_on_the_fake_driver(tmp_path, fake_daqmx_env, default_run):
    data = yaml.safe_load(SIM_YAML.read_text())
    data["daq"].update(backend="daqmx", clock="virtual", wait_mode="wait_for_interrupt")
    data["daemon"].update(lock_dir=str(tmp_path), socket_path=str(tmp_path / "c.sock"),
                          telemetry_dir=str(tmp_path / "tlm"))
    cfg = tmp_path / "daqmx.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp_path / "MODEL.yaml"
    r = _cli("identify", str(cfg), "--out", str(out), "--json", env=fake_daqmx_env())
    assert r.returncode == 0, r.stderr[-3000:]
    assert "fake driver" in r.stderr and "locked device ni-" in r.stderr     # the board's serial, machine-wide
    d = json.loads(r.stdout)
    assert d["backend"] == "daqmx" and d["trip"] is None
    assert all(run["slew_limited"] == 0 and run["trip"] is None for run in d["runs"])
    assert d["resonance_hz"] == pytest.approx(default_run["resonance_hz"], rel=0.05)
    assert d["resonance_hz"] == pytest.approx(700.0, rel=0.05)
    assert d["dc_gain_nm_per_v"] == pytest.approx(default_run["dc_gain_nm_per_v"], rel=0.10)
    assert os.path.exists(out)


def test_daqmx_sigterm_ramps_to_0v(tmp_path, fake_daqmx_env):
    """SIGTERM while the loop runs on NI-DAQmx: the loop ramps to 0 V (the last AO writes are 0), the device
    lock is released, exit 130."""
    import signal
    import time
    from piezo_rt.fakedaq.build import read_ao_log
    data = yaml.safe_load(SIM_YAML.read_text())
    data["daq"].update(backend="daqmx", clock="virtual", wait_mode="wait_for_interrupt")
    data["daemon"].update(lock_dir=str(tmp_path))
    data["safety"].update(max_late_per_s=10**9, max_late_in_row=10**9)   # the paced fake on a shared CI machine
    cfg = tmp_path / "daqmx.yaml"
    cfg.write_text(yaml.safe_dump(data))
    log = tmp_path / "ao.bin"
    env = fake_daqmx_env(FAKE_DAQMX_CLOCK="realtime", FAKE_DAQMX_AO_LOG=str(log))
    p = subprocess.Popen([sys.executable, "-m", "piezo_rt.cli", "identify", str(cfg), "--out", str(tmp_path / "m.yaml")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        while p.poll() is None and not (log.exists() and log.stat().st_size > 8 * 20000):   # 1 s into run 1
            time.sleep(0.1)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err[-2000:]
    ao = read_ao_log(log)
    assert ao.max() > 1.0 and np.all(ao[-2:] == 0.0)
    assert np.max(np.abs(np.diff(ao))) <= 0.1 + 1e-9          # the ramp too is within the slew limit
    assert not (tmp_path / "m.yaml").exists()
    from piezo_rt import paths
    with DeviceLock(paths.system_dir() / "ni-0FA4E000.lock"):   # released (machine-wide: the fake's serial number)
        pass


def test_bouc_wen_is_kept_only_where_it_explains_clearly_more_than_prandtl_ishlinskii():
    pi, bw = {"model": "prandtl_ishlinskii", "residual_rms_nm": 3.54}, {"model": "bouc_wen", "residual_rms_nm": 3.38}
    assert I.choose_hysteresis(pi, bw) is pi            # the hysteresis-free stage: both at the noise, BW degenerate
    bw["residual_rms_nm"] = 2.3
    pi["residual_rms_nm"] = 191.0                        # the soft Bouc-Wen stage of issue 14
    assert I.choose_hysteresis(pi, bw) is bw
    bw["residual_rms_nm"] = I.BOUC_WEN_MIN_GAIN * pi["residual_rms_nm"]
    assert I.choose_hysteresis(pi, bw) is pi             # the bound itself keeps the simpler, exactly inverted model
