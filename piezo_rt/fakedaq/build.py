"""Build and load the fake NI-DAQmx driver (``libnidaqmx.so.1``) used in CI and benchmarks.

The fake is a small C library (``fake_nidaqmx.c`` next to this file) exporting the
subset of the NI-DAQmx C API that the unmodified ``nidaqmx`` package (1.7.0) and
:mod:`piezo_rt.runtime.daqmx` call, plus a few ``FakeDAQmx_*`` functions to attach a
simulated plant and inspect the AO history and the trigger line's edges (:func:`do_edges`).

How ``nidaqmx`` finds it (verified against nidaqmx 1.7.0 ``nidaqmx/_lib.py`` and
CPython 3.11 ``ctypes/util.py``): on Linux ``DaqLibImporter._import_lib`` calls
``ctypes.util.find_library("nidaqmx")`` the first time a library attribute is
used, and stores the result in the module-level ``lib_importer`` for the life of
the process. ``find_library`` tries ``ldconfig -p`` first, then ``gcc -Wl,-t``
(which honours ``LIBRARY_PATH``, not ``LD_LIBRARY_PATH``), then ``ld -t -L<dir>``
for every directory of ``os.environ["LD_LIBRARY_PATH"]`` *read at call time*;
``ld -lnidaqmx`` needs a file called ``libnidaqmx.so`` (the symlink) and the
result is mapped to its SONAME with ``objdump -p``. The library is then opened with
``dlopen("libnidaqmx.so.1")``. glibc's ``dlopen`` only honours the
``LD_LIBRARY_PATH`` that was set when the process started, but it returns an
already-loaded object whose SONAME matches. Hence:

* subprocesses: set ``LD_LIBRARY_PATH`` in their environment (:func:`fake_env`);
* in-process: :func:`load_in_process` preloads the library by its full path and
  prepends its directory to ``os.environ["LD_LIBRARY_PATH"]`` before ``nidaqmx``
  loads a library for the first time. If ``nidaqmx`` already holds a library,
  the process cannot switch (it raises ``RuntimeError``).
"""

from __future__ import annotations

import ctypes
import logging
import os
import shutil
import subprocess
from pathlib import Path

_log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("fake_nidaqmx.c")
#: The driver's own stage (``FAKE_DAQMX_PLANT``), a plant of another class than :mod:`piezo_rt.plant.stage`.
PLANT_SOURCE = Path(__file__).with_name("fake_plant.c")
#: The driver's digital output lines (the trigger line of ``daq.trigger``) and the record of their edges.
DO_SOURCE = Path(__file__).with_name("fake_do.c")
#: The driver's messages for its status codes (``fake_codes.h``).
MESSAGES_SOURCE = Path(__file__).with_name("fake_messages.c")
SONAME = "libnidaqmx.so.1"

#: Signature of the plant callback ``double cb(double *p, double *s, double ao_v)``.
PLANT_CFUNCTYPE = ctypes.CFUNCTYPE(
    ctypes.c_double, ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double), ctypes.c_double
)


