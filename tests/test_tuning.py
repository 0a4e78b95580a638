"""The robust tuner: what the model fixes, the linear admission, and a tuning on a stage not in the repository."""

import json
import subprocess
import sys

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.control import filters
from piezo_rt.plant import model
from piezo_rt.tools import margins as M
from piezo_rt.tools import tuning

SIM = C.load("configs/sim.yaml")
#: the previous session's tuned eq. (27) (git 9123409): stable only thanks to the hysteresis's low small-signal gain
OLD_SMC = C.replace(SIM, **{"controller.law": "boundary_layer", "controller.time_unit_s": 0.00019255984956668626,
                            "observer.xi": 890124.1406724314, "observer.alpha": 492.0032646749317,
                            "controller.eps": 176664.5995449269, "controller.rho2": 1.0, "controller.rho1": 0.0,
                            "filters.notch_hz": [], "filters.notch_depth_db": [], "filters.notch_width_hz": [],
                            "controller.feedforward.enabled": False})


def test_feedforward_model_is_the_stage_in_ao_volts():
    ff = tuning.feedforward_model(SIM)
    st = SIM.stage
    h = st.piezo.hysteresis
    total = h.linear_weight + sum(h.weights)
    assert ff["controller.feedforward.gain_nm_per_v"] == pytest.approx(model.static_gain_nm_per_v(SIM))
    assert ff["controller.feedforward.gain_nm_per_v"] == pytest.approx(st.amplifier.gain * st.piezo.nm_per_v)
    np.testing.assert_allclose(ff["controller.feedforward.thresholds_v"], np.array(h.thresholds_v) / st.amplifier.gain)
    assert ff["controller.feedforward.linear_weight"] + sum(ff["controller.feedforward.weights"]) == pytest.approx(1.0)
    assert ff["controller.feedforward.linear_weight"] == pytest.approx(h.linear_weight / total)


def test_preview_is_the_low_frequency_delay_of_stage_and_notch():
    c = tuning.prepared(C.replace(SIM, **{"controller.law": "tracking_smc"}))
    f = 20.0
    P = model.linear_model(c).frequency_response(f)
    N = filters.response(filters.notch(c.filters.notch_hz[0], c.filters.notch_depth_db[0], c.filters.notch_width_hz[0],
                                       c.period_s), f, c.period_s)
    assert c.controller.feedforward.preview_s == pytest.approx(-np.angle(P * N) / (2 * np.pi * f))
    # more than the HWTSP sample and a half: the amplifier's, the sensor's and the notch's lags
    assert c.controller.feedforward.preview_s > 1.5 * c.period_s


def test_prepared_puts_the_notch_at_the_resonance_and_keeps_the_pi_the_papers():
    c = tuning.prepared(C.replace(SIM, **{"controller.law": "tracking_smc"}))
    assert c.filters.notch_hz == (SIM.stage.mechanics.resonance_hz,) and c.controller.feedforward.enabled
    p = tuning.prepared(C.replace(SIM, **{"controller.law": "pi"}))
    assert not p.controller.feedforward.enabled
    kept = tuning.prepared(C.replace(SIM, **{"controller.law": "pi"}), fixed_filters=True)
    assert kept.filters == SIM.filters


def test_linear_screen_refuses_the_old_tuning_and_the_preset_keeps_its_margins():
    screen = tuning.LinearScreen(SIM)
    ok, info = screen(OLD_SMC)
    assert not ok and info["spectral_radius"] > 1.0     # unstable at the large-signal gain (issue 8's "real margin")
    # the preset was admitted on the identified model's family; on the true stage's it keeps its margins
    # on the model and every member stays stable with gain margin to spare
    _, info = screen(SIM)
    assert info["gain_margin_db"] >= tuning.GM_MIN_DB and info["phase_margin_deg"] >= tuning.PM_MIN_DEG, info
    assert info["spectral_radius"] < 1.0 and min(info["member_gm_db"].values()) > 0.5, info


def test_family_is_the_issues():
    names = [n for n, _ in M.family(SIM)]
    assert names == ["model", "gain x0.5", "gain x2", "resonance -20 %", "resonance +20 %", "damping x0.5",
                     "delay +1 sample", "hysteresis off", "hysteresis doubled"]
    fam = dict(M.family(SIM))
    assert fam["gain x2"].stage.piezo.nm_per_v == 2 * SIM.stage.piezo.nm_per_v
    assert fam["delay +1 sample"].stage.extra_delay_samples == SIM.stage.extra_delay_samples + 1
    assert fam["hysteresis doubled"].stage.piezo.hysteresis.thresholds_v == tuple(
        2 * t for t in SIM.stage.piezo.hysteresis.thresholds_v)


#: a stage not in the repository, inside the identification's ranges: stiffer, less damped, more gain,
#: a slow amplifier, a fast sensor, Bouc-Wen hysteresis
UNSEEN = C.replace(SIM, **{"stage.mechanics.resonance_hz": 1300.0, "stage.mechanics.damping_ratio": 0.02,
                           "stage.piezo.nm_per_v": 1500.0, "stage.amplifier.bandwidth_hz": 1500.0,
                           "stage.sensor.bandwidth_hz": 8000.0, "stage.piezo.hysteresis.model": "bouc_wen"})


@pytest.mark.slow
def test_tune_on_an_unseen_stage_meets_its_margins_and_holds_the_family():
    best, rep = tuning.tune(C.replace(UNSEEN, **{"controller.law": "tracking_smc"}), log=lambda s: None,
                            n_screen=64, n_score=3, maxiter=12)
    assert rep["gain_margin_db"] >= tuning.GM_MIN_DB and rep["phase_margin_deg"] >= tuning.PM_MIN_DEG
    a = M.analyse(best)
    assert a["stable"] and a["gain_margin_db"] == pytest.approx(rep["gain_margin_db"], abs=0.2)
    assert all(r["trip"] is None and not r["limit_cycle"] for r in rep["family"])
    assert all(r["trip"] is None and not r["limit_cycle"] for r in rep["verification"])
    assert {r["test"].split(": ", 1)[1].split(" ")[0] for r in rep["verification"]} == {"step", "triangle"}
    assert best.filters.notch_hz == (1300.0,)
    assert rep["wall_s"] > 0 and rep["family_worst_e_rms_nm"] == max(r["e_rms_nm"] for r in rep["family"])


@pytest.mark.slow
def test_cli_tune_writes_a_whole_config_with_its_margins(tmp_path):
    src = tmp_path / "in.yaml"
    src.write_text(open("configs/sim.yaml").read())
    out = tmp_path / "tuned.yaml"
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "tune", "pi", str(src), "--quick", "--fixed-filters",
                        "--out", str(out), "--json"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(r.stdout)
    text = out.read_text()
    assert text.startswith("# tuned by `piezo-rt tune") and "gain margin" in text.splitlines()[0]
    tuned = C.load(out)
    assert tuned.controller.law == SIM.controller.law            # a second law: its gains, not the config's law
    assert tuned.controller.pi.kp_v_per_nm == pytest.approx(rep["values"]["controller.pi.kp_v_per_nm"])
    assert tuned.filters == SIM.filters and tuned.stage == SIM.stage
    assert "# E-509 sensor monitor output" in text              # the input's comments are kept
