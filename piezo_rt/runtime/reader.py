"""Reading telemetry files: a whole file at once, or following a live rotation series record by record.

:func:`read` loads a file (``np.load`` with a repair for a header that claims more records than a
power loss left); :class:`TelemetryReader` follows the files of a series as the writer
(:mod:`piezo_rt.runtime.writer`) rotates them, reading only the records it has not returned yet.
The format is :mod:`piezo_rt.runtime.recfile`'s (``docs/telemetry.md``).
"""

from __future__ import annotations

import io
import json
import logging
import os
import re

import numpy as np

from .. import paths
from ..errors import UsageError
from .recfile import LEGACY_DTYPE, RECORD_DTYPE, pread_exact, read_npy_header, read_small, sidecar_path, to_records


log = logging.getLogger(__name__)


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
        shape, _, _ = read_npy_header(io.BytesIO(pread_exact(fd, 1 << 16, 0)))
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
        (of :data:`~piezo_rt.runtime.recfile.LEGACY_DTYPE`, all float64, for a file of an earlier version)
    """
    try:
        return np.load(path, mmap_mode="r" if mmap else None)
    except ValueError:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            shape, dtype, offset = read_npy_header(f)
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


def _series_of(path: str):
    """(stem path, sequence number) of a file of a rotation series: from its sidecar, else its name."""
    try:
        side = json.loads(read_small(sidecar_path(path)))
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
            raw = pread_exact(fd, 1 << 16, 0)
            shape, dtype, offset = read_npy_header(io.BytesIO(raw))
            self.bytes_read += offset
            if dtype not in (RECORD_DTYPE, LEGACY_DTYPE) or len(shape) != 1:
                raise UsageError(f"{path}: not a piezo-rt telemetry file (dtype {dtype}, shape {shape})")
        except BaseException:
            os.close(fd)
            raise
        if self._fd >= 0:
            os.close(self._fd)
        self.path, self._fd, self._offset, self._pos = path, fd, offset, 0
        self._dtype, self._item = dtype, dtype.itemsize        # a legacy file's records are converted when read

    def count(self) -> int:
        """Complete records committed in the current file (header read twice alike: the writer may update it)."""
        prev = None
        for _ in range(10):
            shape, _, _ = read_npy_header(io.BytesIO(pread_exact(self._fd, self._offset, 0)))
            self.bytes_read += self._offset
            if shape[0] == prev:
                break
            prev = shape[0]
        present = max(os.fstat(self._fd).st_size - self._offset, 0) // self._item
        return min(int(prev), present)

    def _k_at(self, i: int) -> float:
        kt = self._dtype["k"]                             # the first field: int64 (float64 in a legacy file)
        self.bytes_read += kt.itemsize
        raw = os.pread(self._fd, kt.itemsize, self._offset + i * self._item)
        return np.frombuffer(raw, dtype=kt)[0].item()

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
        out = np.empty(n, self._dtype)
        if n:
            view = memoryview(out).cast("B")
            got, off = 0, self._offset + self._pos * self._item
            while got < len(view):
                k = os.preadv(self._fd, [view[got:]], off + got)
                if k <= 0:
                    break
                got += k
            self.bytes_read += got
            n = got // self._item
            self._pos += n
            out = out[:n]
        return out if self._dtype == RECORD_DTYPE else to_records(out)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "TelemetryReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
