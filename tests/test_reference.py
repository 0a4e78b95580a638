"""Tests of piezo_rt.control.reference: eq. (25) sine, multi-sine, continuity of frequency
changes, slewed amplitude changes, triangle, step, file samples, analytic derivatives."""

import math

import numpy as np
import pytest

from piezo_rt.control import reference as ref

T = 1 / 20000.0
NOSAMP = np.zeros(1)


def _run(rp, n, samples=NOSAMP, rs=None):
    rs = ref.make_state(rp) if rs is None else rs
    return np.array([ref.reference_step(rp, rs, samples) for _ in range(n)]), rs


@pytest.mark.parametrize("f", [1.0, 10.0, 50.0, 100.0])
def test_sine_matches_eq25(f):
    rp = ref.make_params("sine", 312.5, 312.5, [f], 1.5 * math.pi, T)
    n = 4000
    y, _ = _run(rp, n)
    t = np.arange(n) * T
    np.testing.assert_allclose(y, 312.5 + 312.5 * np.sin(2 * np.pi * f * t + 1.5 * np.pi), rtol=0, atol=1e-8)
    assert y[0] == pytest.approx(0.0, abs=1e-9)      # starts at the bottom


def test_reference_value_does_not_advance():
    rp = ref.make_params("sine", 312.5, 312.5, [10.0], 1.5 * math.pi, T)
    rs = ref.make_state(rp)
    ref.reference_advance(rp, rs, NOSAMP)
    a = ref.reference_value(rp, rs, NOSAMP)
    assert ref.reference_value(rp, rs, NOSAMP) == a
    assert ref.reference_step(rp, rs, NOSAMP) == a
    assert ref.reference_value(rp, rs, NOSAMP) != a


def test_multisine_is_sum():
    fs = [1.0, 10.0, 50.0, 100.0]
    rp = ref.make_params("multisine", 312.5, 312.5, fs, 1.5 * math.pi, T)
    n = 3000
    y, _ = _run(rp, n)
    t = np.arange(n) * T
    expected = 312.5 + 312.5 * sum(np.sin(2 * np.pi * f * t + 1.5 * np.pi) for f in fs)
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-8)
    with pytest.raises(ValueError):
        ref.make_params("multisine", 0, 1, [1.0] * (ref.MAX_FREQS + 1), 0, T)


def test_frequency_change_is_continuous():
    f0, f1 = 10.0, 100.0
    rp = ref.make_params("sine", 312.5, 312.5, [f0], 1.5 * math.pi, T)
    y0, rs = _run(rp, 777)
    phase = rs[ref.RS_PHASE0]
    rp[ref.RP_FREQ0] = f1                     # change between two samples
    y1, _ = _run(rp, 500, rs=rs)
    j = np.arange(500)
    np.testing.assert_allclose(y1, 312.5 + 312.5 * np.sin(phase + 2 * np.pi * f1 * j * T), atol=1e-8)
    y = np.concatenate([y0, y1])
    max_step = 312.5 * 2 * np.pi * max(f0, f1) * T
    assert np.max(np.abs(np.diff(y))) <= max_step * (1 + 1e-9)
    # a restart of the phase from t (no accumulator) would jump here
    assert abs(y1[0] - y0[-1]) <= 312.5 * 2 * np.pi * f0 * T * (1 + 1e-9)


def test_amplitude_change_is_slewed():
    slew = 1e5                                  # nm/s -> 5 nm per sample
    rp = ref.make_params("sine", 312.5, 312.5, [1.0], 1.5 * math.pi, T, slew_nm_s=slew)
    _, rs = _run(rp, 100)
    assert rs[ref.RS_AMPLITUDE_NM] == 312.5
    rp[ref.RP_AMPLITUDE_NM] = 100.0
    rp[ref.RP_OFFSET_NM] = 400.0
    amps, offs = [], []
    for _ in range(60):
        ref.reference_step(rp, rs, NOSAMP)
        amps.append(rs[ref.RS_AMPLITUDE_NM])
        offs.append(rs[ref.RS_OFFSET_NM])
    step = slew * T
    k = np.arange(1, 61)
    np.testing.assert_allclose(amps, np.maximum(312.5 - k * step, 100.0), atol=1e-9)
    np.testing.assert_allclose(offs, np.minimum(312.5 + k * step, 400.0), atol=1e-9)
    assert amps[-1] == 100.0 and offs[-1] == 400.0    # reaches the target exactly


