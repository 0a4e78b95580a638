"""The rig procedure end to end on stages that are not in the repository (tests/rig_procedure.py): ``piezo-rt
identify`` (open loop, the whole safety chain) -> ``tune --stage MODEL.yaml`` -> ``verify`` (the margins measured
in closed loop) -> ``run`` per reference.

Through the NI-DAQmx backend the stage is the fake driver's own plant (``FAKE_DAQMX_PLANT``, a class the project
does not model: asymmetric hysteresis, gain droop, a second mode, extra delay, a cubic sensor, one-lag creep);
the config's ``stage:`` stays the preset's, a prior. Issue 14's acceptance: a first-order stage, four corners of
the space of unseen stages, and the soft Bouc-Wen stage on the simulator.
"""

import pytest

from rig_procedure import PAPER_E_PERCENT, print_report, procedure

#: a plain first-order 2 kHz stage: no resonance at all
FIRST_ORDER = "resonance_hz=0,lag_hz=2000,hyst=0.12,creep_gain=0.01,creep_tau_s=0.3,seed=11"

#: corners of issue 14's space: asymmetry +-60 %, droop to 5 % at 10 V, a second mode at 1.5-4x with 3-5 %,
#: 0-2 samples of extra delay, a cubic sensor to 0.3 % of full scale, creep of one 0.2-0.5 s lag,
#: resonance 500-1500 Hz, damping 0.015-0.1, gain x0.8-x1.3
CORNERS = {
    "soft-light-slow": "resonance_hz=500,zeta=0.015,gain_nm_per_v=8000,asym=0.6,droop=0.05,mode2_ratio=4,"
                       "mode2_gain=0.05,delay_samples=2,sensor_cubic=0.003,creep_gain=0.02,creep_tau_s=0.5,seed=21",
    "stiff-damped-fast": "resonance_hz=1500,zeta=0.1,gain_nm_per_v=13000,asym=-0.6,droop=0.0,mode2_ratio=1.5,"
                         "mode2_gain=0.03,delay_samples=0,sensor_cubic=0.0,creep_gain=0.01,creep_tau_s=0.2,seed=22",
    "soft-damped-delayed": "resonance_hz=500,zeta=0.1,gain_nm_per_v=13000,asym=-0.6,droop=0.05,mode2_ratio=1.5,"
                           "mode2_gain=0.05,delay_samples=2,sensor_cubic=0.003,creep_gain=0.02,creep_tau_s=0.2,"
                           "seed=23",
    "stiff-light": "resonance_hz=1500,zeta=0.015,gain_nm_per_v=8000,asym=0.6,droop=0.05,mode2_ratio=4,"
                   "mode2_gain=0.03,delay_samples=1,sensor_cubic=0.003,creep_gain=0.02,creep_tau_s=0.5,seed=24",
}

#: the soft Bouc-Wen stage of issue 14, in the simulator's class (sim backend: stage: is the plant)
BOUC_WEN = {"stage.mechanics.resonance_hz": 420.0, "stage.mechanics.damping_ratio": 0.03,
            "stage.piezo.nm_per_v": 700.0, "stage.amplifier.bandwidth_hz": 2000.0,
            "stage.sensor.bandwidth_hz": 3000.0, "stage.piezo.hysteresis.model": "bouc_wen"}

TABLE1_SMALL = [(a, f) for a in (312.5, 5000.0) for f in (1.0, 10.0, 50.0, 100.0)]


def _check_runs(runs, margin=1.0):
    for amplitude_nm, f_hz, s in runs:
        where = (amplitude_nm, f_hz, {k: s.get(k) for k in ("trip", "e_rms_nm", "e_percent", "limit_cycle",
                                                            "slew_limited_fraction", "u_hf_rms_v")})
        assert s["trip"] is None and s["limit_cycle"] is not True, where
        assert s["final_output_v"] == 0.0, where
        assert s["e_percent"] <= margin * PAPER_E_PERCENT[f_hz], where


@pytest.mark.slow
def test_first_order_stage_identified_without_a_mode_tuned_and_tracked(tmp_path, fake_daqmx_env):
    res = procedure(tmp_path, FIRST_ORDER, fake_daqmx_env(), references=[(312.5, 1.0)])
    assert res["identify"]["trip"] is None
    assert res["verify"]["exit"] == 0, res["verify"]
    _check_runs(res["runs"])


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CORNERS))
def test_corner_of_the_unseen_space(tmp_path, fake_daqmx_env, name):
    res = procedure(tmp_path, CORNERS[name], fake_daqmx_env(), references=TABLE1_SMALL, run_s=2.5)
    print_report(CORNERS[name], res)       # the figures, with -s
    ver = res["verify"]
    assert ver["exit"] == 0 and ver["gain_margin_db"] >= 6.0 and ver["phase_margin_deg"] >= 40.0, ver
    _check_runs(res["runs"])


@pytest.mark.slow
def test_soft_bouc_wen_stage_on_the_simulator(tmp_path, fake_daqmx_env):
    res = procedure(tmp_path, BOUC_WEN, fake_daqmx_env(), references=TABLE1_SMALL)
    print_report(BOUC_WEN, res)            # the figures, with -s
    assert res["verify"]["exit"] == 0, res["verify"]
    _check_runs(res["runs"])
