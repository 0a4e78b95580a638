"""Per-sample telemetry from the hard loop to disk: a lock-free ring and a crash-safe ``.npy`` writer.

The loop pushes every sample into :class:`Ring` (never blocks, never
allocates; a full ring drops the new record and counts an overrun); the
:class:`TelemetryWriter` thread appends the records to a ``.npy`` file whose
header count is rewritten in place only after the records it covers are
written, so ``np.load`` reads the file at any instant, even after a SIGKILL.
The writer rotates files by size, keeps the directory under a cap (oldest
first), and stops writing (the loop keeps running) on low free space or a
write error, reporting since which sample. :class:`TelemetryReader` follows
a series reading only new records. The ring's memory ordering, the file
format, rotation and retention are specified in ``docs/telemetry.md``.
"""

from __future__ import annotations

import errno
import io
import json
import logging
import os
import re
import stat
import struct
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from .. import metrics, paths
from ..errors import UsageError
from ..control.layout import FLAG_CLAMPED, FLAG_LATE, FLAG_NAMES, FLAG_RESUME, FLAG_SLEW, FLAG_TRIP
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
def copy_checked(data, idx, first, m, out):
    """Copy records ``first .. first + m - 1`` into ``out``, then drop the rows the producer may have
    overwritten meanwhile (seqlock re-check of ``idx[0]``). Returns ``(first, n)``: ``out[:n]`` holds
    records from number ``first`` on, oldest first."""
    cap = data.shape[0]
    _copy_rows(data, first, m, out)
    fence_acquire()
    w2 = load_acquire(idx, 0)
    # The producer may be writing record w2 (row w2 % cap), which overwrites
    # record w2 - cap: records <= w2 - cap are unreliable.
    skip = (w2 - cap + 1) - first
    if skip <= 0:
        return first, m
    if skip >= m:
        return first + m, 0
    for j in range(m - skip):
        for c in range(data.shape[1]):
            out[j, c] = out[j + skip, c]
    return first + skip, m - skip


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
    w = load_acquire(idx, 0)
    m = out.shape[0]
    if m > cap - 1:
        m = cap - 1
    if m > w:
        m = w
    _, n = copy_checked(data, idx, w - m, m, out)
    return n


@njit(nogil=True, cache=True)
def ring_read(data, idx, start, out):
    """Copy records from number ``start`` on (a reader's cursor: another monitor, it consumes nothing).

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
    idx : ndarray of int64, shape (4,)
    start : int
        Number of the first record wanted (records are numbered from 0 as ``idx[0]`` counts them).
    out : ndarray of float64, shape (m, N_FIELDS)
        Destination: at most ``m`` records.

    Returns
    -------
    first : int
        Number of the record in ``out[0]``: larger than ``start`` when the records from ``start`` on were
        overwritten already (the reader fell more than a ring behind); the next call's ``start`` is
        ``first + n``.
    n : int
        Records copied, oldest first. As :func:`ring_tail`: rows the producer may have overwritten during
        the copy are discarded (seqlock re-check of ``idx[0]``).
    """
    cap = data.shape[0]
    w = load_acquire(idx, 0)
    first = start
    if first < w - (cap - 1):
        first = w - (cap - 1)
    if first < 0:
        first = 0
    m = w - first
    if m > out.shape[0]:
        m = out.shape[0]
    if m <= 0:
        return first, 0
    return copy_checked(data, idx, first, m, out)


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

#: bytes in a MiB (the unit of ``daemon.telemetry_*_mb``)
MIB = 1 << 20

#: writer states (:meth:`TelemetryWriter.status`)
WRITING = "writing"
STOPPED = "stopped"


def sidecar_path(path) -> str:
    """Path of the JSON sidecar of a telemetry file (``<path>.json``)."""
    return os.fspath(path) + ".json"


def series_path(first_path, seq: int) -> str:
    """File ``seq`` of the rotation series that starts at ``first_path``: ``run.npy``, ``run.1.npy``, ``run.2.npy``."""
    first = os.fspath(first_path)
    if seq == 0:
        return first
    stem = first[:-4] if first.endswith(".npy") else first
    return f"{stem}.{seq}.npy"


def free_bytes(path) -> int | None:
    """Bytes available to us on the file system of ``path`` (statvfs ``f_bavail * f_frsize``); None if unknown."""
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return int(st.f_bavail) * int(st.f_frsize)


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
_ITEM = RECORD_DTYPE.itemsize
assert _HEADER_LEN % _HEADER_ALIGN == 0


def _count_field(count: int) -> bytes:
    return b"%*d" % (_SHAPE_WIDTH, count)


