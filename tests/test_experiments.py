"""The paper's claims on the simulated stage, as the issue states them.

Table 1 on this stage is *not* at or below the paper's figures at 1 and 10 Hz:
eq. (27) has no integral action, so the 312.5 nm offset of eq. (25) leaves a
steady error (README, "What limits Table 1"). The test pins what holds and
what does not, so a change in either direction is seen.
"""

import math

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.tools import experiments as E
from piezo_rt.tools import tuning

SIM = C.load("configs/sim.yaml")
PAPER = C.load("configs/paper.yaml")


@pytest.fixture(scope="module")
def table2():
    return E.table2(SIM)


def test_table2_smc_beats_tuned_pi_by_the_papers_margin(table2):
    assert table2["smc_trip"] == 0 and table2["pi_trip"] == 0
    assert table2["ratio"] <= 0.66, table2


def test_pi_gains_are_a_local_optimum_on_this_stage():
    """The stored PI gains: no ±25 % change of K_P or K_I lowers the multi-sine e_rms by more than 1 %."""
    cfg = E.sine_config(C.replace(SIM, **{"controller.law": "pi"}), E.MULTISINE_HZ)
    t0, t1 = E.steady_window(cfg)
    kp, ki = SIM.controller.pi.kp_v_per_nm, SIM.controller.pi.ki_v_per_nm_s
    base = tuning.score(cfg, {}, t1, t0)
    for dkp, dki in ((1.25, 1), (0.75, 1), (1, 1.25), (1, 0.75)):
        v = tuning.score(cfg, {"controller.pi.kp_v_per_nm": kp * dkp, "controller.pi.ki_v_per_nm_s": ki * dki},
                         t1, t0)
        assert v >= 0.99 * base, (dkp, dki, v, base)


def test_stage_is_not_made_easy(table2):
    st = table2["stage"]
    assert st["hysteresis_percent"] >= 2.0
    assert st["hysteresis_full_stroke_percent"] >= 10.0
    assert st["noise_nm_rms"] >= 2.0
    assert st["stroke_um"] >= 100.0
    assert st["ai_lsb_nm"] == pytest.approx(20.0 / 2**16 * 10000.0, rel=1e-3)


def test_table1_rows_and_the_gap_to_the_paper():
    res = E.table1(SIM)
    rows = {r["f_hz"]: r for r in res["rows"]}
    assert set(rows) == {1.0, 10.0, 50.0, 100.0}
    assert all(r["trip"] == 0 and math.isfinite(r["e_rms_nm"]) for r in rows.values())
    # The tuned SMC is not at or below the paper's figures on this stage: eq. (27) has no integral
    # action, and the steady error from the 312.5 nm offset dominates at every frequency (README).
    assert res["at_or_below_paper"] is False
    assert rows[1.0]["e_rms_nm"] > 14.7
    # the error is mostly that offset: its mean is most of its rms at 1 Hz
    assert res["rows"][0]["e_mean_nm"] ** 2 > 0.5 * rows[1.0]["e_rms_nm"] ** 2


def test_paper_gains_chatter_by_micrometres():
    """NOTES §2: with ρ2 = 0.7 V and ε = 10 (1 ms time unit) the loop is a relay on a 10 µm/V stage."""
    res = E.table1(C.replace(PAPER, **{"experiment.window_s": 1.0}))
    assert all(r["e_rms_nm"] > 1000.0 for r in res["rows"])


def test_derivatives_ltr_beats_lowpass_difference():
    res = E.derivatives(SIM)
    rows = {r["order"]: r for r in res["rows"]}
    assert rows[1]["ltr_rms"] < rows[1]["lpf_rms"]
    assert rows[2]["ltr_rms"] < rows[2]["lpf_rms"]
    assert rows[3]["lpf_rms"] >= 10.0 * rows[3]["ltr_rms"]
    assert res["observer_time_unit_s"] == 0.3


def test_band_limited_derivatives_are_exact_for_a_sine():
    T = 1e-4
    t = np.arange(20000) * T          # 2 s: whole periods of 1 Hz and 3 Hz
    x = 2.0 * np.sin(2 * np.pi * t) + 0.5 * np.cos(2 * np.pi * 3 * t)
    d = E.band_limited_derivatives(x, T, 10.0)
    w1, w3 = 2 * np.pi, 6 * np.pi
    np.testing.assert_allclose(d[:, 1], 2 * w1 * np.cos(w1 * t) - 0.5 * w3 * np.sin(w3 * t), atol=1e-9)
    np.testing.assert_allclose(d[:, 3], -2 * w1**3 * np.cos(w1 * t) + 0.5 * w3**3 * np.sin(w3 * t), atol=1e-6)


@pytest.mark.parametrize("law", ["boundary_layer", "pi"])
@pytest.mark.parametrize("preset", ["configs/sim.yaml", "configs/sim_integral.yaml"])
def test_presets_keep_a_6db_gain_margin(law, preset):
    """Both laws were tuned under the same rule: with the loop gain doubled the loop still tracks."""
    cfg = E.sine_config(C.replace(C.load(preset), **{"controller.law": law}), E.MULTISINE_HZ)
    t0, t1 = E.steady_window(cfg)
    nominal = tuning._e_rms(cfg, t1, t0)
    doubled = tuning._e_rms(C.replace(cfg, **tuning.gain_scaled(cfg, tuning.GAIN_MARGIN)), t1, t0)
    assert math.isfinite(nominal) and doubled <= tuning.MARGIN_E_RMS_FACTOR * nominal


@pytest.mark.parametrize("preset", ["configs/sim.yaml", "configs/sim_integral.yaml"])
def test_presets_command_is_quiet_and_never_slew_limited(preset):
    """The tuning rule's effort condition: at most U_HF_MAX_V rms above 1 kHz, no slew limiting."""
    cfg = E.sine_config(C.load(preset), E.MULTISINE_HZ)
    t0, t1 = E.steady_window(cfg)
    r = tuning.Simulation(cfg).run(t1)
    u = r.u_v[r.window(t0)]
    assert tuning.command_noise_v(u, cfg.period_s) <= tuning.U_HF_MAX_V * 1.0001
    assert np.max(np.abs(np.diff(u))) < cfg.safety.slew_v_per_s * cfg.period_s


def test_command_noise_of_a_pure_tone():
    """command_noise_v against the analytic rms of a sine above and below the cut."""
    T = 5e-5
    t = np.arange(40000) * T
    u = 0.01 + 0.003 * np.sin(2 * np.pi * 2000 * t) + 0.02 * np.sin(2 * np.pi * 100 * t)
    assert tuning.command_noise_v(u, T) == pytest.approx(0.003 / np.sqrt(2), rel=1e-6)


def test_integral_preset_removes_the_offset_and_grows_with_frequency():
    res = E.table1(C.load("configs/sim_integral.yaml"))
    assert res["grows_with_frequency"] is True
    assert all(abs(r["e_mean_nm"]) < 1.0 for r in res["rows"])
    assert res["rows"][0]["e_rms_nm"] <= 14.7
