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

Loading from the cache: numba refreshes its whole target (imports some 70 more of its modules and
installs every typing and lowering registry: about 0.4 s of CPU) before it looks a function up in the
cache, although a cached kernel (machine code, no NRT) needs none of it. A kernel's cache therefore
skips that refresh (:class:`_LoadingCache`); on a miss numba's compiler refreshes the target itself
before it compiles (``numba.core.compiler.CompilerBase``), so a cold start compiles as before.
"""

import functools
import hashlib
import os
from pathlib import Path

import numba
from numba import njit
from numba.core.caching import FunctionCache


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


class _LoadingCache(FunctionCache):
    """numba's per-function disk cache, without the refresh of the whole target before a load (see above)."""

    def load_overload(self, sig, target_context):
        return self._load_overload(sig, target_context)


_njit = njit(nogil=True, cache=True, _nrt=False)
_njit_inline = njit(nogil=True, cache=True, _nrt=False, inline="always")


def _loading(disp):
    if type(disp._cache) is FunctionCache:         # another numba's cache class: left as it is
        disp._cache.__class__ = _LoadingCache
    return disp


def kernel(fn):
    """Compile ``fn`` as a per-sample kernel (nopython, nogil, cached, no NRT): a numba dispatcher."""
    return _loading(_njit(fn))


def hot_kernel(fn):
    """``kernel``, inlined into its callers by numba (IR level): for the large per-sample kernels the hard loop
    calls every sample, which LLVM leaves as calls. A call passes each array as seven words and checks a status
    on return (docs/performance.md: what a sample costs). The same operations in the same order: the same
    results."""
    return _loading(_njit_inline(fn))
