"""The paper's claims and the issue's bar on the simulated stage, for the presets as they are.

configs/sim.yaml is the product (tracking_smc: eq. 27 + feedforward + integral action, tuned robustly
on the identified default stage); configs/paper.yaml is eq. (27) with the paper's gains.
"""


import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt import metrics
from piezo_rt.control import layout as cl
from piezo_rt.runtime.offline import simulate
from piezo_rt.tools import experiments as E
from piezo_rt.tools import margins as M
from piezo_rt.tools import tuning

SIM = C.load("configs/sim.yaml")
PAPER = C.load("configs/paper.yaml")
PI = C.replace(SIM, **{"controller.law": "pi", "controller.feedforward.enabled": False})


@pytest.fixture(scope="module")
def table2():
    return E.table2(SIM)


@pytest.mark.parametrize("amplitude_nm", [312.5, 5000.0, 40000.0])
def test_table1_within_a_third_of_the_paper_without_a_limit_cycle(amplitude_nm):
    res = E.table1(SIM, amplitude_nm)
    assert [r["f_hz"] for r in res["rows"]] == [1.0, 10.0, 50.0, 100.0]
    for r in res["rows"]:
        assert r["trip"] is None and not r["limit_cycle"], r
        assert r["e_percent"] <= r["paper_e_percent"] / 3.0, r     # today at most 0.16x the paper
        assert r["slew_limited_fraction"] == 0.0 and r["u_hf_rms_v"] < tuning.U_HF_QUIET_V, r
    assert res["at_or_below_paper"] and not res["limit_cycle"]


def test_table2_against_a_pi_tuned_by_the_same_rule(table2):
    assert table2["smc"]["trip"] is None and table2["pi"]["trip"] is None
    assert not table2["smc"]["limit_cycle"] and not table2["pi"]["limit_cycle"]
    assert table2["ratio"] <= 0.66, table2
    # the PI is the paper's baseline, without the feedforward; with it, the law still does better
    assert table2["ratio_pi_feedforward"] < 1.0


@pytest.mark.parametrize("cfg", [SIM, PI], ids=["tracking_smc", "pi"])
def test_presets_have_their_margins_on_the_model(cfg):
    a = M.analyse(cfg)
    assert a["stable"] and a["gain_margin_db"] >= 6.0 and a["phase_margin_deg"] >= 40.0, a


@pytest.mark.parametrize("cfg", [SIM, PI], ids=["tracking_smc", "pi"])
def test_presets_hold_the_family_without_a_trip_or_a_limit_cycle(cfg):
    res = tuning.robustness(cfg)
    assert not res["tripped"] and not res["limit_cycle"], [(r["member"], r["trip"], r["limit_cycle"])
                                                          for r in res["rows"]]
    assert all(r["stable"] for r in res["rows"])
    if cfg is SIM:                      # the tuner's verdict on the preset (tests/test_tuning.py: a bad one fails it)
        assert res["passed"], res["failed"]


def test_stage_is_not_made_easy(table2):
    st = table2["stage"]
    assert st["hysteresis_percent"] >= 2.0
    assert st["hysteresis_full_stroke_percent"] >= 10.0
    assert st["noise_nm_rms"] >= 2.0
    assert st["stroke_um"] >= 100.0
    assert st["ai_lsb_nm"] == pytest.approx(20.0 / 2**16 * 10000.0, rel=1e-3)
    assert st["resonance_hz"] == 700.0 and st["damping_ratio"] == 0.05


def test_paper_preset_is_eq27_exactly():
    c = PAPER.controller
    assert c.law == "boundary_layer" and c.rho1 == 0.0 and c.rho2 == 0.7 and c.eps == 10.0
    assert c.lambdas == (12.0, 48.0, 64.0) and PAPER.observer.xi == 1e7 and PAPER.observer.alpha == 0.0
    assert not c.feedforward.enabled and not PAPER.filters.notch_hz and c.ki_v_per_nm_s == 0.0


