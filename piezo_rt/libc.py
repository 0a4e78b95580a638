"""This process's C library, loaded once, with ``errno`` (the clock's and the real-time set-up's entry points)."""

from __future__ import annotations

import ctypes
import functools


@functools.lru_cache(maxsize=None)
def libc():
    """The C library as a :class:`ctypes.CDLL` with ``use_errno``.

    ``libc.so.6`` by name (glibc, every Linux NI-DAQmx supports); else what :func:`ctypes.util.find_library`
    finds. Not that first: it runs ``ldconfig -p`` in a subprocess, and a daemon at start forks its whole
    address space for it (twice, measured with strace on a warm start).
    """
    try:
        return ctypes.CDLL("libc.so.6", use_errno=True)
    except OSError:
        from ctypes.util import find_library
        return ctypes.CDLL(find_library("c"), use_errno=True)
