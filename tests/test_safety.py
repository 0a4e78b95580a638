"""Tests of piezo_rt.control.safety, kernel by kernel: each trip of check_input (NaN, sensor range, late in a
row, late per second with its one-second window), limit_output (clamp, slew, the flags, SS_SAT_DIR),
check_motion (following error: the envelope of |e|; oscillation: the high-passed command's exponentially
windowed mean square, and the error's above 100 Hz beyond what the reference's explains; chatter), and the
ramp to 0 V (ramp_step's two branches, ramp_toward_zero)."""

import math

import numpy as np
import pytest

from piezo_rt import metrics
from piezo_rt.control import filters, safety
from piezo_rt.control import layout as L

T = 1 / 20000.0


def _lp(period_s=T, **over):
    """A loop-parameter vector with plain values; ``over`` by LP_* name without the prefix (``max_late_row=3``)."""
    lp = np.zeros(L.LP_SIZE)
    lp[L.LP_T_S] = period_s
    lp[L.LP_LAW] = L.LAW_BOUNDARY_LAYER
    lp[L.LP_U_MIN_V], lp[L.LP_U_MAX_V], lp[L.LP_SLEW_V] = -1.0, 10.0, 0.1
    lp[L.LP_SENSOR_MIN_V], lp[L.LP_SENSOR_MAX_V] = -1.0, 9.99
    lp[L.LP_MAX_LATE_ROW], lp[L.LP_MAX_LATE_PER_S] = 1e9, 1e9
    lp[L.LP_MAX_ERROR_NM], lp[L.LP_MAX_ERROR_SAMPLES] = 1e4, 100.0
    lp[L.LP_UHF_MAX_MS], lp[L.LP_UHF_DECAY] = 0.1 ** 2, math.exp(-period_s / 0.02)
    lp[L.LP_MAX_ERROR_GAP] = round(0.005 / period_s)             # the envelope holds 5 ms (half a period at 100 Hz)
    lp[L.LP_EHF_MAX_MS], lp[L.LP_CHATTER_MS] = 500.0 ** 2, 0.05 ** 2
    for k, v in over.items():
        lp[getattr(L, "LP_" + k.upper())] = v
    return lp


def _od(period_s=T):
    od = np.zeros(L.OD_SIZE)
    od[L.OD_HP:L.OD_HP + L.BQ_SIZE] = filters.highpass(filters.U_HF_HZ, period_s)
    od[L.OD_HP_E:L.OD_HP_E + L.BQ_SIZE] = filters.highpass(metrics.E_HF_HZ, period_s)
    return od


# ------------------------------------------------------------------------------------- check_input
def test_new_state_opens_a_one_second_window():
    for period in (T, 1e-3, 1 / 3000.0):
        ss = safety.new_state(_lp(period))
        assert ss[L.SS_WINDOW_LEFT] == round(1 / period)
        assert ss[L.SS_LATE_ROW] == ss[L.SS_LATE_WINDOW] == ss[L.SS_SAT_DIR] == 0.0


@pytest.mark.parametrize("ai, trip", [(0.0, L.TRIP_NONE), (5.0, L.TRIP_NONE), (-1.0, L.TRIP_NONE),
                                      (9.99, L.TRIP_NONE), (-1.0001, L.TRIP_SENSOR_RANGE),
                                      (9.9901, L.TRIP_SENSOR_RANGE), (11.0, L.TRIP_SENSOR_RANGE),
                                      (-math.inf, L.TRIP_SENSOR_RANGE), (math.inf, L.TRIP_SENSOR_RANGE),
                                      (math.nan, L.TRIP_NAN)])
def test_check_input_nan_and_sensor_range(ai, trip):
    lp = _lp()
    assert safety.check_input(lp, safety.new_state(lp), ai, 0) == trip


