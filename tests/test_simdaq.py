"""Tests of piezo_rt.runtime.simdaq, the simulated backend's kernels: the virtual clock (one stage period per
wait), the real-time clock's late/missed edges (HWTSP: the clock keeps running, the stage advances with the
output held), the AO timing, and each fault drill (nan@N, range@N, missed@N:M, stalls@N:M:P:K) and its parser."""

import time
from pathlib import Path

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.plant import stage as stg
from piezo_rt.runtime import simdaq as sd
from piezo_rt.runtime.layout import IO_EDGE_NS, IO_LATE, IO_STATUS
from plain import PLAIN  # noqa: E402 (tests/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
BASE = C.replace(PLAIN, **{"daq.clock": "virtual"})
T = BASE.period_s


def _open(faults="", **over):
    be = sd.SimBackend(C.replace(BASE, **over) if over else BASE, faults=faults)
    kind, bi, bf = be.open()
    return be, bi, bf


def _stage(bf):
    return bf[sd.BF_S:sd.BF_SIZE]


def _cycles(bi, bf, n, u=0.0):
    """n cycles of the loop's protocol writing u; (volts read, IO_LATE) per cycle."""
    out = []
    for _ in range(n):
        assert sd.sim_wait(bi, bf) == 0
        late = int(bi[IO_LATE])
        out.append((sd.sim_read(bi, bf), late))
        assert bi[IO_STATUS] == 0
        assert sd.sim_write(bi, bf, u) == 0
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


# ------------------------------------------------------------------------------------- fault parser
def test_parse_faults():
    assert sd.parse_faults("") == {} and sd.parse_faults(None) == {}
    assert sd.parse_faults("nan@5, range@7") == {"nan": 5, "range": 7}
    assert sd.parse_faults("missed@10:3") == {"stalls": (10, 3, 1, 1)}
    assert sd.parse_faults("stalls@100:4:50:3") == {"stalls": (100, 4, 50, 3)}


@pytest.mark.parametrize("bad", ["nan", "nan@x", "late@3", "missed@3", "missed@3:x", "stalls@1:2:0:3",
                                 "stalls@1:-2:5:3", "stalls@1:2:5", "range@1@2"])
def test_parse_faults_refuses_with_the_item(bad):
    with pytest.raises(ValueError, match="PIEZO_RT_SIM_FAULTS") as ei:
        sd.parse_faults(f"nan@1,{bad}")
    assert repr(bad) in str(ei.value)


def test_faults_default_from_the_environment(monkeypatch):
    monkeypatch.setenv("PIEZO_RT_SIM_FAULTS", "nan@2")
    assert sd.SimBackend(BASE).faults == {"nan": 2}
    assert sd.SimBackend(BASE, faults="").faults == {}       # an explicit argument wins


# ------------------------------------------------------------------------------------- virtual clock
def test_virtual_clock_one_period_per_wait_never_late():
    be, bi, bf = _open()
    v, late = _cycles(bi, bf, 50)
    assert not late.any() and bi[sd.BI_CYCLE] == 50 and bi[sd.BI_MISSED] == 0
    assert _stage(bf)[stg.S_T_S] == pytest.approx(50 * T, rel=1e-12)
    assert bi[IO_EDGE_NS] == 0                                # no clock edge time known


def test_write_is_active_from_the_next_edge_and_open_resets():
    be, bi, bf = _open()
    _cycles(bi, bf, 3)
    sd.sim_write(bi, bf, 1.234)
    s = _stage(bf)
    assert s[stg.S_AO_PENDING_V] == pytest.approx(1.234, abs=2 * 20 / 2 ** 16) and s[stg.S_AO_ACTIVE_V] == 0.0
    assert be.last_output_v == s[stg.S_AO_PENDING_V]
    sd.sim_wait(bi, bf)
    assert s[stg.S_AO_ACTIVE_V] == s[stg.S_AO_PENDING_V]
    be.write_zero_on_demand()
    assert be.last_output_v == 0.0
    be.open()
    assert bi[sd.BI_CYCLE] == 0 and _stage(bf)[stg.S_T_S] == 0.0 and be.last_output_v == 0.0


# ------------------------------------------------------------------------------------- drills
def test_nan_drill_reads_nan_in_that_cycle_only():
    be, bi, bf = _open("nan@7")
    v, _ = _cycles(bi, bf, 12)
    assert np.isnan(v[7]) and np.isfinite(np.delete(v, 7)).all()


def test_range_drill_reads_11v_from_that_cycle_on():
    be, bi, bf = _open("range@4")
    v, _ = _cycles(bi, bf, 10)
    assert np.all(v[4:] == 11.0) and np.all(np.abs(v[:4]) < 1.0)


