"""The NI-DAQmx backend against the fake driver (unmodified nidaqmx 1.7.0 on top)."""

from __future__ import annotations

import ctypes
import json
import math
import os
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest
from numba import cfunc, njit, types


from piezo_rt.runtime import daqmx
from piezo_rt.errors import DaqmxError
from piezo_rt.runtime.daqmx import DaqmxBackend, describe_status
from piezo_rt.runtime.layout import BACKEND_DAQMX, IO_LATE, IO_STATUS
from piezo_rt.fakedaq.build import ao_history, read_ao_log


def make_cfg(**kw):
    base = dict(
        device="Dev1", product_type="PCIe-6346", ai_channel="Dev1/ai0", ai_terminal="DIFF",
        ai_min_v=-10.0, ai_max_v=10.0, ao_channel="Dev1/ao0", ao_min_v=-2.0, ao_max_v=10.0,
        sample_rate_hz=20000.0, convert_late_errors_to_warnings=False, wait_mode="poll",
        warmup_iterations=0, timeout_s=1.0)
    base.update(kw)
    return SimpleNamespace(**base)


def open_io(be):
    """Open the backend; returns its compiled I/O functions and state, ``(wait, read, write, bi, bf)``."""
    kind, bi, bf = be.open()
    assert kind == BACKEND_DAQMX
    return daqmx.daqmx_wait, daqmx.daqmx_read, daqmx.daqmx_write, bi, bf


@njit(cache=True, nogil=True)
def ping_loop(wait, read, write, bi, bf, n):
    """n times wait, read, write the value read back; stops at the first error.

    Returns ``[iterations, late, warnings, errors, first_bad_status, where]`` (where: 1 wait, 2 read, 3 write).
    """
    out = np.zeros(6, dtype=np.int64)
    for i in range(n):
        st = wait(bi, bf)
        out[1] += bi[IO_LATE]
        where = 1
        if st == 0:
            v = read(bi, bf)
            st = bi[IO_STATUS]
            where = 2
            if st >= 0:
                st2 = write(bi, bf, v)
                if st2 != 0:
                    st = st2
                    where = 3
        out[0] = i + 1
        if st != 0:
            if out[4] == 0:
                out[4] = st
                out[5] = where
            if st > 0:
                out[2] += 1
            else:
                out[3] += 1
                break
    return out


@njit(nogil=True)
def sequence_loop(wait, read, write, bi, bf, u):
    """Write u[k] in cycle k; return the values read and the statuses."""
    n = u.shape[0]
    y = np.empty(n)
    st = np.zeros((n, 4), dtype=np.int64)
    for k in range(n):
        st[k, 0] = wait(bi, bf)
        st[k, 3] = bi[IO_LATE]
        y[k] = read(bi, bf)
        st[k, 1] = bi[IO_STATUS]
        st[k, 2] = write(bi, bf, u[k])
    return y, st


lowpass_sig = types.float64(types.CPointer(types.float64), types.CPointer(types.float64),
                            types.float64)


@cfunc(lowpass_sig, nopython=True)
def lowpass_plant(p, s, ao_v):
    s[0] += p[0] * (ao_v - s[0])
    return s[0]


# ------------------------------------------------------------------ driver visible
def test_unmodified_nidaqmx_sees_fake_driver(fake_daqmx):
    import nidaqmx.system

    v = nidaqmx.system.System.local().driver_version
    assert (v.major_version, v.minor_version, v.update_version) == (25, 5, 0)
    assert daqmx.driver_version() == "25.5.0"
    assert list(nidaqmx.system.System.local().devices.device_names) == ["Dev1"]


