"""CLOCK_MONOTONIC from compiled code: ``clock_gettime`` and absolute ``clock_nanosleep``.

The libc entry points are reached through their addresses, kept as data in an
int64 state vector (:mod:`piezo_rt.runtime.ccall`). One clock is used
throughout: CLOCK_MONOTONIC.
"""

from __future__ import annotations

import ctypes

from ..libc import libc
from .ccall import c_function

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1

_libc = libc()


def addresses():
    """``(clock_gettime, clock_nanosleep)`` addresses in this process."""
    return (ctypes.cast(_libc.clock_gettime, ctypes.c_void_p).value,
            ctypes.cast(_libc.clock_nanosleep, ctypes.c_void_p).value)


c_clock_gettime = c_function(("i32", "ptr"), "int clock_gettime(clockid_t, struct timespec *)")
c_clock_nanosleep = c_function(("i32", "i32", "ptr", "ptr"),
                               "int clock_nanosleep(clockid_t, int flags, const struct timespec *, struct timespec *)")