def build(outdir: str | os.PathLike, cc: str | None = None) -> Path:
    """Compile the fake driver into ``outdir/libnidaqmx.so.1``.

    Parameters
    ----------
    outdir : path-like
        Directory to build into (created if needed). A ``libnidaqmx.so`` symlink
        is made next to the library, as ``ld -lnidaqmx`` (used by
        ``ctypes.util.find_library``) requires.
    cc : str, optional
        C compiler; default ``$CC`` or ``gcc``.

    Returns
    -------
    pathlib.Path
        Full path of ``libnidaqmx.so.1``.

    Raises
    ------
    RuntimeError
        If no compiler is found or compilation fails.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    cc = cc or os.environ.get("CC") or "gcc"
    if shutil.which(cc) is None:
        raise RuntimeError(f"C compiler {cc!r} not found; cannot build the fake NI-DAQmx driver")
    lib = outdir / SONAME
    tmp = outdir / (SONAME + ".tmp")
    cmd = [
        cc, "-O2", "-g", "-fPIC", "-shared", "-Wall", "-Wextra", "-Wno-unused-parameter",
        f"-Wl,-soname,{SONAME}", "-o", str(tmp), str(SOURCE), str(PLANT_SOURCE), str(DO_SOURCE),
        str(MESSAGES_SOURCE), "-lm",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"building the fake NI-DAQmx driver failed:\n{' '.join(cmd)}\n{res.stderr}")
    if res.stderr.strip():
        _log.debug("fake driver compiler output:\n%s", res.stderr)
    os.replace(tmp, lib)  # atomic: a process that already mapped the old file keeps it
    link = outdir / "libnidaqmx.so"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(SONAME)
    _log.debug("built fake NI-DAQmx driver %s", lib)
    return lib


def fake_env(lib: str | os.PathLike, base: dict | None = None, **fake_vars: str) -> dict:
    """Environment for a subprocess that should see the fake driver.

    Parameters
    ----------
    lib : path-like
        Path of ``libnidaqmx.so.1`` (from :func:`build`).
    base : dict, optional
        Environment to start from (default ``os.environ``).
    **fake_vars : str
        Extra variables, e.g. ``FAKE_DAQMX_FAULTS="late_error@5"``.

    Returns
    -------
    dict
        A copy of ``base`` with the library directory prepended to
        ``LD_LIBRARY_PATH`` and ``fake_vars`` added.
    """
    env = dict(os.environ if base is None else base)
    d = str(Path(lib).resolve().parent)
    old = env.get("LD_LIBRARY_PATH", "")
    env["LD_LIBRARY_PATH"] = d + (":" + old if old else "")
    env.update({k: str(v) for k, v in fake_vars.items()})
    return env


def nidaqmx_loaded_library() -> str | None:
    """Return the path/name of the library ``nidaqmx`` has loaded, or None if none yet.

    Reads the private ``nidaqmx._lib.lib_importer`` (pinned nidaqmx 1.7.0).
    """
    try:
        from nidaqmx._lib import lib_importer
    except ImportError:
        return None
    cdll = getattr(lib_importer, "_cdll", None)
    if cdll is None:
        return None
    return getattr(getattr(cdll, "_library", None), "_name", "?")


def load_in_process(lib: str | os.PathLike) -> ctypes.CDLL:
    """Make the in-process ``nidaqmx`` use the fake driver and return its handle.

    Must run before ``nidaqmx`` loads a library for the first time (creating a
    Task, ``nidaqmx.system.System.local().driver_version``, ...).

    Parameters
    ----------
    lib : path-like
        Path of ``libnidaqmx.so.1``.

    Returns
    -------
    ctypes.CDLL
        The fake library (the same object ``dlopen`` hands to ``nidaqmx``).

    Raises
    ------
    RuntimeError
        If ``nidaqmx`` already loaded another library in this process.
    """
    lib = Path(lib).resolve()
    handle = ctypes.CDLL(str(lib))  # loaded by full path: later dlopen(SONAME) matches it
    loaded = nidaqmx_loaded_library()
    if loaded is not None and Path(loaded).name != SONAME:
        raise RuntimeError(f"nidaqmx already loaded {loaded!r} in this process")
    d = str(lib.parent)
    parts = [p for p in os.environ.get("LD_LIBRARY_PATH", "").split(":") if p]
    if d not in parts:
        os.environ["LD_LIBRARY_PATH"] = ":".join([d] + parts)
    if loaded is not None:
        # nidaqmx opened "libnidaqmx.so.1"; make sure it is this very object
        probe = ctypes.CDLL(SONAME)
        if probe._handle != handle._handle:
            raise RuntimeError("nidaqmx already holds a different libnidaqmx.so.1 in this process")
    _declare(handle)
    return handle


def _declare(h: ctypes.CDLL) -> None:
    """Set ctypes prototypes of the ``FakeDAQmx_*`` helpers on ``h``."""
    dp = ctypes.POINTER(ctypes.c_double)
    h.FakeDAQmx_SetPlant.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    h.FakeDAQmx_SetPlant.restype = ctypes.c_int32
    h.FakeDAQmx_GetAOHistory.argtypes = [dp, ctypes.c_int32]
    h.FakeDAQmx_GetAOHistory.restype = ctypes.c_int32
    h.FakeDAQmx_AOCount.argtypes = []
    h.FakeDAQmx_AOCount.restype = ctypes.c_longlong
    h.FakeDAQmx_LastAO.argtypes = []
    h.FakeDAQmx_LastAO.restype = ctypes.c_double
    h.FakeDAQmx_DacValue.argtypes = [ctypes.c_int32]
    h.FakeDAQmx_DacValue.restype = ctypes.c_double
    h.FakeDAQmx_SetDacValue.argtypes = [ctypes.c_int32, ctypes.c_double]
    h.FakeDAQmx_SetDacValue.restype = ctypes.c_int32
    h.FakeDAQmx_Cycle.argtypes = []
    h.FakeDAQmx_Cycle.restype = ctypes.c_longlong
    h.FakeDAQmx_Reset.argtypes = []
    h.FakeDAQmx_Reset.restype = ctypes.c_int32
    h.FakeDAQmx_DOWrites.argtypes = []
    h.FakeDAQmx_DOWrites.restype = ctypes.c_longlong
    h.FakeDAQmx_DOEdges.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int32]
    h.FakeDAQmx_DOEdges.restype = ctypes.c_longlong
    h.FakeDAQmx_DOLevel.argtypes = [ctypes.c_int32, ctypes.c_int32]
    h.FakeDAQmx_DOLevel.restype = ctypes.c_int32


def ao_history(h: ctypes.CDLL, n: int | None = None):
    """Return the last ``n`` (default: all, up to 2**20) AO values written, oldest first.

    Parameters
    ----------
    h : ctypes.CDLL
        Handle from :func:`load_in_process`.
    n : int, optional
        Number of values.

    Returns
    -------
    numpy.ndarray
    """
    import numpy as np

    total = int(h.FakeDAQmx_AOCount())
    n = min(total, 1 << 20) if n is None else n
    buf = np.zeros(n, dtype=np.float64)
    k = h.FakeDAQmx_GetAOHistory(buf.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), n)
    return buf[:k]


def read_ao_log(path: str | os.PathLike):
    """Read a ``FAKE_DAQMX_AO_LOG`` file (native float64 values) into an array."""
    import numpy as np

    return np.fromfile(str(path), dtype=np.float64)


def do_edges(h: ctypes.CDLL):
    """The changes of the DO lines' written levels so far, oldest first: ``(cycles, levels)`` (int64 arrays).

    ``cycles[i]`` is the clock cycle (the loop's sample ``k``) the level ``levels[i]`` was written in; in
    hardware-timed single point it is on the line from the next clock edge, with that sample's AO value.
    """
    import numpy as np

    n = int(h.FakeDAQmx_DOEdges(None, None, 0))
    n = min(n, 1 << 20)
    cycles = np.zeros(n, dtype=np.int64)
    levels = np.zeros(n, dtype=np.int32)
    h.FakeDAQmx_DOEdges(cycles.ctypes.data, levels.ctypes.data, n)
    return cycles, levels.astype(np.int64)


def read_do_log(path: str | os.PathLike):
    """Read a ``FAKE_DAQMX_DO_LOG`` file: ``(cycles, levels, lines)`` (int64; ``lines`` is port * 32 + line)."""
    import numpy as np

    rec = np.fromfile(str(path), dtype=np.int64).reshape(-1, 3)
    return rec[:, 0], rec[:, 1], rec[:, 2]