def test_subprocess_sees_fake_driver(fake_daqmx_env):
    code = "import nidaqmx.system as s; print(s.System.local().driver_version.major_version)"
    r = subprocess.run([sys.executable, "-c", code], env=fake_daqmx_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "25"


# ------------------------------------------------------------------ loop through numba
def test_open_sequence_round_trip_one_sample_delay(fake_daqmx):
    be = DaqmxBackend(make_cfg())
    wait, read, write, bi, bf = open_io(be)
    try:
        u = np.arange(1, 21, dtype=np.float64) * 0.25
        y, st = sequence_loop(wait, read, write, bi, bf, u)
    finally:
        be.close()
    assert not st.any()
    # loopback: the value written in cycle k is read in cycle k+1; cycle 0 reads the 0 V of open()
    assert y[0] == 0.0
    np.testing.assert_array_equal(y[1:], u[:-1])
    hist = ao_history(fake_daqmx)
    assert hist[0] == 0.0  # open() writes 0 V first
    np.testing.assert_array_equal(hist[1:], u)


def test_ping_loop_counts_and_history(fake_daqmx):
    be = DaqmxBackend(make_cfg())
    wait, read, write, bi, bf = open_io(be)
    try:
        out = ping_loop(wait, read, write, bi, bf, 1000)
    finally:
        be.close()
    assert out.tolist() == [1000, 0, 0, 0, 0, 0]
    assert fake_daqmx.FakeDAQmx_AOCount() == 1001
    assert fake_daqmx.FakeDAQmx_LastAO() == 0.0


@pytest.mark.parametrize("plant", ["numba_cfunc", "c_default"])
def test_plant_timing(fake_daqmx, plant):
    a = 0.3
    p = np.array([a])
    s = np.array([0.0])
    addr = (lowpass_plant.address if plant == "numba_cfunc"
            else ctypes.cast(fake_daqmx.FakeDAQmx_LowPassPlant, ctypes.c_void_p).value)
    fake_daqmx.FakeDAQmx_SetPlant(addr, p.ctypes.data, s.ctypes.data)
    be = DaqmxBackend(make_cfg())
    wait, read, write, bi, bf = open_io(be)
    try:
        u = np.linspace(1.0, 5.0, 30)
        y, st = sequence_loop(wait, read, write, bi, bf, u)
    finally:
        be.close()
        fake_daqmx.FakeDAQmx_SetPlant(None, None, None)
    assert not st.any()
    # edge k: plant advanced with the AO held during the last period, i.e. the value
    # written in cycle k-2 (u[-1] = 0 V from open(), before that the DAC's 0 V)
    held = np.concatenate([[0.0, 0.0], u[:-2]])
    ref, x = [], 0.0
    for k in range(len(u)):
        x += a * (held[k] - x)
        ref.append(x)
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-15)
    assert s[0] == pytest.approx(ref[-1])


def test_realtime_properties_are_set(fake_daqmx):
    be = DaqmxBackend(make_cfg(convert_late_errors_to_warnings=True, warmup_iterations=7,
                               wait_mode="wait_for_interrupt"))
    _, _, _, bi, _ = open_io(be)
    try:
        h = ctypes.c_void_p(int(bi[daqmx.BI_AI_TASK]))
        b, i, m = ctypes.c_uint32(), ctypes.c_uint32(), ctypes.c_int32()
        assert fake_daqmx.DAQmxGetRealTimeConvLateErrorsToWarnings(h, ctypes.byref(b)) == 0
        assert fake_daqmx.DAQmxGetRealTimeNumOfWarmupIters(h, ctypes.byref(i)) == 0
        assert fake_daqmx.DAQmxGetRealTimeWaitForNextSampClkWaitMode(h, ctypes.byref(m)) == 0
        assert (b.value, i.value, m.value) == (1, 7, 12523)
        assert be.realtime_properties["report_missed_samp"] is True
    finally:
        be.close()
        be.close()  # idempotent


def test_wait_modes_are_the_configs_choices():
    """Every daq.wait_mode the config accepts has its DAQmx value, and nothing else is kept."""
    import dataclasses
    from piezo_rt.config import DaqConfig
    choices = {f.name: f for f in dataclasses.fields(DaqConfig)}["wait_mode"].metadata["choices"]
    assert set(daqmx.WAIT_MODES) == set(choices)
    from nidaqmx.constants import WaitMode
    assert daqmx.WAIT_MODES == {"wait_for_interrupt": WaitMode.WAIT_FOR_INTERRUPT.value, "poll": WaitMode.POLL.value}