def test_late_in_row_trips_at_the_limit_and_an_on_time_sample_resets_it():
    lp = _lp(max_late_row=5)
    ss = safety.new_state(lp)
    assert [safety.check_input(lp, ss, 0.0, 1) for _ in range(4)] == [L.TRIP_NONE] * 4
    assert ss[L.SS_LATE_ROW] == 4
    assert safety.check_input(lp, ss, 0.0, 0) == L.TRIP_NONE and ss[L.SS_LATE_ROW] == 0
    assert [safety.check_input(lp, ss, 0.0, 1) for _ in range(5)] == [L.TRIP_NONE] * 4 + [L.TRIP_LATE_ROW]


def test_late_in_row_counts_missed_edges():
    lp = _lp(max_late_row=5)
    ss = safety.new_state(lp)
    assert safety.check_input(lp, ss, 0.0, 3) == L.TRIP_NONE        # a late cycle with 2 edges missed
    assert safety.check_input(lp, ss, 0.0, 2) == L.TRIP_LATE_ROW    # 3 + 2 = 5
    ss = safety.new_state(lp)
    assert safety.check_input(lp, ss, 0.0, 5) == L.TRIP_LATE_ROW    # one stall of 4 missed edges


def test_late_trips_come_before_the_input_checks():
    lp = _lp(max_late_row=1)
    assert safety.check_input(lp, safety.new_state(lp), math.nan, 1) == L.TRIP_LATE_ROW


def test_late_per_second_trips_within_one_window():
    lp = _lp(1e-3, max_late_per_s=10)                  # a window of 1000 edges
    ss = safety.new_state(lp)
    trips = [safety.check_input(lp, ss, 0.0, 1 if k % 50 == 0 else 0) for k in range(1000)]
    first = trips.index(L.TRIP_LATE_RATE)
    assert first == 9 * 50 and set(trips[:first]) == {L.TRIP_NONE}   # the 10th late sample, at edge 450


def test_late_per_second_forgets_at_the_end_of_the_window():
    lp = _lp(1e-3, max_late_per_s=10)
    ss = safety.new_state(lp)
    # 9 late samples early in each of three windows: never 10 in one
    late = np.zeros(3000, dtype=int)
    for w in range(3):
        late[w * 1000 + 100:w * 1000 + 109] = 1
    assert all(safety.check_input(lp, ss, 0.0, int(x)) == L.TRIP_NONE for x in late)


def test_late_per_second_a_stall_counts_its_edges():
    lp = _lp(1e-3, max_late_per_s=10)
    ss = safety.new_state(lp)
    assert safety.check_input(lp, ss, 0.0, 4) == L.TRIP_NONE
    assert safety.check_input(lp, ss, 0.0, 0) == L.TRIP_NONE
    assert safety.check_input(lp, ss, 0.0, 6) == L.TRIP_LATE_RATE    # 4 + 6 in the same second


@pytest.mark.parametrize("pos", [998, 999])
def test_late_per_second_a_late_sample_closing_the_window_still_counts(pos):
    lp = _lp(1e-3, max_late_per_s=1)
    ss = safety.new_state(lp)
    trips = [safety.check_input(lp, ss, 0.0, 1 if k == pos else 0) for k in range(pos + 1)]
    assert trips[pos] == L.TRIP_LATE_RATE


def test_late_per_second_window_is_one_second_of_clock_edges():
    lp = _lp(1e-3, max_late_per_s=10)
    ss = safety.new_state(lp)
    late = np.zeros(1000, dtype=int)
    late[:9] = 1
    late[991:] = 1          # 18 late samples, every one of them among the first 1000 edges
    trips = [safety.check_input(lp, ss, 0.0, int(x)) for x in late]
    assert L.TRIP_LATE_RATE in trips


