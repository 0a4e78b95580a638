"""The decorator of every per-sample kernel, and where their machine code is cached.

``kernel`` compiles with numba in nopython mode, without the GIL, cached on
disk, and without numba's runtime (NRT). Without the runtime a kernel cannot
allocate — an allocation fails to compile, so "allocation-free" is enforced —
and arrays are passed without reference counting: with it, every call of a
kernel increments and decrements each array argument's reference count with
atomic instructions (measured 26 ns against 2.3 ns for a two-array kernel).
``_nrt`` is a numba compile option (``numba.core.options``); the test suite
compiles every kernel with it.

Cache: numba keys a cached function on its own source file only, so a kernel
that inlines kernels from other modules (the hard loop inlines the backends,
the controller, the stage) would keep stale machine code after one of those
modules changed. The cache directory is therefore keyed on a hash of all of
this package's sources: ``$NUMBA_CACHE_DIR/piezo_rt-<hash>`` (default base
``$XDG_CACHE_HOME/piezo_rt/numba``, i.e. ``~/.cache/piezo_rt/numba``).
"""

import functools
import hashlib
import os
from pathlib import Path

import numba
from numba import njit


@functools.lru_cache(maxsize=None)
def _source_hash():
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for p in sorted(here.rglob("*.py")):
        h.update(p.relative_to(here).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def cache_dir():
    """The numba cache directory of this build of piezo_rt."""
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "piezo_rt", "numba")
    return os.path.join(base, f"piezo_rt-{_source_hash()}")


numba.config.CACHE_DIR = cache_dir()

kernel = njit(nogil=True, cache=True, _nrt=False)

hot_kernel = njit(nogil=True, cache=True, _nrt=False, inline="always")
"""``kernel``, inlined into its callers by numba (IR level): for the large per-sample kernels the hard loop calls
every sample, which LLVM leaves as calls. A call passes each array as seven words and checks a status on return
(docs/performance.md: what a sample costs). The same operations in the same order: the same results."""