def _is_writer_header(raw: bytes) -> bool:
    """Whether ``raw`` starts with the writer's fixed-width header (any count)."""
    end = _COUNT_OFFSET + _SHAPE_WIDTH
    return (len(raw) >= _HEADER_LEN and raw[:_COUNT_OFFSET] == _HEADER[:_COUNT_OFFSET]
            and raw[end:_HEADER_LEN] == _HEADER[end:] and raw[_COUNT_OFFSET:end].strip().isdigit())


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


def _pread_exact(fd: int, n: int, offset: int) -> bytes:
    parts = []
    while n > 0:
        b = os.pread(fd, n, offset)
        if not b:
            break
        parts.append(b)
        n -= len(b)
        offset += len(b)
    return b"".join(parts)


def _read_small(path, limit: int = 1 << 20) -> bytes:
    """The first ``limit`` bytes of a file (a buffer of the file's size: no large transient allocation)."""
    fd = paths.open_read(path)
    try:
        return _pread_exact(fd, min(os.fstat(fd).st_size, limit), 0)
    finally:
        os.close(fd)


def read_header_count(path) -> int:
    """Record count declared in a telemetry file's header (reads the header only).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    int
    """
    fd = paths.open_read(path)
    try:
        shape, _, _ = _read_header(io.BytesIO(_pread_exact(fd, 1 << 16, 0)))
    finally:
        os.close(fd)
    return int(shape[0])