# ------------------------------------------------------------------------------------- limit_output
@pytest.mark.parametrize("u, u_prev, out, flags, held", [
    (5.0, 5.05, 5.0, 0, 0.0),                                          # inside everything
    (12.0, 9.95, 10.0, L.FLAG_CLAMPED, 1.0),                           # clamp from above, within slew
    (-3.0, -0.95, -1.0, L.FLAG_CLAMPED, -1.0),                         # clamp from below
    (5.0, 4.0, 4.1, L.FLAG_SLEW, 1.0),                                 # slew up
    (3.0, 4.0, 3.9, L.FLAG_SLEW, -1.0),                                # slew down
    (12.0, 9.0, 9.1, L.FLAG_CLAMPED | L.FLAG_SLEW, 1.0),               # both, same way
    (-3.0, 2.0, 1.9, L.FLAG_CLAMPED | L.FLAG_SLEW, -1.0),
    (4.1, 4.0, 4.1, 0, 0.0),                                           # exactly one slew step: not limited
    (10.0, 9.95, 10.0, 0, 0.0),                                        # exactly at the limit: not clamped
])
def test_limit_output(u, u_prev, out, flags, held):
    lp = _lp()
    ss = safety.new_state(lp)
    ss[L.SS_FLAGS], ss[L.SS_SAT_DIR] = 99.0, 7.0                        # stale values are overwritten
    assert safety.limit_output(lp, ss, u, u_prev) == pytest.approx(out, abs=1e-15)
    assert ss[L.SS_FLAGS] == flags and ss[L.SS_SAT_DIR] == held


def test_limit_output_slew_walks_down_to_a_tightened_limit():
    """After safety.u_max_v is lowered below the output, the output walks down at the slew rate."""
    lp = _lp(u_max_v=5.0)
    ss = safety.new_state(lp)
    u, outs = 8.0, []
    for _ in range(40):
        u = safety.limit_output(lp, ss, 9.0, u)
        outs.append(u)
    np.testing.assert_allclose(outs[:29], 8.0 - 0.1 * np.arange(1, 30), atol=1e-12)
    assert outs[-1] == 5.0 and ss[L.SS_FLAGS] == L.FLAG_CLAMPED and ss[L.SS_SAT_DIR] == 1.0


# ------------------------------------------------------------------------------------- check_motion
def test_following_error_with_a_one_sample_hold_is_a_run_in_a_row():
    lp, od = _lp(max_error_nm=100.0, max_error_samples=5, max_error_gap=1, ehf_max_ms=1e30), _od()
    ss = safety.new_state(lp)
    seq = [101.0, -101.0, 150.0, 1e5] + [100.0] + [-100.5] * 4     # |e| = 100 is not above the limit: resets
    assert [safety.check_motion(lp, od, ss, e, 0.0, 0.0) for e in seq] == [L.TRIP_NONE] * 9
    assert safety.check_motion(lp, od, ss, 100.5, 0.0, 0.0) == L.TRIP_FOLLOWING
    assert ss[L.SS_ERR_RUN] == 5


def test_following_error_envelope_bridges_the_gaps_between_peaks():
    """An error over the limit only near its peaks, every 40 samples (a 250 Hz oscillation's half period),
    trips once the peaks span max_error_samples (a gap of 50 samples is bridged); peaks further apart do not."""
    lp, od = _lp(max_error_nm=100.0, max_error_samples=100, max_error_gap=50, ehf_max_ms=1e30), _od()
    for spacing, trips_at in ((40, 120), (49, 99), (51, 102), (60, None), (200, None)):
        ss = safety.new_state(lp)
        got = None
        for k in range(1000):
            e = 150.0 if k % spacing in (0, 1) else 10.0     # two samples over the limit per "peak"
            if safety.check_motion(lp, od, ss, e, 0.0, 0.0) == L.TRIP_FOLLOWING:
                got = k
                break
        assert got == trips_at, spacing
    # one transient over the limit for fewer samples than max_error_samples, then ringing below it: no trip
    ss = safety.new_state(lp)
    seq = [1e4] * 99 + [50.0 * math.cos(0.3 * k) for k in range(2000)]
    assert all(safety.check_motion(lp, od, ss, e, 0.0, 0.0) == L.TRIP_NONE for e in seq)
    assert ss[L.SS_ERR_RUN] == 0.0