def test_triangle_bounds_and_period():
    f = 10.0
    rp = ref.make_params("triangle", 312.5, 312.5, [f], 1.5 * math.pi, T)
    n_per = int(round(1 / (f * T)))
    y, _ = _run(rp, 3 * n_per)
    assert y.min() >= -1e-9 and y.max() <= 625.0 + 1e-9
    assert y[0] == pytest.approx(0.0, abs=1e-9)              # bottom at t = 0 (phase 1.5π)
    assert y[n_per // 2] == pytest.approx(625.0, abs=1e-6)    # top at half a period
    np.testing.assert_allclose(y[n_per:], y[:-n_per], atol=1e-6)   # periodic
    d = np.diff(y[:n_per // 2])
    np.testing.assert_allclose(d, 4 * 312.5 * f * T, rtol=1e-6)    # straight ramp: 4 A f per second
    assert np.all(np.diff(y[n_per // 2:n_per]) < 0)


def test_step():
    rp = ref.make_params("step", 100.0, 50.0, [], 0.0, T, step_time_s=0.01)
    y, _ = _run(rp, 400)
    t = np.arange(400) * T
    assert np.all(y[t < 0.01 - T / 2] == 100.0)
    assert np.all(y[t > 0.01 + T / 2] == 150.0)


def test_file_samples_repeat():
    samples = np.array([0.0, 1.0, -2.0, 3.0, 0.5])
    rate = 1000.0                                # 20 periods per sample
    rp = ref.make_params("file", 10.0, 2.0, [], 0.0, T, sample_rate_hz=rate)
    y, _ = _run(rp, 3 * 5 * 20, samples)
    vals = (y - 10.0) / 2.0
    assert set(np.round(vals, 12)) == set(samples)
    # played in order and repeated: the run-length-encoded sequence cycles through the samples
    change = np.nonzero(np.diff(vals))[0] + 1
    seq = vals[np.concatenate([[0], change])]
    np.testing.assert_array_equal(seq, np.resize(samples, len(seq)))
    assert len(seq) == 15
    # each sample is held for about 1/(rate T) = 20 periods
    runs = np.diff(np.concatenate([[0], change, [len(vals)]]))
    assert np.all(np.abs(runs[:-1] - 20) <= 1)


def test_file_samples_held_exactly():
    samples = np.arange(7.0)
    rp = ref.make_params("file", 0.0, 1.0, [], 0.0, T, sample_rate_hz=1000.0)
    y, _ = _run(rp, 2000, samples)
    np.testing.assert_array_equal(y, (np.arange(2000) // 20) % 7)



def test_step_fires_at_its_sample():
    rp = ref.make_params("step", 100.0, 50.0, [], 0.0, T, step_time_s=0.01)
    y, _ = _run(rp, 400)
    assert int(np.argmax(y > 100.0)) == 200


# ----------------------------------------------------------------------------- extent and the stroke
@pytest.mark.parametrize("kind, kw, lo, hi", [
    ("sine", dict(freqs_hz=(10.0,)), 0.0, 625.0),
    ("triangle", dict(freqs_hz=(25.0,)), 0.0, 625.0),
    ("step", dict(freqs_hz=()), 312.5, 625.0),
])
def test_extent_of_the_simple_kinds_is_offset_and_amplitude(kind, kw, lo, hi):
    from piezo_rt.config import ReferenceConfig
    r = ReferenceConfig(kind=kind, offset_nm=312.5, amplitude_nm=312.5, **kw)
    assert ref.extent_nm(r) == pytest.approx((lo, hi), abs=1e-6)


def test_extent_of_a_multisine_is_its_sampled_peak():
    """Two lines in phase: y = A (sin(φ + ωt) + sin(φ + 2ωt)); its extremes from a fine grid (independent)."""
    from piezo_rt.config import ReferenceConfig
    r = ReferenceConfig(kind="multisine", offset_nm=1000.0, amplitude_nm=100.0, freqs_hz=(1.0, 2.0), phase_rad=0.3)
    t = np.linspace(0.0, 1.0, 1_000_001)
    y = 1000.0 + 100.0 * (np.sin(0.3 + 2 * np.pi * t) + np.sin(0.3 + 4 * np.pi * t))
    lo, hi = ref.extent_nm(r)
    assert lo == pytest.approx(y.min(), abs=0.05) and hi == pytest.approx(y.max(), abs=0.05)
    assert hi - lo < 400.0                            # less than the sum of the amplitudes' spans


def test_check_reach_names_the_key_and_the_stroke():
    from piezo_rt import config as C
    from piezo_rt.errors import ConfigError
    cfg = C.load(C.default_config())
    assert ref.check_reach(cfg) == pytest.approx((0.0, 625.0), abs=1e-6)
    far = C.replace(cfg, **{"reference.offset_nm": 60000.0, "reference.amplitude_nm": 60000.0})
    with pytest.raises(ConfigError, match=r"reference.amplitude_nm: the reference spans \[0, 120000\] nm, is not "
                                          r"allowed: it must lie within the stroke \[-10000, 99900\] nm"):
        ref.check_reach(far, key="reference.amplitude_nm")
    assert ref.check_reach(C.replace(far, **{"controller.law": "open_loop"})) is None


# ----------------------------------------------------------------------------- the slew bound on y_r itself
SLEW = 1e5                                   # nm/s: 5 nm per sample at 20 kHz
STEP = SLEW * T
RAMP = np.concatenate([np.linspace(0.0, 1.0, 41), np.linspace(1.0, 0.0, 41)[1:-1]])   # a slow trajectory: 0.025 x
#                                                     amplitude per sample of it, repeated without a jump
BASE = dict(kind="sine", offset_nm=312.5, amplitude_nm=312.5, freqs_hz=[1.0], phase_rad=0.5 * math.pi)


def _rp(d):
    d = dict(d)
    return ref.make_params(d.pop("kind"), d.pop("offset_nm"), d.pop("amplitude_nm"), d.pop("freqs_hz"),
                           d.pop("phase_rad"), T, slew_nm_s=SLEW, **d)


# (the reference before, the change): every reference here moves by itself far less than the slew per sample
CHANGES = {
    # at phase π/2 the sine is at its top: an amplitude and an offset slewing up each at the slew rate moved y_r
    # at twice it, a multi-sine's four lines in phase at four times it; a raster's or a file's shape jumped
    "amplitude": ({}, dict(amplitude_nm=412.5)),
    "offset": ({}, dict(offset_nm=212.5)),
    "amplitude+offset": ({}, dict(amplitude_nm=412.5, offset_nm=412.5)),
    "amplitude+offset+frequency": ({}, dict(amplitude_nm=412.5, offset_nm=412.5, freqs_hz=[3.0])),
    "frequency": ({}, dict(freqs_hz=[3.0])),
    "multisine amplitude": (dict(kind="multisine", freqs_hz=[1.0, 2.0, 3.0, 4.0]), dict(amplitude_nm=362.5)),
    "kind+amplitude+offset": ({}, dict(kind="triangle", amplitude_nm=100.0, offset_nm=500.0, generation=1)),
    "trajectory": ({}, dict(kind="file", amplitude_nm=100.0, offset_nm=800.0, freqs_hz=[], sample_rate_hz=400.0,
                            generation=1)),
    "step amplitude+offset": (dict(kind="step", freqs_hz=[], step_slewed=True),
                              dict(kind="step", freqs_hz=[], step_slewed=True, amplitude_nm=412.5, offset_nm=412.5)),
    "raster frequency": (dict(kind="raster", offset_nm=100.0, amplitude_nm=500.0, freqs_hz=[20.0]),
                         dict(kind="raster", offset_nm=100.0, amplitude_nm=500.0, freqs_hz=[25.0])),
    "raster usable+offset": (dict(kind="raster", offset_nm=100.0, amplitude_nm=500.0, freqs_hz=[20.0]),
                             dict(kind="raster", offset_nm=150.0, amplitude_nm=500.0, freqs_hz=[20.0],
                                  raster_usable=0.6)),
    "file rate+amplitude": (dict(kind="file", freqs_hz=[], sample_rate_hz=400.0, amplitude_nm=100.0),
                            dict(kind="file", freqs_hz=[], sample_rate_hz=300.0, amplitude_nm=150.0)),
    "move offset": (dict(kind="move", freqs_hz=[], offset_nm=0.0), dict(kind="move", freqs_hz=[], offset_nm=-300.0)),
}


def _across(before, change, n_before=20000, n_after=6000, again=None):
    """y_r before and after ``change`` is applied (and ``again`` after 3 samples of it), and the state; by default
    after 1 s (the sine, and each line of the multi-sine, at its top again)."""
    old = {**BASE, **before}
    rp = _rp(old)
    rs = ref.make_state(rp)
    y = [ref.reference_step(rp, rs, RAMP) for _ in range(n_before)]
    ref.reference_apply(rp, _rp({**old, **change}), rs, RAMP)
    started = rs[ref.RS_TRANSITION]
    for i in range(n_after):
        if again is not None and i == 3:
            ref.reference_apply(rp, _rp({**old, **change, **again}), rs, RAMP)
        y.append(ref.reference_step(rp, rs, RAMP))
    return np.array(y), rs, started


@pytest.mark.parametrize("name", list(CHANGES))
def test_a_change_moves_y_r_at_most_at_the_slew(name):
    """Whatever changes at once, |Δy_r| per sample stays within reference.slew_nm_s · T, and y_r gets there."""
    y, rs, started = _across(*CHANGES[name])
    assert np.max(np.abs(np.diff(y))) <= STEP * (1 + 1e-9)
    assert rs[ref.RS_TRANSITION] == 0.0                  # the transition ended
    if name in ("frequency", "move offset"):             # continuous by themselves: no transition
        assert started == 0.0
    else:
        assert started != 0.0


@pytest.mark.parametrize("again", [dict(offset_nm=100.0), dict(kind="step", freqs_hz=[], generation=2)])
def test_a_change_during_a_transition_keeps_the_bound(again):
    y, rs, _ = _across({}, dict(amplitude_nm=412.5, offset_nm=412.5), again=again)
    assert np.max(np.abs(np.diff(y))) <= STEP * (1 + 1e-9)
    assert rs[ref.RS_TRANSITION] == 0.0


def test_the_running_transition_ends_on_the_changed_sine():
    """Amplitude, offset and frequency at once: y_r follows at the slew, then is the new sine with its phase
    continuous (the reference's time ran on through the transition)."""
    n0 = 3000
    y, rs, started = _across({}, dict(amplitude_nm=412.5, offset_nm=412.5, freqs_hz=[3.0]), n_before=n0)
    assert started == ref.TRANSITION_RUNNING
    j = np.arange(len(y) - n0)
    phase = 0.5 * math.pi + 2 * np.pi * 1.0 * n0 * T
    new = 412.5 + 412.5 * np.sin(phase + 2 * np.pi * 3.0 * j * T)
    # 200 nm up from the sine's value, where the new sine runs away at most 5 % of the slew: within 50 samples
    np.testing.assert_allclose(y[n0 + 50:], new[50:], rtol=0, atol=1e-8)
    assert np.all(np.diff(y[n0:n0 + 30]) == pytest.approx(STEP, rel=1e-9))     # straight up to it at the slew


def test_the_preview_of_a_running_transition_stays_within_the_slew():
    rp = _rp(BASE)
    rs = ref.make_state(rp)
    ref.reference_apply(rp, _rp({**BASE, "amplitude_nm": 412.5, "offset_nm": 412.5}), rs, RAMP)
    for _ in range(3):
        ref.reference_step(rp, rs, RAMP)
    y0 = ref.reference_value(rp, rs, RAMP)
    assert rs[ref.RS_TRANSITION] == ref.TRANSITION_RUNNING
    for ahead in (T, 10 * T, 1.0):
        assert abs(ref.reference_ahead(rp, rs, RAMP, ahead) - y0) <= SLEW * ahead * (1 + 1e-9)
    assert ref.reference_ahead(rp, rs, RAMP, T) == pytest.approx(y0 + STEP, rel=1e-12)    # toward it, at the slew
    preview = ref.reference_ahead(rp, rs, RAMP, T)
    ref.reference_step(rp, rs, RAMP)
    assert ref.reference_value(rp, rs, RAMP) == pytest.approx(preview, rel=1e-12)        # where it then is
