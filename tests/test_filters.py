"""Tests of piezo_rt.control.filters: the notch and the oscillation trip's high-pass against their analytic H(s)
mapped by the prewarped bilinear transform, the biquad kernel against scipy.signal.lfilter, the response
against scipy.signal.freqz, and the notch chain of the design vector as a cascade."""

import math

import numpy as np
import pytest
from scipy import signal

from piezo_rt.control import controller as ctl
from piezo_rt.control import filters
from piezo_rt.control.layout import BQ_SIZE, CS_NOTCH, OD_HP, OD_NNOTCH, OD_NOTCH
from piezo_rt.config import from_dict, to_dict, load

T = 1 / 20000.0
NOTCHES = [(700.0, 20.0, 200.0, T), (1500.0, 40.0, 100.0, T), (3000.0, 10.0, 500.0, 1e-4)]


def _analytic_notch(f_hz, depth_db, width_hz):
    """H(s) of the notch as its docstring states it."""
    w = 2 * math.pi * f_hz
    zp = width_hz / (2 * f_hz)
    zz = zp * 10 ** (-depth_db / 20)
    return lambda s: (s * s + 2 * zz * w * s + w * w) / (s * s + 2 * zp * w * s + w * w)


def _mapped(h_s, f0_hz, period_s, f_hz):
    """H(s) at the s the prewarped bilinear transform maps e^{jωT} to: s = j K tan(ωT/2), K = ω0/tan(ω0 T/2)."""
    w0 = 2 * math.pi * f0_hz
    k = w0 / math.tan(w0 * period_s / 2)
    return h_s(1j * k * np.tan(np.pi * np.asarray(f_hz) * period_s))


def _ba(c):
    b0, b1, b2, a1, a2 = c
    return np.array([b0, b1, b2]), np.array([1.0, a1, a2])


@pytest.mark.parametrize("f0, depth, width, period", NOTCHES)
def test_notch_depth_at_its_centre_and_unity_far_away(f0, depth, width, period):
    c = filters.notch(f0, depth, width, period)
    assert abs(filters.response(c, f0, period)) == pytest.approx(10 ** (-depth / 20), rel=1e-9)
    assert filters.response(c, 0.0, period) == pytest.approx(1.0, abs=1e-12)             # DC
    assert filters.response(c, 0.5 / period, period) == pytest.approx(1.0, abs=1e-9)     # Nyquist
    for f in (f0 / 10, min(10 * f0, 0.45 / period)):
        assert abs(filters.response(c, f, period)) == pytest.approx(1.0, abs=0.01), f
    # the deepest point is the centre
    f = np.linspace(f0 / 3, min(3 * f0, 0.49 / period), 4001)
    mag = np.abs(filters.response(c, f, period))
    assert abs(f[np.argmin(mag)] - f0) <= (f[1] - f[0])


@pytest.mark.parametrize("f0, depth, width, period", NOTCHES)
def test_notch_equals_its_analytic_response_bilinear_mapped(f0, depth, width, period):
    c = filters.notch(f0, depth, width, period)
    f = np.linspace(1.0, 0.49 / period, 500)
    np.testing.assert_allclose(filters.response(c, f, period), _mapped(_analytic_notch(f0, depth, width), f0, period, f),
                               rtol=1e-9, atol=1e-12)
    # and its coefficients are scipy's bilinear transform at the prewarped rate K/2
    w0 = 2 * math.pi * f0
    zp = width / (2 * f0)
    b, a = signal.bilinear([1.0, 2 * zp * 10 ** (-depth / 20) * w0, w0 * w0], [1.0, 2 * zp * w0, w0 * w0],
                           fs=w0 / math.tan(w0 * period / 2) / 2)
    np.testing.assert_allclose(c, np.concatenate([b / a[0], a[1:] / a[0]]), rtol=1e-10, atol=1e-14)