def test_following_error_is_off_in_open_loop():
    lp, od = _lp(max_error_nm=100.0, max_error_samples=2, law=L.LAW_OPEN_LOOP), _od()
    ss = safety.new_state(lp)
    assert all(safety.check_motion(lp, od, ss, 1e6, 0.0, 0.0) == L.TRIP_NONE for _ in range(50))


def _error_sine(lp, od, amp_nm, f_hz, n, yr_amp_nm=0.0, period_s=T):
    ss = safety.new_state(lp)
    trips, ms = [], []
    for k in range(n):
        s = math.sin(2 * math.pi * f_hz * k * period_s)
        trips.append(safety.check_motion(lp, od, ss, amp_nm * s, 0.0, yr_amp_nm * s))
        ms.append(safety.e_hf_ms(ss))
    return np.array(trips), np.array(ms)


def test_error_oscillation_is_the_high_passed_error_and_trips_at_its_limit():
    lp, od = _lp(max_error_nm=1e7), _od()
    h = abs(filters.response(filters.highpass(metrics.E_HF_HZ, T), 350.0, T))
    trips, ms = _error_sine(_lp(max_error_nm=1e7, ehf_max_ms=1e30), od, 400.0, 350.0, 8000)
    np.testing.assert_allclose(ms[-400:], (400.0 * h) ** 2 / 2, rtol=0.02)   # below the limit: 283 nm rms
    assert not trips.any()
    trips, ms = _error_sine(lp, od, 1000.0, 350.0, 4000)                      # 707 nm rms: 2 x the limit's ms
    k = int(np.argmax(trips == L.TRIP_ERROR_OSCILLATION))
    assert trips[k] == L.TRIP_ERROR_OSCILLATION and not trips[:k].any()
    assert k == pytest.approx(math.log(2) * 0.02 / T, rel=0.1)              # (1 - a^k) 2 limit = limit


def test_error_oscillation_explained_by_the_reference_does_not_trip():
    lp, od = _lp(max_error_nm=1e7), _od()
    # the same 1 µm at 350 Hz in the error, with the reference moving 0.5 µm there: within 4 x, explained
    trips, ms = _error_sine(lp, od, 1000.0, 350.0, 8000, yr_amp_nm=500.0)
    assert not trips.any() and ms.max() < 1.0
    # the reference's 0.2 µm explains 0.8 µm at most: the remaining 0.6 µm, 425 nm rms, is judged
    h = abs(filters.response(filters.highpass(metrics.E_HF_HZ, T), 350.0, T))
    trips, ms = _error_sine(_lp(max_error_nm=1e7, ehf_max_ms=1e30), od, 1000.0, 350.0, 8000, yr_amp_nm=200.0)
    assert ms[-400:].mean() == pytest.approx(h ** 2 * (1000.0 ** 2 - 16 * 200.0 ** 2) / 2, rel=0.02)
    # a slow error is not an oscillation: 20 µm at 10 Hz passes the 100 Hz high-pass at -40 dB
    trips, ms = _error_sine(lp, od, 2e4, 10.0, 8000)
    assert not trips.any()
    # nor is anything in open loop
    trips, ms = _error_sine(_lp(max_error_nm=1e7, law=L.LAW_OPEN_LOOP), od, 1e5, 350.0, 4000)
    assert not trips.any()


