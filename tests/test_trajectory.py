"""Kernel tests of run-time trajectories: two banks in one samples vector, switched through the
parameter double buffer (reference_apply), and the bumpless transition to a restarted reference."""

import math

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.control import reference as ref
from piezo_rt.runtime import layout as rl
from piezo_rt.runtime import loop as L
from piezo_rt.runtime import ring as tring

T = 1 / 20000.0
BANK = 64                      # samples per bank (the daemon's daemon.max_trajectory_samples)
SLEW = 1e5                     # nm/s: 5 nm per sample


def _banks():
    return np.full(2 * BANK, np.nan)       # NaN wherever nothing was loaded: reading it would show


def _file_rp(start, n, generation, rate=1000.0, slew=SLEW, amp=1.0, off=0.0):
    return ref.make_params("file", off, amp, [], 0.0, T, slew_nm_s=slew, sample_rate_hz=rate,
                           samples_start=start, samples_n=n, generation=generation)


def _steps(rp, rs, samples, n):
    return np.array([ref.reference_step(rp, rs, samples) for _ in range(n)])


def test_bank_switch_starts_the_other_bank_through_a_transition():
    samples = _banks()
    samples[:5] = [0.0, 100.0, 200.0, 300.0, 400.0]
    rp = _file_rp(0, 5, generation=0)
    rs = ref.make_state(rp)
    y0 = _steps(rp, rs, samples, 333)               # in the middle of sample 16 % 5 = 1 (100 nm)
    np.testing.assert_array_equal(y0, samples[(np.arange(333) // 20) % 5])

    # the next trajectory goes into bank 1 while bank 0 plays; then the parameters switch between two samples
    samples[BANK:BANK + 4] = [1000.0, 1010.0, 1020.0, 1030.0]
    new = _file_rp(BANK, 4, generation=1)
    twin_rp, twin_rs = rp.copy(), rs.copy()
    expected_first = ref.reference_value(twin_rp, twin_rs, samples)    # what the old reference gives now
    ref.reference_apply(rp, new, rs, samples)
    np.testing.assert_array_equal(rp, new)
    samples[:BANK] = np.nan                          # bank 0 is free again: nothing reads it any more
    y1 = _steps(rp, rs, samples, 400)
    assert np.all(np.isfinite(y1))
    assert y1[0] == expected_first == 100.0          # no jump at the switch
    # the transition: monotone, at most the slew per sample, ends exactly on the first sample
    n_tr = int(np.argmax(y1 == 1000.0))
    tr = y1[:n_tr + 1]
    assert np.all(np.diff(tr) > 0) and np.max(np.diff(tr)) <= SLEW * T * (1 + 1e-12)
    assert n_tr == math.ceil((1000.0 - 100.0) / (SLEW * T))
    # then the trajectory from its start, each sample held 1 / (rate T) = 20 periods, repeated
    play = y1[n_tr:]
    np.testing.assert_array_equal(play, samples[BANK + (np.arange(len(play)) // 20) % 4])


def test_same_generation_changes_keep_the_state():
    """A set that does not change the generation (frequency, amplitude) is no restart: phase continuous."""
    rp = ref.make_params("sine", 312.5, 312.5, [10.0], 1.5 * math.pi, T)
    rs = ref.make_state(rp)
    _steps(rp, rs, np.zeros(1), 777)
    k_before = rs[ref.RS_K]
    new = rp.copy()
    new[ref.RP_FREQ0] = 100.0
    ref.reference_apply(rp, new, rs, np.zeros(1))
    assert rs[ref.RS_TRANSITION] == 0.0 and rs[ref.RS_K] == k_before
    assert rp[ref.RP_FREQ0] == 100.0


def test_restart_from_a_trajectory_to_a_sine():
    samples = _banks()
    samples[:3] = [2000.0, 2000.0, 2000.0]
    rp = _file_rp(0, 3, generation=4)
    rs = ref.make_state(rp)
    _steps(rp, rs, samples, 50)
    sine = ref.make_params("sine", 312.5, 312.5, [10.0], 1.5 * math.pi, T, slew_nm_s=SLEW, generation=5)
    ref.reference_apply(rp, sine, rs, samples)
    y = _steps(rp, rs, samples, 2000)
    assert y[0] == 2000.0
    n_tr = int(np.argmax(np.isclose(y, 0.0, atol=1e-9)))     # the sine starts at its bottom (1.5π)
    assert n_tr == math.ceil(2000.0 / (SLEW * T))
    assert np.all(np.diff(y[:n_tr + 1]) < 0) and np.max(np.abs(np.diff(y[:n_tr + 1]))) <= SLEW * T * (1 + 1e-12)
    t = np.arange(len(y) - n_tr) * T
    np.testing.assert_allclose(y[n_tr:], 312.5 + 312.5 * np.sin(2 * np.pi * 10.0 * t + 1.5 * np.pi), atol=1e-8)


def test_feedforward_preview_during_the_transition():
    """reference_ahead during a transition: where the transition will be, never beyond its target."""
    samples = _banks()
    samples[BANK] = 100.0
    rp = ref.make_params("sine", 0.0, 0.0, [1.0], 0.0, T, slew_nm_s=SLEW)
    rs = ref.make_state(rp)
    ref.reference_apply(rp, _file_rp(BANK, 1, generation=1), rs, samples)
    assert ref.reference_ahead(rp, rs, samples, 0.0) == 0.0
    assert ref.reference_ahead(rp, rs, samples, 1e-4) == pytest.approx(SLEW * 1e-4)
    assert ref.reference_ahead(rp, rs, samples, 1.0) == 100.0


def test_a_window_outside_the_samples_is_never_read():
    samples = np.arange(4.0)
    for start, n in ((0, 0), (3, 5), (-1, 2), (10, 1)):
        rp = _file_rp(start, n, generation=0, rate=1.0 / T)
        y = _steps(rp, ref.make_state(rp), samples, 9)
        np.testing.assert_array_equal(y, np.arange(9) % 4)       # the whole vector instead


def test_hard_loop_switches_banks_through_its_double_buffer():
    """The compiled loop applies a pending rp with a new generation at a sample: the transition, then bank 1."""
    cfg = C.replace(C.load(C.default_config()), **{"daq.backend": "sim", "daq.clock": "virtual",
                                                    "controller.law": "pi", "reference.slew_nm_s": 2e5})
    n = 4000
    ring = tring.Ring(n + 4000)
    run = L.SimulatedRun(cfg, n, ring=ring)
    samples = np.zeros(2 * BANK)
    samples[BANK:BANK + 2] = [200.0, 250.0]
    pend_rp = ref.params(cfg.reference, cfg.period_s)
    pend_rp[ref.RP_KIND] = ref.SAMPLES
    pend_rp[ref.RP_OFFSET_NM], pend_rp[ref.RP_AMPLITUDE_NM] = 0.0, 1.0
    pend_rp[ref.RP_SAMPLE_RATE_HZ] = 100.0
    pend_rp[ref.RP_SAMPLES_START], pend_rp[ref.RP_SAMPLES_N] = BANK, 2
    pend_rp[ref.RP_GENERATION] = 1
    run.ctl[rl.C_PARAM_SEQ] = 1                    # pending before the first sample: applied there
    run.ctl[rl.C_BACKPRESSURE] = 0
    L.run(run.kind, run.bi, run.bf, run.lp, run.od, run.rp, run.rs, samples, run.cs, run.ss, run.ctl, run.st,
          run.lp.copy(), pend_rp, ring.data, ring.idx, run.hist, run.tbuf)
    assert run.ctl[rl.C_PARAM_APPLIED] == 1 and run.ctl[rl.C_TRIP] == 0
    assert run.ctl[rl.C_BUSY_NS] > 0
    yr = ring.data[:int(ring.idx[0]), rl.F_YR_NM]
    step = 2e5 * cfg.period_s
    assert yr[0] == pytest.approx(0.0, abs=1e-9)           # eq. (25) at t = 0: the sine's bottom
    n_tr = int(np.argmax(yr == 200.0))
    assert n_tr == math.ceil(200.0 / step)
    assert np.max(np.abs(np.diff(yr[:n_tr + 1]))) <= step * (1 + 1e-12)
    play = yr[n_tr:n]
    idx = (np.arange(len(play)) * cfg.period_s * 100.0 + 1e-9).astype(int) % 2
    np.testing.assert_array_equal(play, samples[BANK + idx])


def test_hard_loop_refuses_a_window_that_does_not_fit():
    cfg = C.replace(C.load(C.default_config()), **{"daq.backend": "sim", "daq.clock": "virtual"})
    run = L.SimulatedRun(cfg, 10)
    rp = run.rp.copy()
    rp[ref.RP_SAMPLES_START], rp[ref.RP_SAMPLES_N] = 1, 5
    with pytest.raises(ValueError, match="trajectory window"):
        L.run(run.kind, run.bi, run.bf, run.lp, run.od, rp, run.rs, np.zeros(4), run.cs, run.ss, run.ctl, run.st,
              run.lp.copy(), rp.copy(), run.ring.data, run.ring.idx, run.hist, run.tbuf)
