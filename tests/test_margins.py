"""piezo_rt.tools.margins.margins against analytic answers: a third-order loop whose gain and phase margins
have closed forms, and a crossover near +1 (the angle to -1 is reported, not a wrapped negative number)."""

import numpy as np
import pytest
from scipy.optimize import brentq

from piezo_rt.tools import margins

W = np.geomspace(1e-3, 1e3, 200001)                    # rad/s, used as the "frequency" axis


def _l3(k, w):
    s = 1j * w
    return k / (s * (s + 1.0) * (s + 2.0))


@pytest.mark.parametrize("k", [1.0, 2.0, 4.0])
def test_third_order_loop_margins_are_the_closed_forms(k):
    m = margins.margins(_l3(k, W), W)
    # phase -180 deg where w^2 = 2: |L| = k / 6 there
    assert m["phase_crossover_hz"] == pytest.approx(np.sqrt(2.0), rel=1e-6)
    assert m["gain_margin_db"] == pytest.approx(20 * np.log10(6.0 / k), abs=1e-6)
    wc = brentq(lambda w: abs(_l3(k, w)) - 1.0, 1e-3, 1e3)
    pm = 180.0 + np.degrees(np.angle(_l3(k, wc)))
    assert m["crossover_hz"] == pytest.approx(wc, rel=1e-6)
    assert m["phase_margin_deg"] == pytest.approx(pm, abs=1e-4)


def test_no_crossover_is_an_infinite_margin():
    m = margins.margins(0.5 / (1 + 1j * W), W)
    assert m["gain_margin_db"] == np.inf and m["phase_margin_deg"] == np.inf and m["crossover_hz"] is None


def test_a_crossover_near_plus_one_is_far_from_minus_one():
    # |L| falls through 1 at an angle of +10 deg: 170 deg away from -1 (a wrap would report -170)
    L = (2.0 / (1.0 + W)) * np.exp(1j * np.radians(10.0))
    m = margins.margins(L, W)
    assert m["crossover_hz"] == pytest.approx(1.0, rel=1e-6)
    assert m["phase_margin_deg"] == pytest.approx(170.0, abs=1e-6)
    # and at -170 deg the same distance from +1 is 10 deg from -1
    m = margins.margins(L * np.exp(1j * np.radians(-180.0)), W)
    assert m["phase_margin_deg"] == pytest.approx(10.0, abs=1e-6)


# ------------------------------------------------------------------ set's check (issue 14 item 5)
from piezo_rt import config as C  # noqa: E402
from piezo_rt.tools import margins as M  # noqa: E402

SIM = C.load("configs/sim.yaml")
KI = SIM.controller.ki_v_per_nm_s


def test_the_preset_meets_the_bars_and_1000x_its_integral_gain_does_not():
    assert M.check_controller(SIM) is None
    assert M.check_controller(C.replace(SIM, **{"controller.ki_v_per_nm_s": 0.9 * KI})) is None
    why = M.check_controller(C.replace(SIM, **{"controller.ki_v_per_nm_s": 1000 * KI}))
    assert why and "gain margin" in why and "bars 6 dB, 40 deg" in why, why
    # the issue's `set controller.law=pi controller.pi.ki_v_per_nm_s=1e4`
    why = M.check_controller(C.replace(SIM, **{"controller.law": "pi", "controller.pi.ki_v_per_nm_s": 1e4}))
    assert why and "unstable" in why
    assert "no linear model" in M.check_controller(C.replace(SIM, **{"controller.law": "sgn"}))


def test_the_check_is_made_on_the_model_the_controller_was_tuned_on():
    # a tuned_on: model with 4x the gain: the preset's controller has no 6 dB there
    d = C.to_dict(SIM)
    d["tuned_on"] = {"recorded": True, "stage": dict(d["stage"])}
    d["tuned_on"]["stage"]["piezo"] = dict(d["stage"]["piezo"], nm_per_v=4 * SIM.stage.piezo.nm_per_v)
    cfg = C.from_dict(d)
    assert M.tuned_model(cfg).stage.piezo.nm_per_v == 4 * SIM.stage.piezo.nm_per_v
    why = M.check_controller(cfg)
    assert why and "tuned_on" in why
    assert M.check_controller(C.from_dict(dict(d, tuned_on={"recorded": False}))) is None   # else its stage:


