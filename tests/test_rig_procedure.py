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


def test_figures_are_written_per_stage_and_tabulated(tmp_path, monkeypatch):
    """The report (no run: a procedure's result made up): report.json in the work dir and DIR/<stage>.json,
    and ``--table``'s markdown rows from them, a converged tune and a Table 1 row each."""
    res = {"identify": {"resonance_hz": 420.1, "damping_ratio": 0.03, "dc_gain_nm_per_v": 6983.0, "trip": None},
           "tune": {"structure": "tracking_smc + notch", "gain_margin_db": 6.3, "phase_margin_deg": 41.6,
                    "crossover_hz": 697.0, "closed_loop_bandwidth_hz": 1153.0, "wall_s": 290.8, "cpu_s": 126.7,
                    "parent_cpu_s": 23.0, "idle_estimate_s": 74.9, "converged": True, "ended_by": ["stall"],
                    "stopped_by": None, "load_average": [7.0, 5.9, 4.3],
                    "evaluations": [{"complete": 106, "partial": 2, "diverged": 1, "member_runs": 1280,
                                     "verifications": 2, "nelder_mead": [{"ended_by": "stall", "calls": 76}]}]},
           "verify": {"exit": 0, "gain_margin_db": 8.1, "phase_margin_deg": 55.0, "peak_sensitivity_db": 4.2,
                      "predicted_gain_margin_db": 6.3, "predicted_phase_margin_deg": 41.6},
           "runs": [(312.5, 10.0, {"e_rms_nm": 0.8, "e_percent": 0.36, "slew_limited_fraction": 0.01,
                                   "u_hf_rms_v": 0.002, "limit_cycle": False, "trip": None, "final_output_v": 0.0})]}
    out = tmp_path / "all"
    monkeypatch.setenv("PIEZO_RT_RIG_REPORT", str(out))
    work = tmp_path / "w"
    work.mkdir()
    _report(work, "bouc-wen", BOUC_WEN, res)
    fig = json.loads((out / "bouc-wen.json").read_text())
    assert fig["tune"]["idle_estimate_s"] == 74.9 and fig["tune"]["evaluations"]["partial"] == 2
    assert fig["table1"][0]["slew_limited_percent"] == pytest.approx(1.0)
    from rig_procedure import table
    text = table(out).splitlines()
    row = next(r for r in text if r.startswith("| bouc-wen | 420 Hz"))
    assert "| 1153 Hz |" in row and "| 106 / 2 / 1; 1280; 2 |" in row and "| True |" in row
    assert "| 75 s |" in row and "8.1 dB / 55° / 4.2 dB (6.3 / 42°), 0" in row
    assert any(r.startswith("| bouc-wen | 312.5 | 10 | 0.80 | 0.36 | 4.11 | 1.00 | 2.00 | no | none |") for r in text)