def test_paper_gains_chatter_and_the_oscillation_trip_stops_them():
    """docs/background.md#time-unit: with ρ2 = 0.7 V and ε = 10 (1 ms time unit) the loop is a relay on a 10 µm/V stage."""
    res = E.table1(C.replace(PAPER, **{"experiment.window_s": 1.0}))
    for r in res["rows"]:
        assert r["trip"] and "oscillation" in r["trip"] and r["limit_cycle"], r
        assert r["error_peak_nm"] > 1000.0


@pytest.mark.parametrize("faults", ["missed@30000:20", "missed@30000:160", "stalls@25000:80:4000:8",
                                    "stalls@25000:160:6000:5"])
def test_stalls_of_1_to_8_ms_resume_without_exciting_the_resonance(faults):
    """Single and repeated stalls (1-8 ms at 20 kHz): no trip, no limit cycle, a quiet command."""
    c = E.sine_config(C.replace(SIM, **{"safety.max_late_in_row": 200}), E.MULTISINE_HZ)
    r = simulate(c, 3.0, faults=faults)
    j = r.judge(1.0, 3.0)
    assert j["trip"] is None and not j["limit_cycle"], j
    assert j["u_hf_rms_v"] < tuning.U_HF_QUIET_V, j
    resumed = np.nonzero(r.flags & cl.FLAG_RESUME)[0]
    assert len(resumed) == (1 if faults.startswith("missed") else int(faults.rsplit(":", 1)[1]))
    # 20 ms after each stall the error is back to what it is without stalls
    r0 = simulate(c, 3.0)
    base = metrics.e_rms(r0.e_nm[r0.window(1.0, 3.0)])
    for k in resumed:
        tail = r.e_nm[k + 400:k + 800]
        assert metrics.e_rms(tail) < 3.0 * base + 5.0, (k, metrics.e_rms(tail), base)


@pytest.fixture(scope="module")
def derivatives():
    """The derivatives experiment of the preset (its sweep too), shared by the two tests below."""
    return E.derivatives(SIM)


def test_derivatives_ltr_beats_lowpass_difference(derivatives):
    res = derivatives
    rows = {r["order"]: r for r in res["rows"]}
    assert rows[1]["ltr_rms"] < rows[1]["lpf_rms"]
    assert rows[2]["ltr_rms"] < rows[2]["lpf_rms"]
    assert rows[3]["lpf_rms"] >= 10.0 * rows[3]["ltr_rms"]
    assert res["observer_time_unit_s"] == 0.3


def test_derivatives_sweep_says_where_ltr_wins_and_where_it_loses(derivatives):
    """The headline τ is one point of a sweep; the sweep shows that other τ lose on some order."""
    res = derivatives
    taus = [s["time_unit_s"] for s in res["sweep"]]
    assert taus == sorted(set(E.DERIVATIVES_SWEEP_TAU_S) | {0.3})
    at = res["sweep"][taus.index(0.3)]
    assert at["lpf_over_ltr"] == [r["lpf_over_ltr"] for r in res["rows"]]
    assert 0.3 in res["ltr_better_on_every_order_s"]
    assert set(res["ltr_better_on_every_order_s"]) != set(taus)      # it does not win everywhere
    assert res["ltr_better_on_every_order_s"] == [s["time_unit_s"] for s in res["sweep"]
                                                  if all(x > 1.0 for x in s["lpf_over_ltr"])]


def test_band_limited_derivatives_are_exact_for_a_sine():
    T = 1e-4
    t = np.arange(20000) * T          # 2 s: whole periods of 1 Hz and 3 Hz
    x = 2.0 * np.sin(2 * np.pi * t) + 0.5 * np.cos(2 * np.pi * 3 * t)
    d = E.band_limited_derivatives(x, T, 10.0)
    w1, w3 = 2 * np.pi, 6 * np.pi
    np.testing.assert_allclose(d[:, 1], 2 * w1 * np.cos(w1 * t) - 0.5 * w3 * np.sin(w3 * t), atol=1e-9)
    np.testing.assert_allclose(d[:, 3], -2 * w1**3 * np.cos(w1 * t) + 0.5 * w3**3 * np.sin(w3 * t), atol=1e-6)
