"""The CLI's JSON contracts (the keys the issues name), exit codes and help."""

import json
import subprocess
import sys

import pytest

STAGE_KEYS = {"hysteresis_percent", "hysteresis_full_stroke_percent", "noise_nm_rms", "stroke_um",
              "resonance_hz", "damping_ratio", "sample_rate_hz"}


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "piezo_rt.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_design_json():
    r = _cli("design", "configs/paper.yaml", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["time_unit_s"] == 1e-3
    assert d["observer"]["L"] == pytest.approx([23.770, 258.742, 1556.234, 4482.540], rel=1e-4)
    assert d["observer"]["L"] == pytest.approx(d["observer"]["L_closed_form"], rel=1e-9)
    assert len(d["observer"]["poles_hz"]) == 4 and len(d["surface"]["poles_hz"]) == 3
    # (s+4)^3 in 1/ms: three poles at 4000 rad/s
    assert d["surface"]["poles_hz"] == pytest.approx([4000 / (2 * 3.141592653589793)] * 3, rel=1e-4)


@pytest.mark.parametrize("name, keys", [
    ("table1", {"rows", "stage", "window_s"}),
    ("table2", {"smc", "pi", "smc_e_rms_nm", "pi_e_rms_nm", "ratio", "stage"}),
    ("derivatives", {"rows", "stage", "observer_time_unit_s"}),
])
def test_experiment_json(name, keys):
    r = _cli("experiment", name, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert keys <= set(d)
    assert STAGE_KEYS <= set(d["stage"])
    if name == "table1":
        assert [row["f_hz"] for row in d["rows"]] == [1.0, 10.0, 50.0, 100.0]
        for row in d["rows"]:
            assert {"f_hz", "e_rms_nm", "e_percent", "paper_e_rms_nm"} <= set(row)
            assert row["e_percent"] == pytest.approx(100 * row["e_rms_nm"] / 625, abs=1e-3)
    if name == "derivatives":
        assert [row["order"] for row in d["rows"]] == [0, 1, 2, 3]
        for row in d["rows"]:
            assert {"order", "ltr_rms", "lpf_rms"} <= set(row)


def test_help_names_the_exit_codes():
    r = _cli("--help")
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    assert "0 ok, 1 internal error" in text and "2 bad config or usage, 3 DAQ or driver error, 4 safety trip" in text


def test_usage_errors_exit_2_without_traceback(tmp_path):
    r = _cli("status", "--socket", str(tmp_path / "none.sock"))
    assert r.returncode == 2 and "no piezo-rt daemon listening" in r.stderr and "Traceback" not in r.stderr
    r = _cli("experiment", "table1", "--config", str(tmp_path / "missing.yaml"))
    assert r.returncode == 2 and "cannot read config" in r.stderr and "Traceback" not in r.stderr


def test_check_hardware_without_driver_exits_3(tmp_path):
    import os
    env = {k: v for k, v in os.environ.items() if k != "LD_LIBRARY_PATH"}
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "check", "configs/sim.yaml", "--hardware"],
                       capture_output=True, text=True, env=env, timeout=120)
    if r.returncode == 0:
        pytest.skip("an NI-DAQmx driver is installed on this machine")
    assert r.returncode == 3 and "no NI-DAQmx driver on this machine" in r.stdout