def test_set_refuses_a_controller_below_the_bars_and_keeps_the_running_one(make_cfg, daemons):
    from harness import cli, cli_json, wait_samples
    cfg = make_cfg("margins")
    sock, started = daemons.start(cfg)
    wait_samples(sock, 2000)
    bad = cli("set", "--socket", sock, f"controller.ki_v_per_nm_s={1000 * KI!r}")
    assert bad.returncode == 2, bad
    assert "controller.ki_v_per_nm_s" in bad.stderr and "gain margin" in bad.stderr and "Traceback" not in bad.stderr
    st = cli_json("status", "--socket", sock, "--json")
    assert st["state"] == "running" and st["trip"] is None
    sgn = cli("set", "--socket", sock, "controller.law=sgn")
    assert sgn.returncode == 2 and "no linear model" in sgn.stderr, sgn
    ok = cli_json("set", "--socket", sock, f"controller.ki_v_per_nm_s={0.9 * KI!r}", "--json")
    assert ok["ok"] and ok["applied"] == {"controller.ki_v_per_nm_s": 0.9 * KI}
    assert cli_json("status", "--socket", sock, "--json")["state"] == "running"


# ------------------------------------------------------------------ the family sized by what was measured (item 3)
from piezo_rt.plant import model as pm  # noqa: E402


def _identified(cfg, bump_hz=3000.0, bump=0.2, **sigma):
    """``cfg`` with an ``identified:`` response: the model's own, missed by ``bump`` (relative) at one line."""
    f = np.geomspace(5.0, 9000.0, 60)
    f[np.argmin(np.abs(f - bump_hz))] = bump_hz
    H = pm.linear_model(cfg).frequency_response(f) * np.where(f == bump_hz, 1.0 + bump, 1.0)
    return C.replace(cfg, **{"identified.freqs_hz": list(f), "identified.magnitude_nm_per_v": list(np.abs(H)),
                             "identified.phase_deg": list(np.degrees(np.unwrap(np.angle(H)))),
                             "identified.coherence": [1.0] * len(f),
                             "identified.small_signal_gain_nm_per_v": pm.static_gain_nm_per_v(cfg),
                             **{f"identified.{k}": v for k, v in sigma.items()}})


def test_a_measured_family_spans_three_sigma_and_the_largest_residual():
    G = pm.static_gain_nm_per_v(SIM)
    cfg = _identified(SIM, static_gain_sigma_nm_per_v=0.01 * G, resonance_sigma_hz=5.0, damping_sigma=0.004,
                      amplifier_bandwidth_sigma_hz=100.0)
    fam = dict(M.family(cfg))
    assert "gain x0.5" not in fam and "resonance -20 %" not in fam          # no fixed guess where it was measured
    g = SIM.stage.piezo.nm_per_v
    assert fam["gain +3σ"].stage.piezo.nm_per_v == pytest.approx(1.03 * g)
    assert fam["gain -3σ"].stage.piezo.nm_per_v == pytest.approx(0.97 * g)
    assert fam["resonance -3σ"].stage.mechanics.resonance_hz == pytest.approx(SIM.stage.mechanics.resonance_hz - 15)
    assert fam["damping -3σ"].stage.mechanics.damping_ratio == pytest.approx(SIM.stage.mechanics.damping_ratio - 0.012)
    assert fam["amplifier lag -3σ"].stage.amplifier.bandwidth_hz == pytest.approx(SIM.stage.amplifier.bandwidth_hz - 300)
    assert "sensor lag -3σ" not in fam                                        # its σ was not estimated
    assert {"delay +1 sample", "hysteresis off", "hysteresis doubled"} <= set(fam)
    # the residual the model class leaves: a lightly damped mode at that line, with that magnitude there
    f_r, r = M.largest_residual(cfg)
    assert f_r == 3000.0 and abs(r) == pytest.approx(0.2, rel=1e-6)
    mode = fam["unmodelled mode 3000 Hz"]
    assert mode.stage.mechanics.second_resonance_hz == 3000.0
    assert mode.stage.mechanics.second_damping_ratio == M.UNMODELLED_DAMPING
    P0, P1 = (pm.linear_model(c).frequency_response(3000.0) for c in (SIM, mode))
    assert abs(P1 - P0) == pytest.approx(0.2 * abs(P0), rel=1e-6)
    # the evaluation's corners combine them (the tuner never scores there)
    names = [n for n, _ in M.evaluation_members(cfg)]
    assert names == ["gain +3σ + delay +1 + lags, mode", "gain -3σ + hysteresis x2"]


def test_where_a_sigma_was_not_estimated_the_fixed_member_is_the_floor():
    fam = dict(M.family(_identified(SIM)))
    assert {"gain x0.5", "gain x2", "resonance -20 %", "resonance +20 %", "damping x0.5"} <= set(fam)
    assert [n for n, _ in M.family(SIM)] == ["model", "gain x0.5", "gain x2", "resonance -20 %", "resonance +20 %",
                                             "damping x0.5", "delay +1 sample", "hysteresis off", "hysteresis doubled"]