def test_open_error_carries_code_and_message(fake_daqmx):
    be = DaqmxBackend(make_cfg(ai_channel="Dev1/ai9"))
    with pytest.raises(DaqmxError) as ei:
        be.open()
    assert ei.value.code == -200170
    assert "does not exist" in str(ei.value) and "Dev1/ai9" in str(ei.value)


# ------------------------------------------------------------------ faults
FAULTS = [
    # spec, expected first bad status, where (1 wait, 2 read, 3 write), stops, isLate
    ("late_warning@3", 209802, 1, False, 1),
    ("late_error@3", -209802, 1, True, 1),
    ("missed3@3", -209803, 1, True, 1),
    ("read_error@3", -200279, 2, True, 0),
    ("write_error@3", -209801, 3, True, 0),
    ("remove@3", -200045, 1, True, 0),
    ("timeout@3", -200474, 1, True, 0),
    ("read_error@3:-209800", -209800, 2, True, 0),
]


@pytest.mark.parametrize("spec,code,where,stops,late", FAULTS)
def test_fault_surfaces_with_code(fake_daqmx, monkeypatch, spec, code, where, stops, late):
    monkeypatch.setenv("FAKE_DAQMX_FAULTS", spec)
    be = DaqmxBackend(make_cfg())
    wait, read, write, bi, bf = open_io(be)
    try:
        out = ping_loop(wait, read, write, bi, bf, 10)
        assert out[4] == code and out[5] == where
        assert out[0] == (4 if stops else 10)  # cycle index 3 is the 4th iteration
        assert out[1] == late
        assert (out[3] == 1) == stops and (out[2] == 1) == (not stops)
        if spec.startswith("remove"):  # every later call fails too
            assert wait(bi, bf) == code
            assert math.isnan(read(bi, bf)) and bi[IO_STATUS] == code
            assert write(bi, bf, 0.0) == code
        if spec.startswith("read_error"):
            assert fake_daqmx.FakeDAQmx_AOCount() == 1 + 3  # nothing written in cycle 3
    finally:
        be.close()
    text = describe_status(code)
    assert text.startswith(f"DAQmx {'error' if code < 0 else 'warning'} {code}: ")
    assert len(text) > 40


def test_describe_status_texts(fake_daqmx):
    assert describe_status(-209802).startswith(
        "DAQmx error -209802: WaitForNextSampleClock detected one or more missed sample clocks")
    assert describe_status(209802).startswith("DAQmx warning 209802: WaitForNextSampleClock")
    assert "3 or more" in describe_status(-209803)
    assert "removed" in describe_status(-200045)
    assert "timeout" in describe_status(-200474)
    assert describe_status(0) == "DAQmx status 0: ok"
    assert "unknown" in describe_status(-1234567).lower()


def test_nidaqmx_python_layer_raises_with_fake_message(fake_daqmx, monkeypatch):
    """nidaqmx's own error path (GetExtendedErrorInfo) gives the code and a real message."""
    import nidaqmx
    from nidaqmx.constants import AcquisitionType
    from nidaqmx.errors import DaqError
    from nidaqmx.stream_readers import AnalogSingleChannelReader

    monkeypatch.setenv("FAKE_DAQMX_FAULTS", "read_error@0")
    with nidaqmx.Task() as t:
        t.ai_channels.add_ai_voltage_chan("Dev1/ai0")
        t.timing.cfg_samp_clk_timing(1000.0, sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)
        t.start()
        h = ctypes.c_void_p(t._handle.value)
        late = ctypes.c_uint32()
        assert fake_daqmx.DAQmxWaitForNextSampleClock(h, ctypes.c_double(1.0), ctypes.byref(late)) == 0
        with pytest.raises(DaqError) as ei:
            AnalogSingleChannelReader(t.in_stream).read_one_sample()
    assert ei.value.error_code == -200279
    assert "no longer available" in str(ei.value)