def test_missed_drill_stalls_the_clock_with_the_output_held():
    m = 6
    be, bi, bf = _open(f"missed@5:{m}")
    tw, tbi, tbf = _open()                                    # the twin: no drill
    v, late = _cycles(bi, bf, 10, u=0.5)
    assert late.tolist() == [0] * 5 + [1 + m] + [0] * 4       # late, with m edges missed
    assert bi[sd.BI_MISSED] == m and bi[sd.BI_CYCLE] == 10
    assert _stage(bf)[stg.S_T_S] == pytest.approx((10 + m) * T, rel=1e-12)
    # the twin, given the m extra edges with the output held, reads what the stalled stage read
    tv, _ = _cycles(tbi, tbf, 5, u=0.5)
    _cycles(tbi, tbf, m, u=0.5)
    tv2, _ = _cycles(tbi, tbf, 5, u=0.5)
    np.testing.assert_array_equal(v[:5], tv)
    np.testing.assert_array_equal(v[5:], tv2)


def test_stalls_drill_repeats():
    be, bi, bf = _open("stalls@3:2:4:3")
    _, late = _cycles(bi, bf, 20)
    expected = np.zeros(20, dtype=int)
    expected[[3, 7, 11]] = 3                                  # K = 3 stalls of M = 2 edges, every P = 4 cycles
    np.testing.assert_array_equal(late, expected)
    assert bi[sd.BI_MISSED] == 6
    assert _stage(bf)[stg.S_T_S] == pytest.approx(26 * T, rel=1e-12)


def test_stall_of_zero_edges_is_a_late_cycle():
    be, bi, bf = _open("stalls@2:0:1:1")
    _, late = _cycles(bi, bf, 5)
    assert late.tolist() == [0, 0, 1, 0, 0] and bi[sd.BI_MISSED] == 0


# ------------------------------------------------------------------------------------- real-time clock
def _realtime(wait_mode, period_ns=1_000_000_000):
    """A real-time backend with a 1 s period (so a call's own duration never crosses an edge)."""
    be, bi, bf = _open(**{"daq.clock": "realtime", "daq.wait_mode": wait_mode})
    assert bi[sd.BI_CLOCK] == sd.CLOCK_REALTIME and bi[sd.BI_POLL] == (wait_mode == "poll")
    bi[sd.BI_PERIOD_NS] = period_ns
    return be, bi, bf


@pytest.mark.parametrize("wait_mode", ["poll", "wait_for_interrupt"])
def test_realtime_late_cycle_counts_the_edges_that_passed(wait_mode):
    be, bi, bf = _realtime(wait_mode)
    P = bi[sd.BI_PERIOD_NS]
    be.start_clock()
    bi[sd.BI_DEADLINE_NS] -= int(10.5 * P)                   # as if the loop had been away for 10.5 periods
    start = bi[sd.BI_DEADLINE_NS]
    assert sd.sim_wait(bi, bf) == 0
    # the next edge was 9.5 periods ago, 9 more passed since: late, 9 missed, the deadline on the last edge
    assert bi[IO_LATE] == 10 and bi[sd.BI_MISSED] == 9
    assert bi[sd.BI_DEADLINE_NS] == start + 10 * P == bi[IO_EDGE_NS]
    assert bi[IO_EDGE_NS] <= time.monotonic_ns()     # an order, not a duration: the edge is not in the future
    assert _stage(bf)[stg.S_T_S] == pytest.approx(10 * T, rel=1e-12)    # the stage went through every edge


@pytest.mark.parametrize("wait_mode", ["poll", "wait_for_interrupt"])
def test_realtime_on_time_cycle_waits_for_its_edge(wait_mode):
    be, bi, bf = _realtime(wait_mode)
    P = bi[sd.BI_PERIOD_NS]
    be.start_clock()
    bi[sd.BI_DEADLINE_NS] -= P - 2_000_000                   # the next edge 2 ms from now
    edge = bi[sd.BI_DEADLINE_NS] + P
    assert sd.sim_wait(bi, bf) == 0
    assert time.monotonic_ns() >= edge                        # not before the edge
    assert bi[IO_LATE] == 0 and bi[IO_EDGE_NS] == edge == bi[sd.BI_DEADLINE_NS]
    assert _stage(bf)[stg.S_T_S] == pytest.approx(T, rel=1e-12)


def test_realtime_stall_drill_adds_to_the_clocks_lateness():
    be, bi, bf = _open("missed@0:4", **{"daq.clock": "realtime", "daq.wait_mode": "poll"})
    bi[sd.BI_PERIOD_NS] = 1_000_000_000
    be.start_clock()
    bi[sd.BI_DEADLINE_NS] -= int(2.5 * bi[sd.BI_PERIOD_NS])  # late by itself: 1 + 1 edge missed
    sd.sim_wait(bi, bf)
    assert bi[IO_LATE] == 2 + 4 and bi[sd.BI_MISSED] == 1 + 4
