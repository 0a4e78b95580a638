"""Tests of piezo_rt.metrics on synthetic signals with known answers: the limit-cycle rule of judge (a 10 nm line
at 1.3 kHz on a periodic tracking error is flagged, the tracking error alone is not, a line 0.1 Hz off a harmonic
reads its amplitude, no verdict on a window mostly missed), slew_limited_fraction,
u_hf_rms of known sines, the amplitude spectrum's scaling, e_rms, e_percent and window."""

import math

import numpy as np
import pytest

from piezo_rt import metrics as m

T = 1 / 20000.0
N = 40000                                 # the experiments' 2 s steady-state window
t = np.arange(N) * T


def _tracking_error(f_ref_hz, seed=0):
    """What a loop leaves on a periodic reference: an offset, the reference's line and its harmonics
    (hysteresis), and 2 nm of sensor noise."""
    rng = np.random.default_rng(seed)
    w = 2 * np.pi * f_ref_hz * t
    return -99.5 + 120 * np.sin(w + 0.3) + 25 * np.sin(2 * w + 1.1) + 8 * np.sin(3 * w) + rng.normal(0, 2.0, N)


def _judge(e, ref_period_s, slewed=None):
    return m.judge(e, np.zeros(N), np.zeros(N, bool) if slewed is None else slewed, T, ref_period_s)


LINE = 10.0 * np.sin(2 * np.pi * 1300.0 * t + 0.7)


# ------------------------------------------------------------------------------------- the limit-cycle rule
@pytest.mark.parametrize("f_ref", [1.0, 10.0, 7.0, 50.0])
def test_the_tracking_error_alone_is_not_a_limit_cycle(f_ref):
    e = _tracking_error(f_ref)
    j = _judge(e, 1 / f_ref)
    assert not j["limit_cycle"]
    assert j["oscillation_nm"] < 0.5                       # the noise floor of the residual
    assert j["error_peak_hz"] == pytest.approx(f_ref, abs=0.5) and j["error_peak_nm"] == pytest.approx(120, rel=0.02)
    assert j["e_mean_nm"] == pytest.approx(-99.5, abs=0.1)


@pytest.mark.parametrize("f_ref", [7.0, 3.0])
def test_a_10nm_line_at_1300hz_is_flagged(f_ref):
    """1.3 kHz is not a harmonic of these references: the rule finds the line at its frequency and amplitude."""
    j = _judge(_tracking_error(f_ref) + LINE, 1 / f_ref)
    assert j["limit_cycle"]
    assert j["oscillation_hz"] == pytest.approx(1300.0, abs=1.0)
    assert j["oscillation_nm"] == pytest.approx(10.0, rel=0.1)


@pytest.mark.parametrize("f_line", [1300.5, 1301.7])
def test_a_line_off_the_harmonics_of_a_1hz_reference_is_flagged(f_line):
    e = _tracking_error(1.0) + 10.0 * np.sin(2 * np.pi * f_line * t + 0.7)
    j = _judge(e, 1.0)
    assert j["limit_cycle"] and j["oscillation_hz"] == pytest.approx(f_line, abs=1.0)


@pytest.mark.xfail(strict=True, reason=(
    "a line exactly at a harmonic of the reference repeats with it: a 10 nm line at exactly 1300 Hz is the 1300th "
    "harmonic of eq. 25's 1 Hz (and the 130th of 10 Hz), indistinguishable from the tracking error, so "
    "metrics.non_synchronous takes it for the reference's own (oscillation_nm 0, limit_cycle False); 0.1 Hz off "
    "it is seen (test_a_line_0p1hz_off_a_harmonic_reads_its_amplitude)"))
@pytest.mark.parametrize("f_ref", [1.0, 10.0])
def test_a_10nm_line_at_1300hz_is_flagged_on_the_papers_references(f_ref):
    j = _judge(_tracking_error(f_ref) + LINE, 1 / f_ref)
    assert j["limit_cycle"], (j["oscillation_hz"], j["oscillation_nm"])


@pytest.mark.parametrize("f_ref, f_line", [(1.0, 700.1), (1.0, 699.9), (1.0, 15.1), (10.0, 700.1), (50.0, 700.1),
                                           (8.0, 8 * 150 + 0.1)])
def test_a_line_0p1hz_off_a_harmonic_reads_its_amplitude(f_ref, f_line):
    """20 nm, 0.1 Hz off a harmonic, over the 2 s window: at least 80 % of it is read (folding the periods and
    subtracting their mean read 4.7 nm of it at 700.1 Hz under 1 Hz)."""
    j = _judge(_tracking_error(f_ref) + 20.0 * np.sin(2 * np.pi * f_line * t + 0.7), 1 / f_ref)
    assert j["limit_cycle"] and j["oscillation_hz"] == pytest.approx(f_line, abs=1.0)
    assert j["oscillation_nm"] >= 0.8 * 20.0