def test_close_and_write_zero_on_demand(fake_daqmx):
    be = DaqmxBackend(make_cfg())
    wait, read, write, bi, bf = open_io(be)
    sequence_loop(wait, read, write, bi, bf, np.array([1.0, 2.0, 3.0]))
    be.write_zero_on_demand()
    assert be._ai is None and be._ao is None
    assert fake_daqmx.FakeDAQmx_LastAO() == 0.0
    assert fake_daqmx.FakeDAQmx_DacValue(0) == 0.0
    be.close()


# ------------------------------------------------------------------ device_check
def test_device_check_passes_on_fake(fake_daqmx):
    res = daqmx.device_check(make_cfg())
    assert [r.name for r in res] == ["driver", "device", "product_type", "ai_channel",
                                      "ao_channel", "sample_rate"]
    assert all(r.ok for r in res), res
    assert "25.5.0" in res[0].message


def test_device_check_reports_mismatches(fake_daqmx):
    res = {r.name: r for r in daqmx.device_check(
        make_cfg(product_type="PCIe-6351", ai_channel="Dev1/ai9", sample_rate_hz=1e6))}
    assert not res["product_type"].ok
    assert "PCIe-6346" in res["product_type"].message and "PCIe-6351" in res["product_type"].message
    assert not res["ai_channel"].ok and "Dev1/ai9 not found" in res["ai_channel"].message
    assert res["ao_channel"].ok
    assert not res["sample_rate"].ok and "500000" in res["sample_rate"].message
    res = {r.name: r for r in daqmx.device_check(make_cfg(device="Dev2"))}
    assert not res["device"].ok and "'Dev2' not found" in res["device"].message
    assert "Dev1" in res["device"].message


def _clean_env():
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAKE_DAQMX")}
    env["LD_LIBRARY_PATH"] = ""
    return env


def _real_driver_installed():
    code = "import ctypes.util; print(ctypes.util.find_library('nidaqmx'))"
    r = subprocess.run([sys.executable, "-c", code], env=_clean_env(), capture_output=True,
                       text=True, timeout=60)
    return r.stdout.strip() != "None"


def test_device_check_without_driver():
    if _real_driver_installed():
        pytest.skip("a real NI-DAQmx driver is installed")
    code = textwrap.dedent("""
        import json
        from types import SimpleNamespace
        from piezo_rt.runtime.daqmx import device_check
        cfg = SimpleNamespace(device="Dev1", product_type="PCIe-6346", ai_channel="Dev1/ai0",
                              ao_channel="Dev1/ao0", sample_rate_hz=20000.0)
        print(json.dumps([[r.name, r.ok, r.message] for r in device_check(cfg)]))
    """)
    r = subprocess.run([sys.executable, "-c", code], env=_clean_env(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(res) == 1 and res[0][0] == "driver" and res[0][1] is False
    assert res[0][2].startswith("no NI-DAQmx driver on this machine")


# ------------------------------------------------------------------ piezo-rt-zero
def _zero_cfg_text(backend="daqmx", ramp_down_s=0.05, **daq):
    """A valid config: schema keys only (the ramp is safety.ramp_down_s, in zero.RAMP_STEPS steps)."""
    d = dict(backend=backend, device="Dev1", ao_channel="Dev1/ao0", ao_min_v=-2.0, ao_max_v=10.0, timeout_s=1.0)
    d.update(daq)
    lines = ["# test config", "daq:"] + [f"  {k}: {json.dumps(v)}" for k, v in d.items()]
    lines += ["safety:", f"  ramp_down_s: {ramp_down_s}", "controller:", "  law: pi"]
    return "\n".join(lines) + "\n"


def _write_cfg(tmp_path, backend="daqmx", **kw):
    p = tmp_path / "cfg.yaml"
    p.write_text(_zero_cfg_text(backend, **kw))
    return p


def _run_zero(cfg, env):
    return subprocess.run([sys.executable, "-m", "piezo_rt.daemon.zero", str(cfg)], env=env,
                          capture_output=True, text=True, timeout=120)


def test_zero_ramps_to_zero(tmp_path, fake_daqmx_env):
    from piezo_rt.daemon.zero import RAMP_STEPS
    log = tmp_path / "ao.bin"
    r = _run_zero(_write_cfg(tmp_path),
                  fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_AO_INITIAL="3.0"))
    assert r.returncode == 0, r.stderr
    vals = read_ao_log(log)
    assert len(vals) == RAMP_STEPS == 50 and vals[-1] == 0.0
    assert np.all(np.diff(vals) < 0) and vals[0] == pytest.approx(3.0 * (1 - 1 / RAMP_STEPS))
    assert "ramped Dev1/ao0 from 3.0000 V" in r.stderr and "over 0.050 s" in r.stderr


def test_zero_ramp_time_zero_writes_0v_at_once(tmp_path, fake_daqmx_env):
    log = tmp_path / "ao.bin"
    r = _run_zero(_write_cfg(tmp_path, ramp_down_s=0.0),
                  fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_AO_INITIAL="3.0"))
    assert r.returncode == 0, r.stderr
    assert read_ao_log(log).tolist() == [0.0]