def test_chatter_is_counted_between_half_the_limit_and_the_limit_and_trips_when_set():
    f = 5000.0
    h = abs(filters.response(filters.highpass(1000.0, T), f, T))
    amp = 0.07 * math.sqrt(2) / h                               # 0.07 V rms above 1 kHz: over 0.05, under 0.1
    for chatter_samples, trip_k in ((0.0, None), (3000.0, "run")):
        lp, od = _lp(chatter_samples=chatter_samples), _od()
        ss = safety.new_state(lp)
        trips = []
        for k in range(8000):
            trips.append(safety.check_motion(lp, od, ss, 0.0, amp * math.sin(2 * math.pi * f * k * T), 0.0))
            if trips[-1]:
                break
        trips = np.array(trips)
        if trip_k is None:
            assert not trips.any() and ss[L.SS_CHATTER_RUN] > 7000    # above half the limit after ~0.7 window
            assert ss[L.SS_UHF_MS] < lp[L.LP_UHF_MAX_MS]
        else:
            assert trips[-1] == L.TRIP_CHATTER and ss[L.SS_CHATTER_RUN] == 3000
            assert not trips[:-1].any()
    # a quiet command resets the count
    lp, od = _lp(), _od()
    ss = safety.new_state(lp)
    ss[L.SS_CHATTER_RUN] = 100.0
    safety.check_motion(lp, od, ss, 0.0, 0.0, 0.0)
    assert ss[L.SS_CHATTER_RUN] == 0.0


def _sine_ms(lp, od, amp, f_hz, n, period_s=T):
    ss = safety.new_state(lp)
    trips, ms = [], []
    for k in range(n):
        trips.append(safety.check_motion(lp, od, ss, 0.0, amp * math.sin(2 * math.pi * f_hz * k * period_s), 0.0))
        ms.append(ss[L.SS_UHF_MS])
    return np.array(trips), np.array(ms)


def test_oscillation_mean_square_is_the_high_passed_sines():
    lp, od = _lp(uhf_max_ms=1e9), _od()
    f = 5000.0
    h = abs(filters.response(filters.highpass(1000.0, T), f, T))
    trips, ms = _sine_ms(lp, od, 0.2, f, 8000)
    # the exponential window (20 ms = 400 samples) of (0.2 |H| sin)^2: its mean, and a ripple of a 1e-3
    np.testing.assert_allclose(ms[-400:], 0.2 ** 2 * h ** 2 / 2, rtol=3e-3)
    assert not trips.any()


def test_oscillation_trips_when_the_windowed_rms_crosses_the_limit():
    lp, od = _lp(), _od()                                       # 0.1 V rms over 20 ms
    f = 5000.0
    h = abs(filters.response(filters.highpass(1000.0, T), f, T))
    amp = 0.2 / h                                               # rms above 1 kHz: 0.2/√2 = 0.141 V, ms = 2 × limit
    trips, ms = _sine_ms(lp, od, amp, f, 1000)
    k = int(np.argmax(trips == L.TRIP_OSCILLATION))
    assert trips[k] == L.TRIP_OSCILLATION and not trips[:k].any()
    # ms_k ≈ (1 - a^k) · 2 · limit: crosses the limit at k = ln 2 · window / T = 277 samples
    assert k == pytest.approx(math.log(2) * 0.02 / T, rel=0.03)


def test_oscillation_does_not_trip_below_the_limit_or_on_a_slow_command():
    lp, od = _lp(), _od()
    f = 5000.0
    h = abs(filters.response(filters.highpass(1000.0, T), f, T))
    trips, ms = _sine_ms(lp, od, 0.1 / h, f, 4000)              # ms = limit / 2
    assert not trips.any() and ms.max() < 0.1 ** 2
    trips, ms = _sine_ms(lp, od, 5.0, 10.0, 8000)               # 5 V at 10 Hz: 0.35 mV rms above 1 kHz
    h10 = abs(filters.response(filters.highpass(1000.0, T), 10.0, T))
    assert not trips.any() and ms.max() < 0.1 ** 2 / 1000
    # over the last 10 Hz period (longer than the 20 ms window): mean (5 |H|)^2 / 2, peak below (5 |H|)^2
    assert ms[-2000:].mean() == pytest.approx((5.0 * h10) ** 2 / 2, rel=0.02)
    assert ms[-2000:].max() <= (5.0 * h10) ** 2