def test_highpass_at_1khz():
    assert filters.U_HF_HZ == 1000.0
    c = filters.highpass(filters.U_HF_HZ, T)
    assert abs(filters.response(c, 1000.0, T)) == pytest.approx(1 / math.sqrt(2), rel=1e-9)   # -3.01 dB
    assert abs(filters.response(c, 0.0, T)) == pytest.approx(0.0, abs=1e-12)
    assert filters.response(c, 0.5 / T, T) == pytest.approx(1.0, abs=1e-9)
    w0 = 2 * math.pi * 1000.0
    h = lambda s: s * s / (s * s + math.sqrt(2) * w0 * s + w0 * w0)   # noqa: E731 (Butterworth, second order)
    f = np.linspace(1.0, 9900.0, 500)
    np.testing.assert_allclose(filters.response(c, f, T), _mapped(h, 1000.0, T, f), rtol=1e-9, atol=1e-15)
    mag = np.abs(filters.response(c, f, T))
    assert np.all(np.diff(mag) > 0)                                   # monotone: no ripple
    # 40 dB per decade below the corner (-40.0002 dB at 100 Hz in s; the bilinear warping adds 0.14 dB)
    assert 20 * np.log10(abs(filters.response(c, 100.0, T))) == pytest.approx(-40.0, abs=0.2)


@pytest.mark.parametrize("which", ["notch", "highpass"])
def test_biquad_kernel_equals_lfilter(which):
    c = filters.notch(700.0, 20.0, 200.0, T) if which == "notch" else filters.highpass(1000.0, T)
    rng = np.random.default_rng(7)
    x = rng.standard_normal(3000)
    coeffs = np.concatenate([np.full(3, np.nan), c])      # at an offset, with poison before it
    st = np.full(6, np.nan)
    st[2:4] = 0.0                                           # its state at an offset
    y = np.array([filters.biquad(coeffs, 3, st, 2, xi) for xi in x])
    b, a = _ba(c)
    np.testing.assert_allclose(y, signal.lfilter(b, a, x), rtol=1e-11, atol=1e-12)
    assert np.isnan(st[:2]).all() and np.isnan(st[4:]).all()   # touched only its two states


def test_response_equals_freqz():
    c = filters.notch(1500.0, 30.0, 300.0, T)
    f = np.linspace(0.0, 9999.0, 300)
    _, h = signal.freqz(*_ba(c), worN=f, fs=1 / T)
    np.testing.assert_allclose(filters.response(c, f, T), h, rtol=1e-12, atol=1e-14)


def test_design_vector_notch_chain_is_the_cascade():
    from pathlib import Path
    d = to_dict(load(Path(__file__).resolve().parents[1] / "configs" / "sim.yaml"))
    d["filters"] = {"notch_hz": [700.0, 2100.0], "notch_depth_db": [20.0, 12.0], "notch_width_hz": [200.0, 400.0]}
    cfg = from_dict(d)
    od = ctl.design_vector(cfg)
    assert od[OD_NNOTCH] == 2
    np.testing.assert_array_equal(od[OD_HP:OD_HP + BQ_SIZE], filters.highpass(1000.0, cfg.period_s))
    cs = ctl.new_state()
    x = np.random.default_rng(3).standard_normal(2000)
    y = np.array([ctl.notch_chain(od, cs, xi) for xi in x])
    ref = x
    for i in range(2):
        c = od[OD_NOTCH + BQ_SIZE * i:OD_NOTCH + BQ_SIZE * (i + 1)]
        np.testing.assert_array_equal(c, filters.notch(*[(700.0, 20.0, 200.0), (2100.0, 12.0, 400.0)][i], cfg.period_s))
        ref = signal.lfilter(*_ba(c), ref)
    np.testing.assert_allclose(y, ref, rtol=1e-10, atol=1e-12)
    assert np.any(cs[CS_NOTCH:CS_NOTCH + 4] != 0.0)