def test_zero_takes_channel_and_range_from_the_validated_daq_section(tmp_path, fake_daqmx_env):
    log = tmp_path / "ao.bin"
    r = _run_zero(_write_cfg(tmp_path, ao_channel="Dev1/ao1", ao_min_v=-10.0),
                  fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_AO_INITIAL="2.0"))
    assert r.returncode == 0, r.stderr
    assert "ramped Dev1/ao1 from 2.0000 V" in r.stderr and read_ao_log(log)[-1] == 0.0


def test_zero_direct_write_without_internal_channel(tmp_path, fake_daqmx_env):
    log = tmp_path / "ao.bin"
    r = _run_zero(_write_cfg(tmp_path), fake_daqmx_env(
        FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_AO_INITIAL="3.0", FAKE_DAQMX_NO_INTERNAL="1"))
    assert r.returncode == 0, r.stderr
    assert read_ao_log(log).tolist() == [0.0]
    assert "wrote 0 V to Dev1/ao0" in r.stderr


def test_zero_after_daemon_killed(tmp_path, fake_daqmx_env):
    """A 'daemon' writes through the HWTSP backend and is SIGKILLed; piezo-rt-zero writes 0 V last."""
    log = tmp_path / "ao.bin"
    env = fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log))
    daemon = textwrap.dedent("""
        import os, signal, numpy as np
        from types import SimpleNamespace
        from piezo_rt.runtime.daqmx import DaqmxBackend, daqmx_read as read, daqmx_wait as wait, daqmx_write as write
        cfg = SimpleNamespace(device="Dev1", product_type="PCIe-6346", ai_channel="Dev1/ai0",
            ai_terminal="RSE", ai_min_v=-10.0, ai_max_v=10.0, ao_channel="Dev1/ao0", ao_min_v=-2.0,
            ao_max_v=10.0, sample_rate_hz=10000.0, convert_late_errors_to_warnings=True,
            wait_mode="poll", warmup_iterations=0, timeout_s=1.0)
        kind, bi, bf = DaqmxBackend(cfg).open()
        for v in (1.0, 4.0, 5.5):
            wait(bi, bf); read(bi, bf); write(bi, bf, v)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    r = subprocess.run([sys.executable, "-c", daemon], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == -9
    assert read_ao_log(log).tolist() == [0.0, 1.0, 4.0, 5.5]
    r = _run_zero(_write_cfg(tmp_path), env)
    assert r.returncode == 0, r.stderr
    vals = read_ao_log(log)
    assert vals[-1] == 0.0 and len(vals) > 4


def test_zero_driver_error_exits_3(tmp_path, fake_daqmx_env):
    r = _run_zero(_write_cfg(tmp_path), fake_daqmx_env(FAKE_DAQMX_FAULTS="remove@-1"))
    assert r.returncode == 3
    assert "DAQmx error -200045" in r.stderr


def test_zero_no_driver_exits_3(tmp_path):
    if _real_driver_installed():
        pytest.skip("a real NI-DAQmx driver is installed")
    r = _run_zero(_write_cfg(tmp_path), _clean_env())
    assert r.returncode == 3
    assert "no NI-DAQmx driver on this machine" in r.stderr


def test_zero_sim_backend_nothing_to_do(tmp_path, fake_daqmx_env):
    log = tmp_path / "ao.bin"
    r = _run_zero(_write_cfg(tmp_path, backend="sim"), fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log)))
    assert r.returncode == 0
    assert "nothing to zero" in r.stderr
    assert not log.exists()


def test_zero_config_error_exits_2(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("daq:\n  backend: nope\n")
    r = _run_zero(p, _clean_env())
    assert r.returncode == 2 and "daq.backend" in r.stderr and "NOT zeroed" in r.stderr


def test_zero_refuses_the_keys_the_schema_does_not_know(tmp_path, fake_daqmx_env):
    """The old daq.zero_ramp_s / zero_ramp_steps are unknown keys: the config is invalid (exit 5 after zeroing)."""
    log = tmp_path / "ao.bin"
    r = _run_zero(_write_cfg(tmp_path, zero_ramp_s=0.1), fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log)))
    assert r.returncode == 5, r.stderr
    assert "daq.zero_ramp_s: unknown key" in r.stderr and read_ao_log(log)[-1] == 0.0


# A config that fails validation, with a daq: section that can still be read: zeroed anyway, exit 5.
RESCUED = {
    "bad_value": lambda t: t.replace("law: pi", "law: pid"),
    "yaml_error_elsewhere": lambda t: t + "reference:\n  freqs_hz: [1, 10\nstage: {\n",
    "duplicate_section": lambda t: t + "controller:\n  law: sgn\n",
    "invalid_utf8_in_a_comment": lambda t: t.replace("# test config", "# test config \udcff"),
    "two_documents": lambda t: t + "---\nsafety: {}\n",
    "huge_integer_elsewhere": lambda t: t + "controller:\n  rho2: " + "7" * 5000 + "\n",
    "merge_conflict": lambda t: t.replace("safety:", "<<<<<<< HEAD\nsafety:") + "=======\n>>>>>>> x\n",
}


@pytest.mark.parametrize("name", sorted(RESCUED))
def test_zero_puts_0v_on_the_ao_of_a_broken_config(tmp_path, fake_daqmx_env, name):
    log = tmp_path / "ao.bin"
    p = tmp_path / "cfg.yaml"
    p.write_bytes(RESCUED[name](_zero_cfg_text()).encode("utf-8", "surrogateescape"))
    r = _run_zero(p, fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_AO_INITIAL="3.0"))
    assert r.returncode == 5, r.stderr
    vals = read_ao_log(log)
    assert vals[-1] == 0.0 and len(vals) == 50 and np.all(np.diff(vals) < 0)   # the default ramp
    errors = [line for line in r.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and errors[0].startswith(f"piezo-rt-zero: ERROR {p}: ")
    assert "zeroing Dev1/ao0 from its daq: section anyway" in errors[0] and "Traceback" not in r.stderr


def test_zero_config_over_1_mib_is_zeroed_from_its_daq_section(tmp_path, fake_daqmx_env):
    """Too large to load (50 MiB), its daq: section read in a bounded pass: zeroed anyway, exit 5."""
    log = tmp_path / "ao.bin"
    p = tmp_path / "cfg.yaml"
    p.write_text(_zero_cfg_text())
    with open(p, "ab") as f:
        f.truncate(50 * 2**20)
    r = _run_zero(p, fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_NO_INTERNAL="1"))
    assert r.returncode == 5, r.stderr
    assert "too large for a config" in r.stderr and "zeroing Dev1/ao0" in r.stderr and "Traceback" not in r.stderr
    assert read_ao_log(log).tolist() == [0.0]


def test_zero_broken_config_naming_two_aos_zeroes_both(tmp_path, fake_daqmx_env):
    log = tmp_path / "ao.bin"
    p = tmp_path / "cfg.yaml"
    p.write_text(_zero_cfg_text() + "daq:\n  backend: daqmx\n  ao_channel: Dev1/ao1\n")
    r = _run_zero(p, fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_NO_INTERNAL="1"))
    assert r.returncode == 5, r.stderr
    assert "zeroing Dev1/ao0, Dev1/ao1" in r.stderr and read_ao_log(log).tolist() == [0.0, 0.0]


def test_zero_broken_range_falls_back_to_10v(tmp_path, fake_daqmx_env):
    log = tmp_path / "ao.bin"
    p = _write_cfg(tmp_path, ao_min_v=5.0)            # invalid: 0 V outside the AO range
    r = _run_zero(p, fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log), FAKE_DAQMX_NO_INTERNAL="1"))
    assert r.returncode == 5, r.stderr
    assert read_ao_log(log).tolist() == [0.0]


NOT_RESCUED = {
    "empty": b"",
    "comments": b"# nothing\n",
    "daq_empty": b"daq: {}\n",
    "sim_backend": b"daq:\n  backend: sim\ncontroller:\n  law: pid\n",
    "no_backend": b"daq:\n  ao_channel: Dev1/ao0\n",
    "daq_unreadable": b"daq:\n  backend: daqmx\n  ao_channel: [Dev1/ao0\n",
    "list": b"- daq\n",
}


@pytest.mark.parametrize("name", sorted(NOT_RESCUED))
def test_zero_broken_config_without_a_daqmx_ao_exits_2_in_one_line(tmp_path, fake_daqmx_env, name):
    log = tmp_path / "ao.bin"
    p = tmp_path / "cfg.yaml"
    p.write_bytes(NOT_RESCUED[name])
    r = _run_zero(p, fake_daqmx_env(FAKE_DAQMX_AO_LOG=str(log)))
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"piezo-rt-zero: ERROR {p}: ")
    assert "the AO was NOT zeroed" in r.stderr and not log.exists()


# ------------------------------------------------------------------ realtime clock (no timing asserts)
@pytest.mark.parametrize("conv", [False, True])
def test_realtime_clock_reports_lateness(fake_daqmx, monkeypatch, conv):
    """Sleeping far past several periods must be reported as late; nothing asserts on durations."""
    import time

    monkeypatch.setenv("FAKE_DAQMX_CLOCK", "realtime")
    be = DaqmxBackend(make_cfg(sample_rate_hz=1000.0, convert_late_errors_to_warnings=conv))
    wait, read, write, bi, bf = open_io(be)
    try:
        wait(bi, bf)
        time.sleep(0.05)  # >= 50 periods
        st = wait(bi, bf)
        # late, and the edges missed counted from the clock: a sleep of 50 ms is at least 49 missed periods
        assert bi[IO_LATE] >= 1 + 49
        assert st == (209802 if conv else -209803)
        v = read(bi, bf)
        assert bi[IO_STATUS] == 0 and v == 0.0
    finally:
        be.close()


def test_realtime_clock_runs_ping_loop(fake_daqmx, monkeypatch):
    monkeypatch.setenv("FAKE_DAQMX_CLOCK", "realtime")
    be = DaqmxBackend(make_cfg(sample_rate_hz=2000.0, convert_late_errors_to_warnings=True))
    wait, read, write, bi, bf = open_io(be)
    try:
        out = ping_loop(wait, read, write, bi, bf, 50)
    finally:
        be.close()
    assert out[0] == 50 and out[3] == 0  # a loaded VM may be late: warnings only
    assert out[4] in (0, 209802)
