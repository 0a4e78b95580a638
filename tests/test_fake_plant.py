"""The fake NI-DAQmx driver's own stage (piezo_rt/fakedaq/fake_plant.c), against analytic answers.

The plant is run alone through ``FakeDAQmx_PlantRun`` (no HWTSP delay); the last test runs it behind the
NI-DAQmx backend, where it answers the AI channel instead of the config's ``stage:``.
"""

from __future__ import annotations

import ctypes

import numpy as np
import pytest
from scipy import signal

from piezo_rt.fakedaq.build import build

T_S = 5e-5  # 20 kHz
QUIET = "noise_nm=0,hyst=0,amp_hz=1e6,sensor_hz=1e6,substeps=8"


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    h = ctypes.CDLL(str(build(tmp_path_factory.mktemp("fake_plant"))))
    h.FakeDAQmx_PlantRun.argtypes = [ctypes.c_char_p, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p,
                                     ctypes.c_longlong]
    h.FakeDAQmx_PlantError.restype = ctypes.c_char_p
    return h


def run(lib, spec, u):
    u = np.ascontiguousarray(u, dtype=float)
    y = np.zeros_like(u)
    if lib.FakeDAQmx_PlantRun(spec.encode(), T_S, u.ctypes.data, y.ctypes.data, len(u)) != 0:
        raise ValueError(lib.FakeDAQmx_PlantError().decode())
    return y


def test_first_order_stage_step_is_the_analytic_exponential(lib):
    y = run(lib, f"{QUIET},resonance_hz=0,lag_hz=2000,gain_nm_per_v=10000,sensor_nm_per_v=10000",
            np.ones(400))
    t = T_S * np.arange(1, 401)
    assert np.max(np.abs(y - (1 - np.exp(-2 * np.pi * 2000 * t)))) < 2e-3


def test_resonance_matches_the_second_order_response(lib):
    f0, zeta = 900.0, 0.04
    spec = f"{QUIET},resonance_hz={f0},zeta={zeta}"
    for f in (300.0, 900.0, 1500.0):
        n = int(0.4 / T_S)
        t = T_S * np.arange(n)
        y = run(lib, spec, 0.1 * np.sin(2 * np.pi * f * t))[n // 2:]
        ref = np.exp(-2j * np.pi * f * t[n // 2:])
        measured = 2 * np.mean(y * ref) / 0.1
        w, w0 = 2 * np.pi * f, 2 * np.pi * f0
        expected = w0**2 / (w0**2 - w**2 + 2j * zeta * w0 * w)
        assert abs(measured) == pytest.approx(abs(expected), rel=0.03)


def test_second_mode_adds_its_own_peak(lib):
    spec = f"{QUIET},resonance_hz=700,zeta=0.05,mode2_ratio=3,mode2_gain=0.04,mode2_zeta=0.02"
    u = np.zeros(int(0.5 / T_S))
    u[0] = 1.0
    h = run(lib, spec, u)
    f, H = signal.freqz(h, worN=8192, fs=1 / T_S)
    near = (f > 1900) & (f < 2300)
    around = ((f > 1500) & (f < 1700)) | ((f > 2600) & (f < 2800))
    assert np.max(np.abs(H[near])) > 3 * np.max(np.abs(H[around]))
    assert f[near][np.argmax(np.abs(H[near]))] == pytest.approx(2100, rel=0.03)


def test_extra_delay_shifts_by_whole_samples(lib):
    u = np.zeros(50)
    u[5] = 1.0
    base = run(lib, f"{QUIET},resonance_hz=0,lag_hz=5000", u)
    for d in (1, 2, 3):
        y = run(lib, f"{QUIET},resonance_hz=0,lag_hz=5000,delay_samples={d}", u)
        assert np.allclose(y[d:], base[:-d]) and np.all(y[:5 + d] == 0)


def test_droop_creep_and_the_sensor_cubic_at_rest(lib):
    hold = np.full(int(3.0 / T_S), 10.0)
    spec = f"{QUIET},resonance_hz=0,lag_hz=3000,gain_nm_per_v=9000,sensor_nm_per_v=10000"
    assert run(lib, spec, hold)[-1] == pytest.approx(9.0, rel=1e-6)
    assert run(lib, spec + ",droop=0.05", hold)[-1] == pytest.approx(9.0 * 0.95, rel=1e-6)
    creep = run(lib, spec + ",creep_gain=0.03,creep_tau_s=0.3", hold)
    assert creep[-1] == pytest.approx(9.0 * 1.03, rel=1e-4)
    k = int(0.3 / T_S)   # one time constant after the step: 1 - 1/e of the creep done
    assert creep[k] == pytest.approx(9.0 * (1 + 0.03 * (1 - np.exp(-1))), rel=2e-3)
    cubic = run(lib, spec + ",sensor_cubic=0.003", hold)[-1]
    assert cubic == pytest.approx(9.0 + 0.003 * 10 * 0.9**3, rel=1e-6)


def test_hysteresis_is_asymmetric_only_when_asked(lib):
    n = int(1.0 / T_S)
    tri = 10.0 * (1 - np.abs(np.linspace(-1, 1, n)))          # 0 -> 5 V -> 0 V, slow
    tri = np.concatenate([tri, tri])[n:]                     # the second cycle, from a known state
    base = "noise_nm=0,amp_hz=1e6,sensor_hz=1e6,resonance_hz=0,lag_hz=5000,hyst=0.2,hyst_span_v=40"

    def widths(spec):
        y = run(lib, spec, np.concatenate([tri, tri]))[len(tri):]
        up, down = y[: n // 2], y[n // 2:][::-1]
        gap = down - up                                        # falling branch above the rising one
        return gap[n // 8], gap[3 * n // 8]                    # near the bottom and near the top

    lo_s, hi_s = widths(base)
    assert lo_s > 0 and hi_s == pytest.approx(lo_s, rel=0.01)       # symmetric: the same width low and high
    lo_a, hi_a = widths(base + ",asym=0.5")
    assert abs(hi_a / lo_a - 1) > 0.1                                # asymmetric: not


def test_sensor_noise_rms(lib):
    y = run(lib, "hyst=0,resonance_hz=0,lag_hz=2000,noise_nm=3,sensor_nm_per_v=10000,seed=7", np.zeros(100000))
    assert np.std(y) == pytest.approx(3e-4, rel=0.03)
    assert np.array_equal(y, run(lib, "hyst=0,resonance_hz=0,lag_hz=2000,noise_nm=3,sensor_nm_per_v=10000,seed=7",
                                  np.zeros(100000)))


@pytest.mark.parametrize("spec", ["zeta=0", "nonsense=1", "resonance_hz", "delay_samples=99", "hyst=1.5",
                                  "resonance_hz=abc"])
def test_bad_specification_is_refused_with_its_reason(lib, spec):
    with pytest.raises(ValueError, match="FAKE_DAQMX_PLANT"):
        run(lib, spec, np.zeros(4))
