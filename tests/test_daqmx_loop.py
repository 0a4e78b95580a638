"""The real NI-DAQmx code path of the daemon, through the unmodified nidaqmx package and the fake driver.

`piezo-rt run` on a config with ``daq.backend: daqmx`` drives the same compiled
loop as the simulator, through DAQmxWaitForNextSampleClock / ReadAnalogScalarF64 /
WriteAnalogScalarF64 called from numba; the fake driver's AI answers from the
simulated stage (piezo_rt.plant.stage.stage_callback).
"""

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml


from piezo_rt.fakedaq.build import read_ao_log


def _cfg(tmp_path, backend, **over):
    data = yaml.safe_load(open("configs/sim.yaml"))
    data["daq"].update(backend=backend, clock="virtual", wait_mode="wait_for_interrupt")
    data["daemon"].update(socket_path=f"{tmp_path}/c.sock", lock_dir=str(tmp_path),
                          telemetry_dir=str(tmp_path / "tlm"))
    for k, v in over.items():
        sec, key = k.split(".", 1)
        data[sec][key] = v
    p = tmp_path / f"{backend}.yaml"
    p.write_text(yaml.safe_dump(data))
    return str(p)


def _run(cfg_path, env=None, duration="2"):
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "run", cfg_path, "--duration", duration, "--json"],
                       capture_output=True, text=True, env=env, timeout=300)
    summary = json.loads(r.stdout) if r.stdout.strip().startswith("{") else None
    return r, summary


def test_daqmx_backend_tracks_like_the_simulator(tmp_path, fake_daqmx_env):
    r_sim, s_sim = _run(_cfg(tmp_path, "sim"))
    r_daq, s_daq = _run(_cfg(tmp_path, "daqmx"), env=fake_daqmx_env())
    assert r_sim.returncode == 0, r_sim.stderr[-2000:]
    assert r_daq.returncode == 0, r_daq.stderr[-2000:]
    assert "fake driver" in r_daq.stderr
    assert s_daq["backend"] == "daqmx" and s_daq["final_output_v"] == 0.0 and s_daq["trip"] is None
    assert s_daq["samples"] == s_sim["samples"]
    assert s_daq["e_rms_nm"] == pytest.approx(s_sim["e_rms_nm"], rel=0.05)


@pytest.mark.parametrize("fault, code", [("read_error@20000", -200279), ("write_error@20000", -209801),
                                         ("late_error@20000", -209802), ("remove@20000", -200045),
                                         ("timeout@20000", -200474)])
def test_driver_faults_trip_with_the_daqmx_code_and_end_at_0v(tmp_path, fake_daqmx_env, fault, code):
    log = tmp_path / "ao.bin"
    env = fake_daqmx_env(FAKE_DAQMX_FAULTS=fault, FAKE_DAQMX_AO_LOG=str(log))
    r, s = _run(_cfg(tmp_path, "daqmx", **{"daq.convert_late_errors_to_warnings": False}), env=env)
    assert r.returncode == 3, r.stderr[-2000:]
    assert str(code) in s["trip"], s["trip"]
    ao = read_ao_log(log)
    if fault.startswith("remove"):
        # a removed device takes no write at all: the daemon says so (and systemd's ExecStopPost retries)
        assert s["zero_error"] and s["final_output_v"] != 0.0
        return
    assert s["final_output_v"] == 0.0 and s["zero_error"] is None
    assert len(ao) > 20000 and ao[-1] == 0.0


def test_late_warning_is_counted_not_tripped(tmp_path, fake_daqmx_env):
    env = fake_daqmx_env(FAKE_DAQMX_FAULTS="late_warning@10000")
    r, s = _run(_cfg(tmp_path, "daqmx"), env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert s["warnings"] >= 1 and s["late"] >= 1 and s["trip"] is None


def test_zero_program_after_sigkill_writes_0v(tmp_path, fake_daqmx_env):
    """ExecStopPost: after the daemon is SIGKILLed, piezo-rt-zero puts 0 V on the AO through the driver."""
    log = tmp_path / "ao.bin"
    env = fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_CLOCK="realtime")
    cfg = _cfg(tmp_path, "daqmx", **{"daq.clock": "realtime", "controller.law": "pi",
                                      "safety.max_late_in_row": 10**9, "safety.max_late_per_s": 10**9})
    p = subprocess.Popen([sys.executable, "-m", "piezo_rt.cli", "run", cfg], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:
            if "ready:" in line:
                break
        for _ in range(2000):  # until the loop has written non-zero commands
            ao = read_ao_log(log) if log.exists() else np.zeros(0)
            if len(ao) > 100 and np.any(ao != 0.0):
                break
            subprocess.run(["sleep", "0.01"])
        p.kill()
        p.wait(30)
        before = read_ao_log(log)
        z = subprocess.run([sys.executable, "-m", "piezo_rt.daemon.zero", cfg], env=env, capture_output=True, text=True,
                           timeout=120)
        assert z.returncode == 0, z.stderr
        after = read_ao_log(log)
        assert len(after) > len(before) and after[-1] == 0.0
    finally:
        if p.poll() is None:
            p.kill()


def test_the_fake_drivers_own_plant_answers_instead_of_the_config(tmp_path, fake_daqmx_env):
    """FAKE_DAQMX_PLANT: the driver's stage, not the config's stage: (which is then only the prior)."""
    cfg = _cfg(tmp_path, "daqmx", **{"controller.law": "pi"})
    mean_ao = {}
    for gain in (10000, 5000):
        log = tmp_path / f"ao{gain}.bin"
        own = f"resonance_hz=0,lag_hz=2000,gain_nm_per_v={gain},hyst=0,amp_hz=1e5,seed=3"
        r, s = _run(cfg, env=fake_daqmx_env(FAKE_DAQMX_PLANT=own, FAKE_DAQMX_AO_LOG=str(log)))
        assert r.returncode == 0, r.stderr[-2000:]
        assert "FAKE_DAQMX_PLANT" in r.stderr and s["trip"] is None
        ao = read_ao_log(log)
        mean_ao[gain] = np.mean(ao[len(ao) // 2:len(ao) - 2000])
    # the same config: holding the sine's 312.5 nm mean takes twice the command on a stage of half the gain
    assert mean_ao[5000] / mean_ao[10000] == pytest.approx(2.0, rel=0.03)


def test_a_bad_fake_plant_is_a_driver_error_not_a_traceback(tmp_path, fake_daqmx_env):
    r, s = _run(_cfg(tmp_path, "daqmx"), env=fake_daqmx_env(FAKE_DAQMX_PLANT="zeta=0"))
    assert r.returncode == 3, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "FAKE_DAQMX_PLANT" in r.stderr