# ------------------------------------------------------------------------------------- ramp
def _ramp(u0, step, limit=100000):
    out, u = [], u0
    while u != 0.0 and len(out) < limit:
        u = safety.ramp_toward_zero(u, step)
        out.append(u)
    return np.array(out)


@pytest.mark.parametrize("u0", [3.7, -0.8, 10.0, 1e-6])
@pytest.mark.parametrize("n", [1000.0, 2.0, 2.5, 37.3])
def test_ramp_reaches_zero_in_ramp_down_s(u0, n):
    lp = _lp(ramp_samples=n)
    step = safety.ramp_step(lp, u0)
    out = _ramp(u0, step)
    assert len(out) == math.ceil(n) and out[-1] == 0.0          # exactly ramp_down_s / T samples, rounded up
    d = np.diff(np.concatenate([[u0], out]))
    assert np.all(np.abs(d) <= abs(u0) / n + 1e-9)              # never faster than the configured rate
    assert np.all(np.sign(out[:-1]) == np.sign(u0))             # never crosses 0 V


def test_ramp_of_a_tiny_output_is_not_longer():
    # the step's 1e-12 V guard against rounding shortens a ramp from nanovolts, never lengthens one
    assert len(_ramp(1e-9, safety.ramp_step(_lp(ramp_samples=1000.0), 1e-9))) == 501


@pytest.mark.parametrize("n", [1.0, 0.5, 0.2, 0.0])
@pytest.mark.parametrize("u0", [3.7, -0.8, 0.0])
def test_ramp_short_branch_below_one_sample_goes_to_zero_at_once(n, u0):
    """ramp_down_s of at most one sample (LP_RAMP_SAMPLES <= 1, including 0): the first ramp sample is 0 V."""
    step = safety.ramp_step(_lp(ramp_samples=n), u0)
    assert step > abs(u0)
    assert safety.ramp_toward_zero(u0, step) == 0.0


def test_ramp_samples_from_the_config():
    from pathlib import Path
    from piezo_rt import config as C
    from piezo_rt.control import controller as ctl
    cfg = C.load(Path(__file__).resolve().parents[1] / "configs" / "sim.yaml")
    assert ctl.loop_params(cfg)[L.LP_RAMP_SAMPLES] == pytest.approx(0.05 * 20000)
    lp = ctl.loop_params(C.replace(cfg, **{"safety.max_chatter_s": 0.3, "safety.max_e_hf_rms_nm": 700.0}))
    assert lp[L.LP_MAX_ERROR_GAP] == 100 and lp[L.LP_CHATTER_SAMPLES] == 6000       # 5 ms, 0.3 s at 20 kHz
    assert lp[L.LP_EHF_MAX_MS] == 700.0 ** 2 and lp[L.LP_CHATTER_MS] == pytest.approx(0.05 ** 2)
    assert ctl.loop_params(cfg)[L.LP_CHATTER_SAMPLES] == 0.0                         # default: no chatter trip
    short = C.replace(cfg, **{"safety.ramp_down_s": 0.2 * cfg.period_s})
    lp = ctl.loop_params(short)
    assert lp[L.LP_RAMP_SAMPLES] == pytest.approx(0.2)
    assert safety.ramp_toward_zero(2.0, safety.ramp_step(lp, 2.0)) == 0.0


def test_ramp_toward_zero_steps():
    assert safety.ramp_toward_zero(1.0, 0.3) == pytest.approx(0.7)
    assert safety.ramp_toward_zero(-1.0, 0.3) == pytest.approx(-0.7)
    assert safety.ramp_toward_zero(0.3, 0.3) == 0.0
    assert safety.ramp_toward_zero(-0.3, 0.3) == 0.0
    assert safety.ramp_toward_zero(0.0, 0.3) == 0.0
