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
