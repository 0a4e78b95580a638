"""Tests of piezo_rt.runtime.clock and ccall: clock_gettime called from compiled code through its address agrees
with time.monotonic_ns (the same CLOCK_MONOTONIC: each reading lies between two of Python's), an absolute
clock_nanosleep into the past returns at once and one into the future not before its deadline, and the
c_function factory refuses argument kinds it does not know. No test asserts on how long anything takes."""

import threading
import time

import numpy as np
import pytest
from numba import njit

from piezo_rt.runtime import ccall, clock, simdaq


def _bi():
    bi = np.zeros(simdaq.BI_SIZE, dtype=np.int64)
    bi[simdaq.BI_FN_GETTIME], bi[simdaq.BI_FN_SLEEP] = clock.addresses()
    return bi


@njit(nogil=True, cache=True)
def _sleep_until(fn_sleep, ts, deadline_ns):
    """Absolute clock_nanosleep on CLOCK_MONOTONIC until deadline_ns; the C return code."""
    ts[0] = deadline_ns // 1000000000
    ts[1] = deadline_ns % 1000000000
    return clock.c_clock_nanosleep(fn_sleep, clock.CLOCK_MONOTONIC, clock.TIMER_ABSTIME, ts.ctypes.data, 0)


def test_addresses_are_libcs():
    get, sleep = clock.addresses()
    assert get and sleep and get != sleep
    assert clock.addresses() == (get, sleep)              # stable within the process


def test_clock_gettime_through_ccall_is_clock_monotonic():
    bi = _bi()
    for _ in range(200):
        before = time.monotonic_ns()
        now = simdaq.now_ns(bi)
        after = time.monotonic_ns()
        assert before <= now <= after                     # the same clock, read between two of Python's readings
    assert bi[simdaq.BI_TS_NSEC] < 1_000_000_000         # a timespec: seconds and nanoseconds in two slots
    assert now == bi[simdaq.BI_TS_SEC] * 1_000_000_000 + bi[simdaq.BI_TS_NSEC]


def test_clock_readings_never_go_back():
    bi = _bi()
    r = np.array([simdaq.now_ns(bi) for _ in range(2000)])
    assert np.all(np.diff(r) >= 0)


def test_absolute_nanosleep_into_the_past_returns_at_once():
    """A deadline 1 s in the past: returns 0 without sleeping. Read as a relative time (TIMER_ABSTIME lost) the
    same timespec would sleep for the machine's uptime; the join is only a guard against that hang."""
    fn = clock.addresses()[1]
    ts = np.zeros(2, dtype=np.int64)
    out = {}

    def run():
        deadline = time.monotonic_ns() - 1_000_000_000
        out["rc"] = [_sleep_until(fn, ts, deadline) for _ in range(100)]
        out["after"] = time.monotonic_ns()
        out["deadline"] = deadline

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(timeout=60.0)
    assert not th.is_alive(), "clock_nanosleep with a past absolute deadline did not return"
    assert out["rc"] == [0] * 100
    # a relative sleep of that timespec would end at after + deadline: far beyond where we are
    assert out["after"] < 2 * out["deadline"] + 1_000_000_000


def test_absolute_nanosleep_into_the_future_returns_after_its_deadline():
    fn = clock.addresses()[1]
    ts = np.zeros(2, dtype=np.int64)
    for _ in range(3):
        deadline = time.monotonic_ns() + 2_000_000             # 2 ms ahead
        assert _sleep_until(fn, ts, deadline) == 0
        # an order, not a duration: jitter only wakes it later; a sleep that returned early would fail
        assert time.monotonic_ns() >= deadline


def test_c_function_refuses_unknown_argument_kinds():
    with pytest.raises(ValueError, match="argument kinds"):
        ccall.c_function(("i32", "u64"))
    assert ccall.c_function(("i32", "ptr"), "int f(int, void *)").__doc__ == "int f(int, void *)"
