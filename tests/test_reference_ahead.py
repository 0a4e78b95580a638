"""Tests of piezo_rt.control.reference beside tests/test_reference.py: reference_ahead (the feedforward's preview)
equals the value the reference takes that much later, for every kind; the slewed step; and period_s."""

import math

import numpy as np
import pytest

from piezo_rt.config import ReferenceConfig
from piezo_rt.control import reference as ref

T = 1 / 20000.0
NOSAMP = np.zeros(1)
SAMPLES = np.array([0.0, 1.0, -2.0, 3.0, 0.5])


def _later(rp, rs, samples, n):
    """The reference's value n samples on (a copy of the state advanced)."""
    rs = rs.copy()
    for _ in range(n):
        ref.reference_advance(rp, rs, samples)
    return ref.reference_value(rp, rs, samples)


KINDS = [
    ("sine", dict(offset_nm=312.5, amplitude_nm=312.5, freqs_hz=[10.0], phase_rad=1.5 * math.pi), NOSAMP),
    ("multisine", dict(offset_nm=312.5, amplitude_nm=100.0, freqs_hz=[1.0, 10.0, 50.0, 100.0],
                       phase_rad=1.5 * math.pi), NOSAMP),
    ("triangle", dict(offset_nm=312.5, amplitude_nm=312.5, freqs_hz=[25.0], phase_rad=1.5 * math.pi), NOSAMP),
    ("step", dict(offset_nm=100.0, amplitude_nm=50.0, freqs_hz=[], phase_rad=0.0, step_time_s=0.01), NOSAMP),
    ("file", dict(offset_nm=10.0, amplitude_nm=2.0, freqs_hz=[], phase_rad=0.0, sample_rate_hz=1000.0), SAMPLES),
]


@pytest.mark.parametrize("kind, kw, samples", KINDS, ids=[k[0] for k in KINDS])
@pytest.mark.parametrize("ahead_n", [1, 7, 40])
def test_reference_ahead_is_the_value_that_much_later(kind, kw, samples, ahead_n):
    rp = ref.make_params(kind, period_s=T, **kw)
    rs = ref.make_state(rp)
    for k in range(400):                           # across the step, several file samples, a triangle's turn
        ahead = ref.reference_ahead(rp, rs, samples, ahead_n * T)
        assert ahead == pytest.approx(_later(rp, rs, samples, ahead_n), abs=1e-7), k
        ref.reference_advance(rp, rs, samples)
    assert ref.reference_ahead(rp, rs, samples, 0.0) == ref.reference_value(rp, rs, samples)


def test_slewed_step_moves_at_the_slew_rate_from_its_sample():
    slew = 2e5                                     # 10 nm per sample
    rp = ref.make_params("step", 100.0, 50.0, [], 0.0, T, slew_nm_s=slew, step_time_s=0.01, step_slewed=True)
    rs = ref.make_state(rp)
    y = np.array([ref.reference_step(rp, rs, NOSAMP) for _ in range(400)])
    k = np.arange(400)
    # the target switches at the sample nearest 0.01 s (200), which already takes the first slew step
    np.testing.assert_allclose(y, 100.0 + np.clip((k - 199) * slew * T, 0.0, 50.0), atol=1e-9)
    assert y[-1] == 150.0


def test_reference_ahead_of_a_slewed_step_looks_ahead():
    rp = ref.make_params("step", 100.0, 500.0, [], 0.0, T, slew_nm_s=2e5, step_time_s=0.01, step_slewed=True)
    rs = ref.make_state(rp)
    for _ in range(201):
        ref.reference_advance(rp, rs, NOSAMP)
    assert ref.reference_value(rp, rs, NOSAMP) == pytest.approx(120.0) and _later(rp, rs, NOSAMP, 5) == 170.0
    assert ref.reference_ahead(rp, rs, NOSAMP, 5 * T) == pytest.approx(_later(rp, rs, NOSAMP, 5))


@pytest.mark.parametrize("freqs, period", [([1.0], 1.0), ([1.0, 10.0, 50.0, 100.0], 1.0), ([10.0, 25.0], 0.2),
                                           ([1.5, 2.5], 2.0), ([0.3], 10 / 3), ([100.0], 0.01)])
def test_period_s_is_the_common_period(freqs, period):
    rc = ReferenceConfig(kind="multisine" if len(freqs) > 1 else "sine", freqs_hz=tuple(freqs))
    assert ref.period_s(rc) == pytest.approx(period, rel=1e-12)
    # and the reference does repeat over it
    rp = ref.make_params(rc.kind, 0.0, 1.0, freqs, 0.3, 1e-3)
    rs = ref.make_state(rp)
    ref.reference_advance(rp, rs, NOSAMP)
    assert ref.reference_ahead(rp, rs, NOSAMP, period) == pytest.approx(ref.reference_value(rp, rs, NOSAMP), abs=1e-9)


def test_period_s_of_a_step_a_file_and_no_frequency(tmp_path):
    assert ref.period_s(ReferenceConfig(kind="step")) is None
    assert ref.period_s(ReferenceConfig(kind="sine", freqs_hz=(0.0,))) is None
    f = tmp_path / "s.txt"
    f.write_text("\n".join(str(x) for x in SAMPLES))
    assert ref.period_s(ReferenceConfig(kind="file", file=str(f), file_rate_hz=1000.0)) == pytest.approx(0.005)