def test_a_harmonic_that_changes_from_period_to_period_is_still_the_references():
    """The tracking error's harmonics change as the creep goes on: 20 % from one period to the next, and 10°
    of phase, is still the reference's own (not a limit cycle)."""
    f_ref = 1.0
    w = 2 * np.pi * f_ref * t
    grow = 1.0 + 0.2 * np.floor(t * f_ref)
    e = _tracking_error(f_ref) + grow * 30.0 * np.sin(40 * w + np.radians(10) * np.floor(t * f_ref))
    j = _judge(e, 1 / f_ref)
    assert not j["limit_cycle"] and j["oscillation_nm"] < m.LC_LINE_NM, j     # what changed: (36∠10° - 30)/2


@pytest.mark.parametrize("every", [100, 700, 4000])
def test_limit_cycle_is_none_when_missed_edges_leave_less_than_half_judged(every):
    """A missed edge every 5 ms or 35 ms leaves out the 20 ms after each: nothing or 43 % is judged, and the
    verdict is None with the reason; one every 200 ms leaves 90 % judged, and the 10 nm line is found."""
    late = np.zeros(N, bool)
    late[::every] = True
    dist = m.after(late, T)
    e = _tracking_error(7.0) + LINE
    j = m.judge(e, np.zeros(N), np.zeros(N, bool), T, 1 / 7.0, disturbed=dist)
    assert j["judged_fraction"] == pytest.approx(1 - dist.mean())
    if every < 800:
        assert j["limit_cycle"] is None and "judged" in j["limit_cycle_reason"]
        assert j["judged_fraction"] < m.LC_MIN_JUDGED_FRACTION
    else:
        assert j["judged_fraction"] >= m.LC_MIN_JUDGED_FRACTION
        assert j["limit_cycle"] is True and j["limit_cycle_reason"] is None


@pytest.mark.parametrize("gap", [20, 160])
def test_missed_edges_do_not_shift_the_reference_periods(gap):
    """Samples missed mid-window (a stall): folded on the clock's time, the tracking error is still synchronous;
    folded on the sample index it would not be (the samples after the gap are ``gap`` edges late)."""
    f_ref = 50.0
    keep = np.ones(N, bool)
    keep[15000:15000 + gap] = False
    e, ts = _tracking_error(f_ref)[keep], t[keep]
    n = e.size
    j = m.judge(e, np.zeros(n), np.zeros(n, bool), T, 1 / f_ref, t_s=ts)
    assert not j["limit_cycle"] and j["oscillation_nm"] < 0.5, j
    shifted = m.judge(e, np.zeros(n), np.zeros(n, bool), T, 1 / f_ref)
    assert shifted["limit_cycle"], shifted                  # the tracking error's lines, shifted, do not repeat
    assert min(abs(shifted["oscillation_hz"] - h * f_ref) for h in (1, 2, 3)) < 1.0, shifted
    # and a line that does not repeat with the reference (1310 Hz: not a harmonic of 50 Hz) is found across the gap
    line = 10.0 * np.sin(2 * np.pi * 1310.0 * ts + 0.7)
    jl = m.judge(e + line, np.zeros(n), np.zeros(n, bool), T, 1 / f_ref, t_s=ts)
    assert jl["limit_cycle"] and jl["oscillation_hz"] == pytest.approx(1310.0, abs=1.0)


def test_limit_cycle_by_slew_fraction():
    e = _tracking_error(7.0)
    slewed = np.zeros(N, bool)
    slewed[::200] = True                                  # 0.5 %
    assert not _judge(e, 1 / 7.0, slewed)["limit_cycle"]
    slewed[::50] = True                                   # 2 %
    j = _judge(e, 1 / 7.0, slewed)
    assert j["slew_limited_fraction"] == pytest.approx(0.02) and j["limit_cycle"]


def test_judge_keys_and_e_rms():
    e = _tracking_error(7.0)
    j = _judge(e, 1 / 7.0)
    assert set(j) == {"e_rms_nm", "e_mean_nm", "slew_limited_fraction", "u_hf_rms_v", "error_peak_hz",
                      "error_peak_nm", "oscillation_hz", "oscillation_nm", "limit_cycle", "limit_cycle_reason",
                      "judged_fraction"}
    # rms of a DC, three sines and white noise
    expected = math.sqrt(99.5 ** 2 + (120 ** 2 + 25 ** 2 + 8 ** 2) / 2 + 2.0 ** 2)
    assert j["e_rms_nm"] == pytest.approx(expected, rel=2e-3)