def read(path, mmap: bool = False) -> np.ndarray:
    """Load a whole telemetry file as a structured array of :data:`RECORD_DTYPE` (offline analysis).

    Equivalent to ``np.load(path)``. Bytes beyond the header's record count
    (an unfinished flush) are ignored. If the header claims more records than
    the file holds (possible only after a power loss without fsync), the
    complete records present are returned and a warning is logged. To follow
    a live file or a rotation series, use :class:`TelemetryReader`.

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


def _pwrite_all(fd: int, buf, offset: int):
    """Write all of ``buf`` at ``offset``; returns ``(bytes written, OSError or None)``, never raises."""
    view = memoryview(buf).cast("B")
    done = 0
    while done < len(view):
        try:
            n = os.pwrite(fd, view[done:], offset + done)
        except OSError as exc:
            return done, exc
        if n <= 0:
            return done, OSError(errno.EIO, "pwrite wrote nothing")
        done += n
    return done, None


def _pwrite_or_raise(fd: int, buf, offset: int) -> None:
    _, exc = _pwrite_all(fd, buf, offset)
    if exc is not None:
        raise exc


def _describe(exc: BaseException) -> str:
    """One line for a write error: ``write failed: ENOSPC (No space left on device)``."""
    if isinstance(exc, OSError) and exc.errno:
        return f"write failed: {errno.errorcode.get(exc.errno, exc.errno)} ({exc.strerror})"
    return f"write failed: {exc}"


def _write_atomic(target: str, data: bytes) -> None:
    """Write ``target`` as a whole: a temporary file beside it (0640, opened safely), then a rename."""
    tmp = target + ".tmp"
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    try:
        fd = paths.open_file(tmp, flags)
    except FileExistsError:              # left by a crash: ours to replace (the directory is checked)
        os.unlink(tmp)
        fd = paths.open_file(tmp, flags)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)
        os.replace(tmp, target)
    except BaseException:
        _unlink_quietly(tmp)
        raise


def _unlink_quietly(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def telemetry_files(directory) -> list:
    """The piezo-rt telemetry files in ``directory``, oldest first: what retention may delete.

    A file is ours only if it is a regular ``*.npy`` owned by us with one link, starts with the
    writer's fixed-width header, and has a JSON sidecar naming it. Anything else (``daemon.log``,
    ``record --out`` copies, ``np.save`` files, links) is never counted nor deleted.

    Returns
    -------
    list of dict
        ``{"path", "mtime_ns", "bytes"}`` (bytes: the file plus its sidecar), by ``mtime_ns``.
    """
    out = []
    uid = os.geteuid()
    for entry in os.scandir(directory):
        name = entry.name
        if not name.endswith(".npy") or name.startswith("."):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if not stat.S_ISREG(st.st_mode) or st.st_uid != uid or st.st_nlink != 1:
                continue
            side = sidecar_path(entry.path)
            sst = os.lstat(side)
            if not stat.S_ISREG(sst.st_mode) or sst.st_uid != uid:
                continue
            if not _is_writer_header(_read_small(entry.path, _HEADER_LEN)):
                continue
            if json.loads(_read_small(side)).get("file") != name:
                continue
        except (OSError, ValueError, UsageError, AttributeError):
            continue
        out.append({"path": entry.path, "mtime_ns": st.st_mtime_ns, "bytes": st.st_size + sst.st_size})
    out.sort(key=lambda f: (f["mtime_ns"], f["path"]))
    return out


# --------------------------------------------------------------------------
# Writer thread
# --------------------------------------------------------------------------


class TelemetryWriter:
    """Drain a :class:`Ring` into crash-safe ``.npy`` files from a thread: rotation, retention, disk-full safe.

    Parameters
    ----------
    ring : Ring
        The ring to consume (this writer is its single consumer).
    path : str or os.PathLike
        First file of the series; later ones are :func:`series_path` ``(path, 1)``, ``2``, ...
        Each has a JSON sidecar ``<file>.json``.
    flush_interval_s : float, optional
        Period of the background flush.
    metadata : dict, optional
        JSON-serialisable run metadata stored in each sidecar.
    sample_rate_hz : float, optional
        Loop rate, stored in the sidecar.
    fsync_interval_s : float or None, optional
        If set, ``fsync`` at most this often (data before header, then the header) and at each
        rotation. ``None``: only at :meth:`stop`.
    overwrite : bool, optional
        Replace an existing first file instead of raising ``FileExistsError``.
    file_bytes : int, optional
        Rotate before a file would exceed this size. ``None``: one file.
    max_total_bytes : int, optional
        Most bytes of piezo-rt telemetry (:func:`telemetry_files`) kept in the directory: at each new
        file the oldest are deleted until the others plus the new file's full size fit.
    min_free_bytes : int, optional
        Stop writing below this free space (:func:`free_bytes`).
    resume_margin_bytes : int, optional
        After a stop, start a new file once free space is at least ``min_free_bytes`` plus this
        (default ``file_bytes``, or 16 MiB without rotation).
    retry_interval_s : float, optional
        How often a stopped writer checks free space; after a failed attempt to resume, twice as
        long each time (at most 300 s).

    Attributes
    ----------
    path : str or None
        The file being written (or the last one); None if none could be created.
    records_written : int
        Records committed over all files (the sum of their header counts).
    dropped : int
        Records drained from the ring and discarded while stopped.

    Notes
    -----
    The writer never blocks the loop: it always drains the ring. A write error (``ENOSPC``, ``EIO``,
    ...) commits the whole records of the partial write, truncates the rest, closes the file and
    stops writing; :meth:`status` says since which ``k`` and why, and one line is logged per state
    change. :meth:`flush` and :meth:`stop` never raise. An unwritable directory raises
    :class:`~piezo_rt.errors.UsageError` at construction; a full one starts the writer stopped.
    """

    def __init__(self, ring: Ring, path, flush_interval_s: float = 0.1,
                 metadata: dict | None = None, sample_rate_hz: float | None = None,
                 fsync_interval_s: float | None = None, overwrite: bool = False,
                 file_bytes: int | None = None, max_total_bytes: int | None = None,
                 min_free_bytes: int = 0, resume_margin_bytes: int | None = None,
                 retry_interval_s: float = 1.0):
        if sys.byteorder != "little":  # pragma: no cover
            raise RuntimeError("telemetry writer assumes a little-endian host")
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be > 0")
        if file_bytes is not None and file_bytes < _HEADER_LEN + _ITEM:
            raise ValueError(f"file_bytes must hold at least one record ({_HEADER_LEN + _ITEM} bytes)")
        if max_total_bytes is not None and (file_bytes is None or max_total_bytes < file_bytes):
            raise ValueError("max_total_bytes needs file_bytes (rotation) and must be >= file_bytes")
        self.ring = ring
        self.first_path = os.path.abspath(os.fspath(path))    # absolute: compared with directory scans
        self.directory = os.path.dirname(self.first_path)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = None if fsync_interval_s is None else float(fsync_interval_s)
        self.file_bytes = None if file_bytes is None else int(file_bytes)
        self.max_total_bytes = None if max_total_bytes is None else int(max_total_bytes)
        self.min_free_bytes = int(min_free_bytes)
        self.resume_margin_bytes = (int(resume_margin_bytes) if resume_margin_bytes is not None
                                    else self.file_bytes or 16 * MIB)
        self.retry_interval_s = float(retry_interval_s)
        self.path = None
        self.records_written = 0
        self.dropped = 0
        self.state, self.reason, self.since_k = WRITING, None, None
        self.stops, self.last_stop = 0, None
        self._metadata = metadata if metadata is not None else {}
        self._sample_rate_hz = sample_rate_hz
        self._buf = np.empty((ring.capacity, N_FIELDS), dtype=np.float64)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_fsync = time.monotonic()
        self._dirty_since_fsync = False
        self._closed = False
        self._fd = -1
        self._seq = -1                     # the last file number used
        self._file_records = 0
        self._sidecar_bytes = 0
        self._own = {}                     # closed files of this writer still on disk: path -> bytes
        self._others_bytes = 0             # other piezo-rt telemetry in the directory (last scan)
        self._free = None
        self._episode_dropped = 0
        self._next_retry = 0.0
        self._retry_s = self.retry_interval_s
        self._may_resume = True
        self._resuming = None                  # (since_k, reason, dropped, resumed_k) until the first commit
        self._prev_path = None
        self._rows_done = 0
        self._last_bug = None

        paths.check_dir(self.directory)                  # UsageError: missing or untrusted directory
        if self._start_file(None, overwrite=overwrite):
            log.info("telemetry -> %s (%d-record ring, flush every %.3f s, files %s, cap %s, min free %s)",
                     self.path, ring.capacity, self.flush_interval_s, _mib(self.file_bytes),
                     _mib(self.max_total_bytes), _mib(self.min_free_bytes))

    # -- files -------------------------------------------------------------

    def _sidecar_data(self, path: str, seq: int) -> bytes:
        side = {
            "format": "npy-1.0 structured array; header count updated in place "
                      "after each flush; bytes beyond it are an unfinished flush",
            "writer": "piezo_rt.runtime.telemetry",
            "file": os.path.basename(path),
            "series": os.path.basename(series_path(self.first_path, 1))[:-len(".1.npy")],
            "sequence": seq,
            "fields": list(FIELDS),
            "dtype": RECORD_DTYPE.descr,
            "units": UNITS,
            "flag_bits": FLAG_NAMES,
            "sample_rate_hz": self._sample_rate_hz,
            "created_unix_s": time.time(),
            "pid": os.getpid(),
            "metadata": self._metadata,
        }
        return (json.dumps(side, indent=2, sort_keys=False, default=str) + "\n").encode("utf-8")

    def _start_file(self, next_k, overwrite: bool = False) -> bool:
        """Open the next file of the series (retention first); on failure stop writing. Returns success."""
        first = self._seq < 0
        free = self._probe_free()
        if self.min_free_bytes and free is not None and free < self.min_free_bytes:
            self._stop_writing(self._low_space(free), next_k)
            return False
        for _ in range(100):                            # skip names already taken (rotation only)
            self._seq += 1
            path = series_path(self.first_path, self._seq)
            side = self._sidecar_data(path, self._seq)
            self._enforce_cap((self.file_bytes or 0) + len(side))
            try:
                self._open(path, side, overwrite and first)
            except FileExistsError:
                if first:
                    raise
                continue
            except OSError as exc:
                if first and exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                    raise UsageError(f"{path}: cannot write telemetry: {exc.strerror}") from None
                self._stop_writing(_describe(exc), next_k)
                return False
            except UsageError as exc:
                if first:
                    raise
                self._stop_writing(str(exc), next_k)
                return False
            self.path, self._file_records, self._sidecar_bytes = path, 0, len(side)
            return True
        self._stop_writing("no free file name in the series", next_k)
        return False

    def _open(self, path: str, side: bytes, overwrite: bool) -> None:
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        fd = paths.open_file(path, flags)              # 0640, O_NOFOLLOW, owner/regular/links checked
        try:
            _pwrite_or_raise(fd, _HEADER, 0)
            _write_atomic(sidecar_path(path), side)
        except BaseException:
            os.close(fd)
            _unlink_quietly(path)                      # an empty file holds nothing worth keeping
            raise
        self._fd = fd

    def _close_file(self, fsync: bool, truncate: bool = False) -> None:
        if self._fd < 0:
            return
        fd, self._fd = self._fd, -1
        size = _HEADER_LEN + self._file_records * _ITEM
        try:
            if truncate:
                os.ftruncate(fd, size)                 # drop a partial record, give the space back
            if fsync:
                os.fsync(fd)
        except OSError as exc:
            log.warning("telemetry: %s: %s at close", self.path, _describe(exc))
        finally:
            os.close(fd)
        self._own = {**self._own, self.path: size + self._sidecar_bytes}

    def _enforce_cap(self, reserve: int) -> None:
        """Delete the oldest piezo-rt telemetry files until the rest plus ``reserve`` fit the cap (no file is open)."""
        try:
            files = telemetry_files(self.directory)
        except OSError:
            return
        total = sum(f["bytes"] for f in files)
        deleted, freed = [], 0
        # other runs' files before this run's (whatever their mtimes say after a clock step), oldest first
        for f in sorted(files, key=lambda f: f["path"] in self._own):
            if self.max_total_bytes is None or total + reserve <= self.max_total_bytes:
                break
            try:
                os.unlink(f["path"])
            except OSError as exc:
                log.debug("telemetry: cannot delete %s: %s", f["path"], exc)
                continue
            _unlink_quietly(sidecar_path(f["path"]))
            total -= f["bytes"]
            freed += f["bytes"]
            deleted.append(f["path"])
        if deleted:
            log.info("telemetry: deleted the %d oldest files (%s, first %s) to stay under %s in %s",
                     len(deleted), _mib(freed), os.path.basename(deleted[0]), _mib(self.max_total_bytes),
                     self.directory)
        present = {f["path"]: f["bytes"] for f in files if f["path"] not in deleted}
        self._own = {p: present[p] for p in self._own if p in present}
        self._others_bytes = sum(b for p, b in present.items() if p not in self._own)

    def _probe_free(self):
        self._free = free_bytes(self.directory)
        return self._free

    def _low_space(self, free: int) -> str:
        return f"low free space: {_mib(free)} free in {self.directory}, below the {_mib(self.min_free_bytes)} minimum"

    # -- states --------------------------------------------------------------

    def _stop_writing(self, reason: str, since_k) -> None:
        if self.state == STOPPED:
            self.reason = reason                       # the latest cause; logged once already
            return
        self._close_file(fsync=False, truncate=True)
        if self._resuming is not None:                 # failed before its first record: the same stop goes on
            since, _, dropped, _ = self._resuming
            self._resuming = None
            if self._file_records == 0:                # holds nothing: no litter from retries
                for p in (self.path, sidecar_path(self.path)):
                    _unlink_quietly(p)
                self._own = {p: b for p, b in self._own.items() if p != self.path}
                self.path = self._prev_path
            self.state, self.reason, self.since_k, self._episode_dropped = STOPPED, reason, since, dropped
            self._backoff()
            return
        self.state, self.reason, self.since_k = STOPPED, reason, since_k
        self.stops += 1
        self._episode_dropped = 0
        self._retry_s = self.retry_interval_s
        self._next_retry = time.monotonic() + self._retry_s
        at = f" at k={since_k}" if since_k is not None else ""
        log.warning("telemetry stopped%s: %s; the loop keeps running, records are dropped (and counted) until a "
                    "new file can be started with %s free", at, reason,
                    _mib(self.min_free_bytes + self.resume_margin_bytes))

    def _backoff(self) -> None:
        """After a failed attempt to resume: try again less often (doubling, at most every 5 minutes)."""
        self._retry_s = min(max(2.0 * self._retry_s, self.retry_interval_s), 300.0)
        self._next_retry = time.monotonic() + self._retry_s

    def _try_resume(self, next_k: int) -> bool:
        now = time.monotonic()
        if not self._may_resume or now < self._next_retry:
            return False
        self._may_resume = False                       # once per flush
        self._next_retry = now + self._retry_s
        free = self._probe_free()
        if free is not None and free < self.min_free_bytes + self.resume_margin_bytes:
            return False                               # polled at retry_interval_s: statvfs is cheap
        episode = (self.since_k, self.reason, self._episode_dropped, next_k)
        prev = self.path
        if not self._start_file(next_k):               # still stopped: only the reason is updated
            self._backoff()
            return False
        self._prev_path = prev
        self.state, self._resuming = WRITING, episode  # confirmed (and logged) by the first commit
        return True

    def _resumed(self) -> None:
        since, reason, dropped, next_k = self._resuming
        self._resuming = None
        self.last_stop = {"since_k": since, "resumed_k": next_k, "reason": reason, "dropped": dropped}
        self.reason, self.since_k, self._retry_s = None, None, self.retry_interval_s
        log.info("telemetry resumed at k=%d into %s (stopped since k=%s: %s; %d records dropped)",
                 next_k, self.path, since, reason, dropped)

    def status(self) -> dict:
        """What the writer does, for the daemon's ``status``: a JSON-serialisable dict.

        Keys: ``state`` (writing, stopped), ``reason`` and ``since_k`` (of a stop: the first sample
        not on disk), ``file`` (current or last), ``files`` and ``bytes_on_disk`` (this writer's files
        still on disk), ``dir_bytes`` (all piezo-rt telemetry in the directory, what the cap bounds),
        ``max_total_bytes``, ``free_bytes``, ``records_written``, ``dropped`` (by the writer while
        stopped), ``overruns`` (by the ring), ``stops``, ``last_stop`` (the last stop that ended), ``closed``.
        """
        own = self._own
        current = _HEADER_LEN + self._file_records * _ITEM + self._sidecar_bytes if self._fd >= 0 else 0
        mine = sum(own.values()) + current
        return {
            "state": self.state, "reason": self.reason, "since_k": self.since_k, "file": self.path,
            "files": len(own) + (1 if self._fd >= 0 else 0), "bytes_on_disk": mine,
            "dir_bytes": self._others_bytes + mine, "max_total_bytes": self.max_total_bytes,
            "free_bytes": self._free, "records_written": self.records_written, "dropped": self.dropped,
            "overruns": self.ring.overruns, "stops": self.stops, "last_stop": self.last_stop,
            "closed": self._closed,
        }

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
            except Exception as exc:  # noqa: BLE001 - a bug; flush handles every I/O error itself
                if type(exc) is not self._last_bug:
                    self._last_bug = type(exc)
                    log.exception("telemetry flush failed")

    def stop(self) -> None:
        """Stop the thread, drain everything left in the ring, fsync and close. Never raises."""
        if self._closed:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:
            self.flush()
        except Exception:  # noqa: BLE001 - must not keep the daemon from its summary
            log.exception("telemetry: the last flush failed")
        with self._lock:
            try:
                self._close_file(fsync=True)
            except Exception:  # noqa: BLE001
                log.exception("telemetry: closing %s failed", self.path)
            finally:
                self._closed = True
        log.info("telemetry closed: %d records in %d files (last %s), %d dropped while stopped, %d overruns%s",
                 self.records_written, len(self._own), self.path, self.dropped, self.ring.overruns,
                 f"; stopped since k={self.since_k}: {self.reason}" if self.state == STOPPED else "")

    def __enter__(self) -> "TelemetryWriter":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- flushing --------------------------------------------------------

    def flush(self) -> int:
        """Move every pending ring record to the file (or count it as dropped while stopped). Never raises.

        Returns
        -------
        int
            Number of records committed by this call.
        """
        total = 0
        with self._lock:
            if self._closed:
                return 0
            self._may_resume = True
            if self.state == WRITING and self.min_free_bytes:
                free = self._probe_free()
                if free is not None and free < self.min_free_bytes:
                    self._stop_writing(self._low_space(free), None)
            while True:
                n = int(ring_copy(self.ring.data, self.ring.idx, self._buf))
                if n == 0:
                    break
                self._rows_done = 0
                try:
                    done = self._write_rows(n)
                except Exception as exc:  # noqa: BLE001 - a bug must not stop the draining
                    log.exception("telemetry: internal error")
                    done = self._rows_done
                    self._stop_writing(f"internal error: {exc!r}", int(self._buf[min(done, n - 1), F_K]))
                if done < n:
                    if self.since_k is None:
                        self.since_k = int(self._buf[done, F_K])
                    self.dropped += n - done
                    self._episode_dropped += n - done
                ring_release(self.ring.idx, n)
                total += done
                if n < self._buf.shape[0]:
                    break
            if self.fsync_interval_s is not None and self._dirty_since_fsync and self._fd >= 0 and \
                    time.monotonic() - self._last_fsync >= self.fsync_interval_s:
                try:
                    self._fsync()
                except OSError as exc:
                    self._stop_writing(_describe(exc), None)
        return total

    def _write_rows(self, n: int) -> int:
        """Commit ``_buf[:n]``, rotating as files fill; returns how many were committed (the rest is dropped)."""
        i = 0
        while i < n:
            k = int(self._buf[i, F_K])
            if self.state == STOPPED and not self._try_resume(k):
                break
            room = (1 << 62) if self.file_bytes is None else \
                (self.file_bytes - _HEADER_LEN) // _ITEM - self._file_records
            if room <= 0:
                self._close_file(fsync=self.fsync_interval_s is not None)
                self._start_file(k)
                continue
            m = min(n - i, room)
            done = self._commit(i, m)
            i += done
            self._rows_done = i
            if done < m:
                break
        return i

    def _commit(self, i: int, n: int) -> int:
        """Write ``_buf[i:i+n]``, then the header count of the whole records written; returns that count."""
        offset = _HEADER_LEN + self._file_records * _ITEM
        written, err = _pwrite_all(self._fd, self._buf[i:i + n], offset)       # 1. data
        complete = written // _ITEM
        if complete:
            try:
                fsync_due = (self.fsync_interval_s is not None and
                             time.monotonic() - self._last_fsync >= self.fsync_interval_s)
                if fsync_due:
                    os.fsync(self._fd)                                          # data durable first
                _pwrite_or_raise(self._fd, _count_field(self._file_records + complete), _COUNT_OFFSET)  # 2.
            except OSError as exc:
                complete, err = 0, err or exc
            else:
                self._file_records += complete
                self.records_written += complete
                self._dirty_since_fsync = True
                if self._resuming is not None:
                    self._resumed()
                if fsync_due:
                    try:
                        self._fsync()
                    except OSError as exc:
                        err = err or exc
        if err is not None:
            self._stop_writing(_describe(err), int(self._buf[i + complete, F_K]) if complete < n else None)
        return complete

    def _fsync(self) -> None:
        os.fsync(self._fd)
        self._last_fsync = time.monotonic()
        self._dirty_since_fsync = False


def _mib(n) -> str:
    if n is None:
        return "unbounded"
    return f"{n / MIB:.1f} MiB" if n >= MIB else f"{n / 1024:.1f} KiB"


# --------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------


def _series_of(path: str):
    """(stem path, sequence number) of a file of a rotation series: from its sidecar, else its name."""
    try:
        side = json.loads(_read_small(sidecar_path(path)))
        return os.path.join(os.path.dirname(path), str(side["series"])), int(side["sequence"])
    except (OSError, ValueError, KeyError, TypeError, UsageError, AttributeError):
        pass
    m = re.fullmatch(r"(.+)\.(\d+)\.npy", path)
    if m:
        return m.group(1), int(m.group(2))
    return (path[:-4] if path.endswith(".npy") else path), 0


class TelemetryReader:
    """Follow telemetry from one file of a series on, reading only records not returned yet.

    Reads the header count (the committed records) and ``pread``-s just the records it needs; never
    the whole file. When the writer has moved on to the next file of the series (it exists), the
    current one is final: its last records are returned, then the next file is followed.

    Parameters
    ----------
    path : str or os.PathLike
        A telemetry file (e.g. the daemon's current one, ``record``'s reply).
    follow : bool, optional
        Follow rotation into later files of the series.

    Attributes
    ----------
    path : str
        The file being read.
    bytes_read : int
        Bytes read from disk so far (headers included).
    """

    def __init__(self, path, follow: bool = True):
        self.follow = follow
        self.bytes_read = 0
        self._fd = -1
        self._min_k = None
        self._open(os.fspath(path))
        self._stem, self._seq = _series_of(self.path)

    def _open(self, path: str) -> None:
        fd = paths.open_read(path)
        try:
            raw = _pread_exact(fd, 1 << 16, 0)
            shape, dtype, offset = _read_header(io.BytesIO(raw))
            self.bytes_read += offset
            if dtype != RECORD_DTYPE or len(shape) != 1:
                raise UsageError(f"{path}: not a piezo-rt telemetry file (dtype {dtype}, shape {shape})")
        except BaseException:
            os.close(fd)
            raise
        if self._fd >= 0:
            os.close(self._fd)
        self.path, self._fd, self._offset, self._pos = path, fd, offset, 0

    def count(self) -> int:
        """Complete records committed in the current file (header read twice alike: the writer may update it)."""
        prev = None
        for _ in range(10):
            shape, _, _ = _read_header(io.BytesIO(_pread_exact(self._fd, self._offset, 0)))
            self.bytes_read += self._offset
            if shape[0] == prev:
                break
            prev = shape[0]
        present = max(os.fstat(self._fd).st_size - self._offset, 0) // _ITEM
        return min(int(prev), present)

    def _k_at(self, i: int) -> float:
        self.bytes_read += 8
        return struct.unpack("<d", os.pread(self._fd, 8, self._offset + i * _ITEM))[0]

    def _bsearch(self, k) -> None:
        lo, hi = self._pos, self.count()
        while lo < hi:
            mid = (lo + hi) // 2
            if self._k_at(mid) < k:
                lo = mid + 1
            else:
                hi = mid
        self._pos = lo

    def seek_k(self, k) -> None:
        """Skip to the first record with a sample number ``>= k`` (binary search; here and in later files).

        If the current file starts after ``k``, earlier files of the series still on disk are searched.
        """
        self._min_k = k
        while self.follow and self._pos == 0 and self.count() > 0 and self._k_at(0) > k:
            prev = self._neighbour(after=False)
            if prev is None:
                break
            try:
                self._open(prev[1])
            except (OSError, ValueError, EOFError):
                break
            self._seq = prev[0]
        self._bsearch(k)

    def _neighbour(self, after: bool):
        """(sequence, path) of the nearest later (or earlier) file of the series on disk, or None."""
        base = os.path.basename(self._stem)
        pat = re.compile(re.escape(base) + r"(?:\.(\d+))?\.npy")
        best = None
        try:
            with os.scandir(os.path.dirname(self._stem) or ".") as it:
                for entry in it:
                    m = pat.fullmatch(entry.name)
                    if not m:
                        continue
                    seq = int(m.group(1) or 0)
                    if (seq > self._seq if after else seq < self._seq) and \
                            (best is None or (seq < best[0] if after else seq > best[0])):
                        best = (seq, entry.path)
        except OSError:
            return None
        return best

    def read(self, max_records: int = 1 << 16) -> np.ndarray:
        """Records committed since the last call (at most ``max_records``), oldest first; may be empty."""
        n = self.count() - self._pos
        if n <= 0 and self.follow:
            nxt = self._neighbour(after=True)
            if nxt is None:
                return np.empty(0, RECORD_DTYPE)
            n = self.count() - self._pos               # final now: the writer closed it before the next
            if n <= 0:
                try:
                    self._open(nxt[1])
                except (OSError, ValueError, EOFError):   # not created completely yet: next call
                    return np.empty(0, RECORD_DTYPE)
                self._seq = nxt[0]
                if self._min_k is not None:
                    self._bsearch(self._min_k)
                n = self.count() - self._pos
        n = min(max(n, 0), int(max_records))
        out = np.empty(n, RECORD_DTYPE)
        if n:
            view = memoryview(out).cast("B")
            got, off = 0, self._offset + self._pos * _ITEM
            while got < len(view):
                k = os.preadv(self._fd, [view[got:]], off + got)
                if k <= 0:
                    break
                got += k
            self.bytes_read += got
            n = got // _ITEM
            self._pos += n
            out = out[:n]
        return out

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "TelemetryReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_capture(path, rows, metadata=None) -> int:
    """Write records (``float64[n, N_FIELDS]`` ring rows or :data:`RECORD_DTYPE`) as a telemetry file of its own.

    The file is the writer's format (``np.load`` reads it), created exclusively with
    :func:`piezo_rt.paths.open_file` (0640, no symlink), with a JSON sidecar naming it: it counts as
    piezo-rt telemetry for ``daemon.telemetry_max_total_mb`` (retention may delete it, oldest first).
    Used for the trip capture (``daemon.trip_capture_s``). Returns the records written; raises ``OSError``
    or :class:`~piezo_rt.errors.UsageError`.
    """
    path = os.fspath(path)
    rows = np.ascontiguousarray(rows)
    if rows.dtype.names is None:
        rows = np.ascontiguousarray(rows, dtype=np.float64).reshape(-1, N_FIELDS).view(RECORD_DTYPE).reshape(-1)
    rows = np.ascontiguousarray(rows, dtype=RECORD_DTYPE)
    side = {"format": "npy-1.0 structured array (complete)", "writer": "piezo_rt.runtime.telemetry.write_capture",
            "file": os.path.basename(path), "fields": list(FIELDS), "dtype": RECORD_DTYPE.descr, "units": UNITS,
            "flag_bits": FLAG_NAMES, "created_unix_s": time.time(), "pid": os.getpid(), "metadata": metadata or {}}
    fd = paths.open_file(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    try:
        _pwrite_or_raise(fd, _header_bytes(len(rows)), 0)
        _pwrite_or_raise(fd, rows, _HEADER_LEN)
        os.fsync(fd)
        _write_atomic(sidecar_path(path), (json.dumps(side, indent=2, default=str) + "\n").encode("utf-8"))
    except BaseException:
        os.close(fd)
        _unlink_quietly(path)
        raise
    os.close(fd)
    return len(rows)


class RecordFile:
    """A ``.npy`` of :data:`RECORD_DTYPE` written as records come, put in place at the end (``record --out``).

    A hidden temporary file is created at once in ``directory`` (0640, :func:`piezo_rt.paths.open_file`),
    so an unwritable destination fails before anything waits; :meth:`commit` renames it onto the target.

    Parameters
    ----------
    directory : str or os.PathLike
    """

    def __init__(self, directory):
        self.tmp = os.path.join(os.fspath(directory), f".piezo-rt-record-{os.getpid()}.npy.tmp")
        _unlink_quietly(self.tmp)                          # ours, left by a killed run with this pid
        self._fd = paths.open_file(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
        self.count = 0
        try:
            _pwrite_or_raise(self._fd, _HEADER, 0)
        except BaseException:
            self.discard()
            raise

    def append(self, rows) -> None:
        """Append structured records (raises ``OSError`` on a write error)."""
        rows = np.ascontiguousarray(rows, dtype=RECORD_DTYPE)
        if len(rows):
            _pwrite_or_raise(self._fd, rows, _HEADER_LEN + self.count * _ITEM)
            self.count += len(rows)

    def commit(self, target) -> None:
        """Write the count, close, and rename onto ``target``."""
        _pwrite_or_raise(self._fd, _count_field(self.count), _COUNT_OFFSET)
        os.close(self._fd)
        self._fd = -1
        os.replace(self.tmp, os.fspath(target))

    def discard(self) -> None:
        """Close and delete the temporary file."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        _unlink_quietly(self.tmp)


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


def judge_records(e_nm, u_v, yr_nm, flags, t_s, period_s, reference_period_s, disturbed=None):
    """:func:`piezo_rt.metrics.judge` of recorded samples (the daemon's status, the offline runs).

    Slew-limited from their ``flags``; ``disturbed`` (default: within
    :func:`~piezo_rt.metrics.after` a late or resumed sample) left out of the verdict; the span of
    ``yr_nm`` (nm); the reference's periods folded on ``t_s`` (s).
    """
    flags = np.asarray(flags).astype(np.int64)
    if disturbed is None:
        disturbed = metrics.after((flags & (FLAG_LATE | FLAG_RESUME)) != 0, period_s)
    return metrics.judge(e_nm, u_v, (flags & FLAG_SLEW) != 0, period_s, reference_period_s, disturbed=disturbed,
                         span_nm=float(np.ptp(yr_nm)) if len(yr_nm) else 0.0, t_s=t_s)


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
