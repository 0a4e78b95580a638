"""Tests on the real rig: skipped unless PIEZO_RT_HIL=1 and the configured NI device exists.

    PIEZO_RT_HIL=1 PIEZO_RT_HIL_CONFIG=hil/rig.yaml python -m pytest -m hil hil/
"""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.hil

CONFIG = os.environ.get("PIEZO_RT_HIL_CONFIG", "hil/rig.yaml")


def _device_present():
    if os.environ.get("PIEZO_RT_HIL") != "1" or not os.path.exists(CONFIG):
        return False
    from piezo_rt import config as C
    from piezo_rt.runtime import daqmx
    try:
        return all(r.ok for r in daqmx.device_check(C.load(CONFIG).daq))
    except Exception:  # noqa: BLE001
        return False


if not _device_present():
    pytest.skip("needs PIEZO_RT_HIL=1, PIEZO_RT_HIL_CONFIG and the NI device", allow_module_level=True)


def _run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "piezo_rt.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_hardware_check_passes():
    r = _run("check", CONFIG, "--hardware")
    assert r.returncode == 0, r.stdout + r.stderr


def test_short_run_ends_at_0v_with_few_late_samples():
    r = _run("run", CONFIG, "--duration", "2", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["final_output_v"] == 0.0 and s["trip"] is None
    assert s["late"] <= 0.001 * s["samples"]


def test_zero_program_writes_0v():
    r = subprocess.run([sys.executable, "-m", "piezo_rt.daemon.zero", CONFIG], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