# ------------------------------------------------------------------------------------- slew, u_hf_rms
def test_slew_limited_fraction():
    assert m.slew_limited_fraction([]) == 0.0
    assert m.slew_limited_fraction([True, False, False, False]) == 0.25
    assert m.slew_limited_fraction(np.array([0, 4, 0, 0, 0]) & 4) == 0.2     # flag bits: non-zero is slewed
    assert m.slew_limited_fraction(np.ones(7, bool)) == 1.0


@pytest.mark.parametrize("f, amp", [(3000.0, 0.05), (1500.0, 0.2), (9000.0, 1e-3)])
def test_u_hf_rms_of_a_sine_above_1khz_is_its_rms(f, amp):
    u = 4.0 + amp * np.sin(2 * np.pi * f * t + 0.4)
    assert m.u_hf_rms(u, T) == pytest.approx(amp / math.sqrt(2), rel=1e-9)


def test_u_hf_rms_ignores_the_band_below_1khz():
    u = 4.0 + 0.3 * np.sin(2 * np.pi * 300.0 * t) + 0.5 * np.sin(2 * np.pi * 1000.0 * t)   # 1 kHz itself: not above
    assert m.u_hf_rms(u, T) < 1e-12
    u += 0.02 * np.sin(2 * np.pi * 2500.0 * t)
    assert m.u_hf_rms(u, T) == pytest.approx(0.02 / math.sqrt(2), rel=1e-9)
    assert m.u_hf_rms(u, T, f_hz=200.0) == pytest.approx(math.sqrt(0.3 ** 2 + 0.5 ** 2 + 0.02 ** 2) / math.sqrt(2),
                                                         rel=1e-9)
    assert m.u_hf_rms(u[:3], T) == 0.0


def test_u_hf_rms_of_white_noise():
    rng = np.random.default_rng(5)
    u = rng.normal(0, 0.01, N)
    # white noise: its power spreads evenly to 10 kHz, 9/10 of it above 1 kHz
    assert m.u_hf_rms(u, T) == pytest.approx(0.01 * math.sqrt(0.9), rel=0.02)


# ------------------------------------------------------------------------------------- spectrum and basics
def test_amplitude_spectrum_reads_a_sines_amplitude():
    f, a = m.amplitude_spectrum(2.0 + 7.0 * np.sin(2 * np.pi * 250.0 * t), T)
    assert f[np.argmax(a)] == 250.0 and a.max() == pytest.approx(7.0, rel=1e-3)
    assert a[0] < 1e-9                                    # the mean is removed
    assert m.peak_line(7.0 * np.sin(2 * np.pi * 250.0 * t) + 9.0 * np.sin(2 * np.pi * 5.0 * t), T, 10.0) == \
        pytest.approx((250.0, 7.0), rel=1e-3)


def test_e_rms_e_percent_window():
    assert m.e_rms([3.0, -4.0]) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(m.e_rms([]))
    assert m.e_percent(6.25) == pytest.approx(1.0)         # of the paper's 625 nm
    w = m.window(np.array([0.5, 1.0, 2.0, 2.999, 3.0]), 1.0, 3.0)
    assert w.tolist() == [False, True, True, True, False]


def test_non_synchronous_removes_the_periodic_part_and_a_trend():
    e = _tracking_error(10.0) + 0.5 * t / t[-1] * 100
    r = m.non_synchronous(e, T, 0.1)
    assert r.size == N and np.std(r) == pytest.approx(2.0, rel=0.05)      # the noise is left


def test_non_synchronous_on_the_clock_with_a_phase_missed_in_every_period():
    """An edge missed at the same phase of every period (a NaN column when folded): no warning, that phase is 0,
    and the rest is the error minus its periodic part, as without the gap."""
    import warnings
    n_per, periods = 50, 6
    edge = np.arange(n_per * periods)
    keep = edge % n_per != 7
    periodic = np.sin(2 * np.pi * edge / n_per)
    noise = np.random.default_rng(3).normal(0.0, 1.0, edge.size)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = m.non_synchronous((periodic + noise)[keep], 1.0, float(n_per), edge=edge[keep])
    assert r.size == edge.size and np.all(r[~keep] == 0.0) and np.all(np.isfinite(r))
    full = m.non_synchronous(periodic + noise, 1.0, float(n_per))
    assert np.corrcoef(r[keep], full[keep])[0, 1] > 0.99
