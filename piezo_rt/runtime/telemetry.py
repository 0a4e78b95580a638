"""Per-sample telemetry from the hard loop to disk: a lock-free ring and a crash-safe ``.npy`` writer.

The loop pushes every sample into :class:`Ring` (never blocks, never
allocates; a full ring drops the new record and counts an overrun); the
:class:`TelemetryWriter` thread appends the records to a ``.npy`` file whose
header count is rewritten in place only after the records it covers are
written, so ``np.load`` reads the file at any instant, even after a SIGKILL.
The ring's memory ordering and the file format are specified in
``docs/telemetry.md``.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from .. import metrics
from ..control.layout import FLAG_CLAMPED, FLAG_LATE, FLAG_NAMES, FLAG_SLEW, FLAG_TRIP
from ..jit import kernel
from .atomic import fence_acquire, load_acquire, store_release


log = logging.getLogger(__name__)

# --------------------------------------------------------------------------
# Record layout
# --------------------------------------------------------------------------

#: Field names, in column order. Every field is a little-endian float64.
FIELDS = (
    "k", "t_s", "y_nm", "yr_nm", "e_nm", "u_v", "sigma_hat",
    "e_hat0", "e_hat1", "e_hat2", "e_hat3", "flags", "latency_us",
)
#: Number of fields (columns of :attr:`Ring.data`).
N_FIELDS = len(FIELDS)
#: Structured dtype of one on-disk record.
RECORD_DTYPE = np.dtype([(name, "<f8") for name in FIELDS])

#: Units of each field (written to the JSON sidecar).
UNITS = {
    "k": "sample",
    "t_s": "s",
    "y_nm": "nm",
    "yr_nm": "nm",
    "e_nm": "nm",
    "u_v": "V",
    "sigma_hat": "model units",
    "e_hat0": "model units",
    "e_hat1": "model units",
    "e_hat2": "model units",
    "e_hat3": "model units",
    "flags": "bitmask",
    "latency_us": "us",
}

# Column indices, usable as compile-time constants inside numba kernels:
# ``ring[i, F_U_V] = u``.
F_K = 0
F_T_S = 1
F_Y_NM = 2
F_YR_NM = 3
F_E_NM = 4
F_U_V = 5
F_SIGMA_HAT = 6
F_E_HAT0 = 7
F_E_HAT1 = 8
F_E_HAT2 = 9
F_E_HAT3 = 10
F_FLAGS = 11
F_LATENCY_US = 12

# Slots of ``Ring.idx``.
I_WRITTEN = 0
I_CONSUMED = 1
I_OVERRUNS = 2
I_HIGH_WATER = 3

_SHAPE_WIDTH = 20          # digits of the in-place updatable record count
_HEADER_ALIGN = 128        # header padded to a multiple of this (npy needs 64)

assert [globals()["F_" + n.upper()] for n in FIELDS] == list(range(N_FIELDS))
assert RECORD_DTYPE.itemsize == 8 * N_FIELDS

# --------------------------------------------------------------------------
# Ring kernels
# --------------------------------------------------------------------------


@kernel
def ring_push(data, idx, k, t_s, y_nm, yr_nm, e_nm, u_v, sigma_hat,
              e0, e1, e2, e3, flags, latency_us):
    """Append one record to the ring (producer side; never blocks, never allocates).

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
        :attr:`Ring.data`.
    idx : ndarray of int64, shape (4,)
        :attr:`Ring.idx`.
    k, t_s, y_nm, yr_nm, e_nm, u_v, sigma_hat, e0, e1, e2, e3, flags, latency_us : float
        Field values, in :data:`FIELDS` order.

    Returns
    -------
    bool
        ``True`` if stored, ``False`` if the ring was full: the record is
        dropped and ``idx[2]`` (overruns) is incremented.

    Notes
    -----
    Must be called from a single producer thread only. The record is written
    first, then ``idx[0]`` is published with a release store.
    """
    w = idx[0]                       # only this thread writes idx[0]
    r = load_acquire(idx, 1)        # consumer's release point
    cap = data.shape[0]
    if w - r >= cap:
        idx[2] += 1
        return False
    row = w % cap
    data[row, 0] = k
    data[row, 1] = t_s
    data[row, 2] = y_nm
    data[row, 3] = yr_nm
    data[row, 4] = e_nm
    data[row, 5] = u_v
    data[row, 6] = sigma_hat
    data[row, 7] = e0
    data[row, 8] = e1
    data[row, 9] = e2
    data[row, 10] = e3
    data[row, 11] = flags
    data[row, 12] = latency_us
    fill = w + 1 - r
    if fill > idx[3]:
        idx[3] = fill
    store_release(idx, 0, w + 1)    # publish after the record stores
    return True


@njit(nogil=True, cache=True)
def _copy_rows(data, first, n, out):
    """``out[:n] = `` records ``first .. first + n - 1`` of the ring (wrap-around handled)."""
    cap = data.shape[0]
    for j in range(n):
        row = (first + j) % cap
        for c in range(data.shape[1]):
            out[j, c] = data[row, c]


@njit(nogil=True, cache=True)
def ring_copy(data, idx, out):
    """Copy pending records, oldest first, into ``out`` without releasing them.

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
    idx : ndarray of int64, shape (4,)
    out : ndarray of float64, shape (m, N_FIELDS)
        Destination; at most ``m`` records are copied (wrap-around handled).

    Returns
    -------
    int
        Number of records copied into ``out[:n]``. They stay owned by the
        consumer until :func:`ring_release` is called with ``n``.
    """
    w = load_acquire(idx, 0)        # records up to w are fully written
    r = idx[1]                       # only the consumer writes idx[1]
    n = w - r
    if n > out.shape[0]:
        n = out.shape[0]
    _copy_rows(data, r, n, out)
    return n


@njit(nogil=True, cache=True)
def ring_release(idx, n):
    """Hand ``n`` copied records back to the producer (consumer side).

    Parameters
    ----------
    idx : ndarray of int64, shape (4,)
    n : int
        Number of records returned by the matching :func:`ring_copy`.
    """
    store_release(idx, 1, idx[1] + n)   # after all loads of those rows


@njit(nogil=True, cache=True)
def ring_tail(data, idx, out):
    """Copy the most recent records (monitoring; does not consume).

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
    idx : ndarray of int64, shape (4,)
    out : ndarray of float64, shape (m, N_FIELDS)
        Destination. The newest ``min(m, capacity - 1, published)`` records
        are requested.

    Returns
    -------
    int
        ``n``: ``out[:n]`` holds valid records, oldest first. Rows that the
        producer may have overwritten during the copy (seqlock re-check of
        ``idx[0]``) are discarded, so ``n`` can be smaller than requested.
    """
    cap = data.shape[0]
    nf = data.shape[1]
    w = load_acquire(idx, 0)
    m = out.shape[0]
    if m > cap - 1:
        m = cap - 1
    if m > w:
        m = w
    start = w - m
    _copy_rows(data, start, m, out)
    fence_acquire()
    w2 = load_acquire(idx, 0)
    # The producer may be writing record w2 (row w2 % cap), which overwrites
    # record w2 - cap: records <= w2 - cap are unreliable.
    first_ok = w2 - cap + 1
    skip = first_ok - start
    if skip <= 0:
        return m
    if skip >= m:
        return 0
    for j in range(m - skip):
        for c in range(nf):
            out[j, c] = out[j + skip, c]
    return m - skip


class Ring:
    """Single-producer single-consumer telemetry ring buffer.

    Parameters
    ----------
    capacity : int
        Number of records the ring holds (at least 2). At 10 kHz a capacity
        of 65536 absorbs about 6.5 s of writer stall.

    Attributes
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
        Record storage, column ``F_xxx`` = field ``xxx``.
    idx : ndarray of int64, shape (4,)
        Counters, see the module docstring (``I_WRITTEN``, ``I_CONSUMED``,
        ``I_OVERRUNS``, ``I_HIGH_WATER``).

    Notes
    -----
    Pass ``ring.data`` and ``ring.idx`` to the numba kernel, which calls
    :func:`ring_push`. The :class:`TelemetryWriter` is the single consumer.
    """

    def __init__(self, capacity: int):
        capacity = int(capacity)
        if capacity < 2:
            raise ValueError(f"ring capacity must be >= 2, got {capacity}")
        self.capacity = capacity
        self.data = np.zeros((capacity, N_FIELDS), dtype=np.float64)
        self.idx = np.zeros(4, dtype=np.int64)

    @property
    def overruns(self) -> int:
        """Records dropped because the ring was full (``idx[I_OVERRUNS]``)."""
        return int(self.idx[I_OVERRUNS])

    def tail(self, n: int) -> np.ndarray:
        """Copy of the newest (up to) ``n`` records, oldest first.

        Parameters
        ----------
        n : int
            Requested number of records (at most ``capacity - 1`` returned).

        Returns
        -------
        ndarray of float64, shape (m, N_FIELDS)
        """
        out = np.empty((max(int(n), 0), N_FIELDS), dtype=np.float64)
        m = ring_tail(self.data, self.idx, out)
        return out[:m]

    def __repr__(self) -> str:
        return (f"Ring(capacity={self.capacity}, written={int(self.idx[I_WRITTEN])}, "
                f"consumed={int(self.idx[I_CONSUMED])}, overruns={self.overruns})")


# --------------------------------------------------------------------------
# File format
# --------------------------------------------------------------------------


def sidecar_path(path) -> str:
    """Path of the JSON sidecar of a telemetry file (``<path>.json``)."""
    return os.fspath(path) + ".json"


def _header_bytes(count: int) -> bytes:
    """``.npy`` v1.0 header with a fixed-width, in-place updatable count."""
    d = ("{'descr': %r, 'fortran_order': False, 'shape': (%*d,), }"
         % (RECORD_DTYPE.descr, _SHAPE_WIDTH, count))
    prefix = 10  # magic (6) + version (2) + header length (2)
    total = prefix + len(d) + 1
    total = -(-total // _HEADER_ALIGN) * _HEADER_ALIGN
    text = d + " " * (total - prefix - len(d) - 1) + "\n"
    if len(text) > 0xFFFF:  # pragma: no cover - cannot happen for 13 fields
        raise ValueError("header too long for npy v1.0")
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin1")


_HEADER = _header_bytes(0)
_HEADER_LEN = len(_HEADER)
_COUNT_OFFSET = _HEADER.index(b"'shape': (") + len(b"'shape': (")  # 20-digit field
assert _HEADER_LEN % _HEADER_ALIGN == 0


def _count_field(count: int) -> bytes:
    return b"%*d" % (_SHAPE_WIDTH, count)


def _read_header(f):
    """(shape, dtype, data offset) of an open ``.npy`` file (public numpy API)."""
    fmt = np.lib.format
    version = fmt.read_magic(f)
    if version == (1, 0):
        shape, _, dtype = fmt.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, _, dtype = fmt.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    return shape, dtype, f.tell()


def read_header_count(path) -> int:
    """Record count declared in a telemetry file's header.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    int
    """
    with open(path, "rb") as f:
        shape, _, _ = _read_header(f)
    return int(shape[0])


def read(path, mmap: bool = False) -> np.ndarray:
    """Load a telemetry file as a structured array of :data:`RECORD_DTYPE`.

    Equivalent to ``np.load(path)``. Bytes beyond the header's record count
    (an unfinished flush) are ignored. If the header claims more records than
    the file holds (possible only after a power loss without fsync), the
    complete records present are returned and a warning is logged.

    Parameters
    ----------
    path : str or os.PathLike
    mmap : bool, optional
        Memory-map read-only instead of reading into memory.

    Returns
    -------
    ndarray of RECORD_DTYPE, shape (n,)
    """
    try:
        return np.load(path, mmap_mode="r" if mmap else None)
    except ValueError:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            shape, dtype, offset = _read_header(f)
        n = max(size - offset, 0) // dtype.itemsize
        if n >= shape[0]:
            raise
        log.warning("%s: header declares %d records but only %d are present; "
                    "returning the complete ones", path, shape[0], n)
        if mmap:
            return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(n,))
        with open(path, "rb") as f:
            f.seek(offset)
            return np.fromfile(f, dtype=dtype, count=n)


def _pwrite_all(fd: int, buf, offset: int) -> None:
    view = memoryview(buf).cast("B")
    while view:
        n = os.pwrite(fd, view, offset)
        view = view[n:]
        offset += n


# --------------------------------------------------------------------------
# Writer thread
# --------------------------------------------------------------------------


class TelemetryWriter:
    """Drain a :class:`Ring` into a crash-safe ``.npy`` file from a thread.

    Parameters
    ----------
    ring : Ring
        The ring to consume (this writer is its single consumer).
    path : str or os.PathLike
        Output ``.npy`` file. The JSON sidecar goes to ``<path>.json``.
    flush_interval_s : float, optional
        Period of the background flush.
    metadata : dict, optional
        JSON-serialisable run metadata stored in the sidecar.
    sample_rate_hz : float, optional
        Loop rate, stored in the sidecar.
    fsync_interval_s : float or None, optional
        If set, ``fsync`` at most this often (data before header, then the
        header), bounding data loss on power failure. ``None``: no fsync
        except at :meth:`stop`. Process crashes lose at most one flush
        interval regardless.
    overwrite : bool, optional
        Replace an existing file instead of raising ``FileExistsError``.

    Attributes
    ----------
    path : str
    records_written : int
        Records durably committed to the file (the header count).

    Notes
    -----
    ``flush()`` may be called from any thread; flushes are serialised. I/O
    errors (e.g. disk full) are logged and retried on the next flush; the
    records stay in the ring meanwhile, so the producer accumulates overruns
    rather than blocking.
    """

    def __init__(self, ring: Ring, path, flush_interval_s: float = 0.1,
                 metadata: dict | None = None, sample_rate_hz: float | None = None,
                 fsync_interval_s: float | None = None, overwrite: bool = False):
        if sys.byteorder != "little":  # pragma: no cover
            raise RuntimeError("telemetry writer assumes a little-endian host")
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be > 0")
        self.ring = ring
        self.path = os.fspath(path)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = None if fsync_interval_s is None else float(fsync_interval_s)
        self.records_written = 0
        self._buf = np.empty((ring.capacity, N_FIELDS), dtype=np.float64)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_fsync = time.monotonic()
        self._dirty_since_fsync = False
        self._closed = False

        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        self._fd = os.open(self.path, flags, 0o644)
        try:
            _pwrite_all(self._fd, _HEADER, 0)
            self._write_sidecar(metadata, sample_rate_hz)
        except BaseException:
            os.close(self._fd)
            raise
        log.info("telemetry -> %s (%d-record ring, flush every %.3f s)",
                 self.path, ring.capacity, self.flush_interval_s)

    def _write_sidecar(self, metadata, sample_rate_hz) -> None:
        side = {
            "format": "npy-1.0 structured array; header count updated in place "
                      "after each flush; bytes beyond it are an unfinished flush",
            "file": os.path.basename(self.path),
            "fields": list(FIELDS),
            "dtype": RECORD_DTYPE.descr,
            "units": UNITS,
            "flag_bits": FLAG_NAMES,
            "sample_rate_hz": sample_rate_hz,
            "created_unix_s": time.time(),
            "pid": os.getpid(),
            "metadata": metadata if metadata is not None else {},
        }
        target = sidecar_path(self.path)
        tmp = target + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(side, f, indent=2, sort_keys=False, default=str)
            f.write("\n")
        os.replace(tmp, target)

    # -- thread control -------------------------------------------------

    def start(self) -> "TelemetryWriter":
        """Start the background flush thread. Returns ``self``."""
        if self._closed:
            raise RuntimeError("writer is closed")
        if self._thread is not None:
            raise RuntimeError("writer already started")
        self._thread = threading.Thread(target=self._run, name="telemetry-writer",
                                        daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self.flush()
            except Exception:  # keep the thread alive; retry next interval
                log.exception("telemetry flush to %s failed", self.path)

    def stop(self) -> None:
        """Stop the thread, drain everything left in the ring, fsync and close."""
        if self._closed:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:
            self.flush()
            self._fsync()
        finally:
            self._closed = True
            os.close(self._fd)
        log.info("telemetry %s closed: %d records, %d overruns",
                 self.path, self.records_written, self.ring.overruns)

    def __enter__(self) -> "TelemetryWriter":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- flushing --------------------------------------------------------

    def flush(self) -> int:
        """Move every pending ring record to the file.

        Returns
        -------
        int
            Number of records committed by this call.
        """
        total = 0
        with self._lock:
            if self._closed:
                return 0
            while True:
                n = int(ring_copy(self.ring.data, self.ring.idx, self._buf))
                if n == 0:
                    break
                self._commit(n)
                ring_release(self.ring.idx, n)
                total += n
                if n < self._buf.shape[0]:
                    break
            if self.fsync_interval_s is not None and self._dirty_since_fsync and \
                    time.monotonic() - self._last_fsync >= self.fsync_interval_s:
                self._fsync()
        return total

    def _commit(self, n: int) -> None:
        offset = _HEADER_LEN + self.records_written * RECORD_DTYPE.itemsize
        _pwrite_all(self._fd, self._buf[:n], offset)          # 1. data
        fsync_due = (self.fsync_interval_s is not None and
                     time.monotonic() - self._last_fsync >= self.fsync_interval_s)
        if fsync_due:
            os.fsync(self._fd)                                  # data durable first
        count = self.records_written + n
        _pwrite_all(self._fd, _count_field(count), _COUNT_OFFSET)   # 2. header
        self.records_written = count
        self._dirty_since_fsync = True
        if fsync_due:
            self._fsync()

    def _fsync(self) -> None:
        os.fsync(self._fd)
        self._last_fsync = time.monotonic()
        self._dirty_since_fsync = False


# --------------------------------------------------------------------------
# Windowed metrics
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowMetrics:
    """Summary of a window of telemetry records.

    Attributes
    ----------
    n : int
        Records in the window.
    e_rms_nm : float
        RMS tracking error.
    e_max_nm : float
        Peak absolute tracking error.
    e_percent : float
        ``100 * e_rms_nm / span_nm``.
    late : int
        Records with :data:`FLAG_LATE`.
    clamped, slew, trip : int
        Records with :data:`FLAG_CLAMPED`, :data:`FLAG_SLEW`, :data:`FLAG_TRIP`.
    latency_p50_us, latency_p99_us, latency_max_us : float
        Loop latency statistics.
    """

    n: int
    e_rms_nm: float
    e_max_nm: float
    e_percent: float
    late: int
    clamped: int
    slew: int
    trip: int
    latency_p50_us: float
    latency_p99_us: float
    latency_max_us: float

    def as_dict(self) -> dict:
        """Plain dict (JSON-serialisable, e.g. for a control-socket reply)."""
        return dict(self.__dict__)


def window_metrics(rows, span_nm: float = metrics.SPAN_NM) -> WindowMetrics:
    """Compute tracking and timing metrics over a window of records.

    Parameters
    ----------
    rows : ndarray
        Either ``float64[n, N_FIELDS]`` rows (e.g. ``ring.tail(n)``) or a
        structured array of :data:`RECORD_DTYPE` (e.g. ``read(path)[-n:]``).
    span_nm : float, optional
        Span used to normalise the error (default the paper's, :data:`piezo_rt.metrics.SPAN_NM`).

    Returns
    -------
    WindowMetrics
        All float statistics are NaN for an empty window.
    """
    rows = np.asarray(rows)
    if rows.dtype.names is not None:
        e = np.asarray(rows["e_nm"], dtype=np.float64)
        flags = np.asarray(rows["flags"])
        lat = np.asarray(rows["latency_us"], dtype=np.float64)
    else:
        if rows.ndim != 2 or rows.shape[1] != N_FIELDS:
            raise ValueError(f"expected shape (n, {N_FIELDS}), got {rows.shape}")
        e = rows[:, F_E_NM]
        flags = rows[:, F_FLAGS]
        lat = rows[:, F_LATENCY_US]
    n = int(e.shape[0])
    if n == 0:
        nan = float("nan")
        return WindowMetrics(0, nan, nan, nan, 0, 0, 0, 0, nan, nan, nan)
    bits = flags.astype(np.int64)
    e_rms = metrics.e_rms(e)
    p50, p99 = np.percentile(lat, [50.0, 99.0])
    return WindowMetrics(
        n=n,
        e_rms_nm=e_rms,
        e_max_nm=float(np.max(np.abs(e))),
        e_percent=metrics.e_percent(e_rms, span_nm),
        late=int(np.count_nonzero(bits & FLAG_LATE)),
        clamped=int(np.count_nonzero(bits & FLAG_CLAMPED)),
        slew=int(np.count_nonzero(bits & FLAG_SLEW)),
        trip=int(np.count_nonzero(bits & FLAG_TRIP)),
        latency_p50_us=float(p50),
        latency_p99_us=float(p99),
        latency_max_us=float(np.max(lat)),
    )
