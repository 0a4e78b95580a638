"""The rig procedure end to end on stages that are not in the repository (tests/rig_procedure.py): ``piezo-rt
identify`` (open loop, the whole safety chain) -> ``tune --stage MODEL.yaml`` -> ``verify`` (the margins measured
in closed loop) -> ``run`` per reference.

Through the NI-DAQmx backend the stage is the fake driver's own plant (``FAKE_DAQMX_PLANT``, a class the project
does not model: asymmetric hysteresis, gain droop, a second mode, extra delay, a cubic sensor, one-lag creep);
the config's ``stage:`` stays the preset's, a prior. Issue 14's acceptance: a first-order stage, four corners of
the space of unseen stages, and the soft Bouc-Wen stage on the simulator (the stages: ``rig_procedure.STAGES``).

Each test writes its stage's figures to ``report.json`` in its tmp dir and, with ``PIEZO_RT_RIG_REPORT=DIR``, to
``DIR/<stage>.json`` (under xdist nothing is printed): ``python tests/rig_procedure.py --table DIR`` tabulates them.
"""

import json

import pytest

from rig_procedure import (BOUC_WEN, CORNERS, FIRST_ORDER, PAPER_E_PERCENT, TABLE1_SMALL, print_report, procedure,
                           write_report)


def _check_runs(runs, margin=1.0):
    for amplitude_nm, f_hz, s in runs:
        where = (amplitude_nm, f_hz, {k: s.get(k) for k in ("trip", "e_rms_nm", "e_percent", "limit_cycle",
                                                            "slew_limited_fraction", "u_hf_rms_v")})
        assert s["trip"] is None and s["limit_cycle"] is not True, where
        assert s["final_output_v"] == 0.0, where
        assert s["e_percent"] <= margin * PAPER_E_PERCENT[f_hz], where


def _report(tmp_path, name, plant, res):
    """The stage's figures: printed (with -s) and written (tmp dir, $PIEZO_RT_RIG_REPORT); the file holds them."""
    print_report(plant, res)
    fig = write_report(name, plant, res, tmp_path)
    back = json.loads((tmp_path / "report.json").read_text())
    assert back["stage"] == name and len(back["table1"]) == len(res["runs"])
    assert back["tune"]["converged"] == res["tune"]["converged"]
    return fig


@pytest.mark.slow
def test_first_order_stage_identified_without_a_mode_tuned_and_tracked(tmp_path, fake_daqmx_env):
    res = procedure(tmp_path, FIRST_ORDER, fake_daqmx_env(), references=[(312.5, 1.0)])
    _report(tmp_path, "first-order", FIRST_ORDER, res)
    assert res["identify"]["trip"] is None
    assert res["verify"]["exit"] == 0, res["verify"]
    _check_runs(res["runs"])


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CORNERS))
def test_corner_of_the_unseen_space(tmp_path, fake_daqmx_env, name):
    res = procedure(tmp_path, CORNERS[name], fake_daqmx_env(), references=TABLE1_SMALL, run_s=2.5)
    _report(tmp_path, name, CORNERS[name], res)
    ver = res["verify"]
    assert ver["exit"] == 0 and ver["gain_margin_db"] >= 6.0 and ver["phase_margin_deg"] >= 40.0, ver
    _check_runs(res["runs"])


@pytest.mark.slow
def test_soft_bouc_wen_stage_on_the_simulator(tmp_path, fake_daqmx_env):
    res = procedure(tmp_path, BOUC_WEN, fake_daqmx_env(), references=TABLE1_SMALL)
    _report(tmp_path, "bouc-wen", BOUC_WEN, res)
    assert res["verify"]["exit"] == 0, res["verify"]
    _check_runs(res["runs"])
