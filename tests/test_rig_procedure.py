"""The rig procedure end to end on a stage that is not in the repository, through the NI-DAQmx backend on the
fake driver (tests/rig_procedure.py): ``piezo-rt identify`` (open loop, the whole safety chain) -> ``piezo-rt
tune --stage MODEL.yaml`` (on the identified model; the truth stays in the config for the fake driver to
simulate) -> ``piezo-rt run``: no trip, no limit cycle, Table 1's e_percent at or below the paper's at 312.5 nm,
5 um and 40 um, 0 V at the end.
"""

import pytest
import yaml

from rig_procedure import PAPER_E_PERCENT, procedure

#: not a preset's stage: stiffer, better damped, more gain, Bouc-Wen hysteresis, other amplifier and sensor
STAGE = {"stage.mechanics.resonance_hz": 900.0, "stage.mechanics.damping_ratio": 0.15, "stage.piezo.nm_per_v": 1200.0,
         "stage.amplifier.bandwidth_hz": 2500.0, "stage.sensor.bandwidth_hz": 6000.0,
         "stage.piezo.hysteresis.model": "bouc_wen"}


@pytest.mark.slow
def test_identify_tune_track_on_an_unseen_stage_through_daqmx(tmp_path, fake_daqmx_env):
    ident, rep, runs = procedure(tmp_path, STAGE, fake_daqmx_env(), quick=True,
                                 references=[(312.5, 100.0), (5000.0, 10.0), (40000.0, 1.0)])
    assert ident["backend"] == "daqmx" and ident["trip"] is None
    assert ident["resonance_hz"] == pytest.approx(900.0, rel=0.05)
    assert ident["dc_gain_nm_per_v"] == pytest.approx(10 * 1200.0, rel=0.10)     # E-503 gain 10 x piezo nm/V

    assert rep["gain_margin_db"] >= 6.0 and rep["phase_margin_deg"] >= 40.0, rep
    assert all(r["trip"] is None and not r["limit_cycle"] for r in rep["family"] + rep["verification"])
    tuned = yaml.safe_load((tmp_path / "tuned.yaml").read_text())
    assert tuned["stage"]["mechanics"]["resonance_hz"] == 900.0            # the truth, for the fake driver
    assert tuned["filters"]["notch_hz"][0] == pytest.approx(ident["resonance_hz"])

    for amplitude_nm, f_hz, s in runs:
        where = (amplitude_nm, f_hz, {k: s.get(k) for k in ("trip", "e_rms_nm", "e_percent", "limit_cycle",
                                                            "slew_limited_fraction", "u_hf_rms_v")})
        assert s["backend"] == "daqmx" and s["trip"] is None and s["limit_cycle"] is False, where
        assert s["final_output_v"] == 0.0, where
        # the run's e_rms over the reference's span (2 A: the last metrics window holds a whole period)
        assert s["reference_span_nm"] == pytest.approx(2 * amplitude_nm, rel=1e-3), where
        assert s["e_percent"] == pytest.approx(100 * s["e_rms_nm"] / s["reference_span_nm"]), where
        assert s["e_percent"] <= PAPER_E_PERCENT[f_hz], where
