"""Telemetry to disk: the writer thread that drains the ring into crash-safe ``.npy`` files, and capture files.

The :class:`TelemetryWriter` thread appends the ring's records to a ``.npy`` file whose header count
is rewritten in place only after the records it covers are written, so ``np.load`` reads the file
at any instant, even after a SIGKILL. It rotates files by size, keeps the directory under a cap
(oldest first, :func:`telemetry_files`), and stops writing (the loop keeps running) on low free
space or a write error, reporting since which sample. :func:`write_capture` writes a file of given
records (the trip capture), :class:`RecordFile` one filled as records come (``record --out``).
Format, rotation and retention are specified in ``docs/telemetry.md``.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import secrets
import stat
import sys
import threading
import time

import numpy as np

from .. import paths
from ..control.layout import FLAG_NAMES
from ..errors import UsageError
from .layout import F_K, FIELDS, N_FIELDS, UNITS
from .recfile import (COUNT_OFFSET, HEADER, HEADER_LEN, ITEM_BYTES, MIB, RECORD_DTYPE, count_field,
                      describe_write_error, header_bytes, is_writer_header, pwrite_all, pwrite_or_raise,
                      read_small, series_path, sidecar_path, to_records, unlink_quietly, write_atomic)
from .ring import Ring, ring_copy, ring_release


log = logging.getLogger(__name__)

#: writer states (:meth:`TelemetryWriter.status`)
WRITING = "writing"
STOPPED = "stopped"


def free_bytes(path) -> int | None:
    """Bytes available to us on the file system of ``path`` (statvfs ``f_bavail * f_frsize``); None if unknown."""
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return int(st.f_bavail) * int(st.f_frsize)


def telemetry_files(directory) -> list:
    """The piezo-rt telemetry files in ``directory``, oldest first: what retention may delete.

    A file is ours only if it is a regular ``*.npy`` owned by us with one link, starts with the
    writer's fixed-width header, and has a JSON sidecar naming it. Anything else (``daemon.log``,
    ``record --out`` copies (their sidecar says ``kind: record``), ``np.save`` files, links) is never
    counted nor deleted.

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
            if not is_writer_header(read_small(entry.path, HEADER_LEN)):
                continue
            meta = json.loads(read_small(side))
            if meta.get("file") != name or meta.get("kind") == RECORD_KIND:
                continue
        except (OSError, ValueError, UsageError, AttributeError):
            continue
        out.append({"path": entry.path, "mtime_ns": st.st_mtime_ns, "bytes": st.st_size + sst.st_size})
    out.sort(key=lambda f: (f["mtime_ns"], f["path"]))
    return out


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
        if file_bytes is not None and file_bytes < HEADER_LEN + ITEM_BYTES:
            raise ValueError(f"file_bytes must hold at least one record ({HEADER_LEN + ITEM_BYTES} bytes)")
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
        self._buf = np.empty((ring.capacity, N_FIELDS), dtype=np.float64)   # ring rows
        self._rec = np.empty(ring.capacity, RECORD_DTYPE)                  # the same as file records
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
        return sidecar_bytes(path, "telemetry", "npy-1.0 structured array; header count updated in place after each "
                             "flush; bytes beyond it are an unfinished flush", "piezo_rt.runtime.writer",
                             self._metadata, series=os.path.basename(series_path(self.first_path, 1))[:-len(".1.npy")],
                             sequence=seq, sample_rate_hz=self._sample_rate_hz)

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
                self._stop_writing(describe_write_error(exc), next_k)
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
            pwrite_or_raise(fd, HEADER, 0)
            write_atomic(sidecar_path(path), side)
        except BaseException:
            os.close(fd)
            unlink_quietly(path)                      # an empty file holds nothing worth keeping
            raise
        self._fd = fd

    def _close_file(self, fsync: bool, truncate: bool = False) -> None:
        if self._fd < 0:
            return
        fd, self._fd = self._fd, -1
        size = HEADER_LEN + self._file_records * ITEM_BYTES
        try:
            if truncate:
                os.ftruncate(fd, size)                 # drop a partial record, give the space back
            if fsync:
                os.fsync(fd)
        except OSError as exc:
            log.warning("telemetry: %s: %s at close", self.path, describe_write_error(exc))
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
            unlink_quietly(sidecar_path(f["path"]))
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
                    unlink_quietly(p)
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
        current = HEADER_LEN + self._file_records * ITEM_BYTES + self._sidecar_bytes if self._fd >= 0 else 0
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
                    self._stop_writing(describe_write_error(exc), None)
        return total

    def _write_rows(self, n: int) -> int:
        """Commit ``_buf[:n]``, rotating as files fill; returns how many were committed (the rest is dropped)."""
        i = 0
        while i < n:
            k = int(self._buf[i, F_K])
            if self.state == STOPPED and not self._try_resume(k):
                break
            room = (1 << 62) if self.file_bytes is None else \
                (self.file_bytes - HEADER_LEN) // ITEM_BYTES - self._file_records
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
        offset = HEADER_LEN + self._file_records * ITEM_BYTES
        written, err = pwrite_all(self._fd, to_records(self._buf[i:i + n], self._rec), offset)   # 1. data
        complete = written // ITEM_BYTES
        if complete:
            try:
                fsync_due = (self.fsync_interval_s is not None and
                             time.monotonic() - self._last_fsync >= self.fsync_interval_s)
                if fsync_due:
                    os.fsync(self._fd)                                          # data durable first
                pwrite_or_raise(self._fd, count_field(self._file_records + complete), COUNT_OFFSET)  # 2.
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
            self._stop_writing(describe_write_error(err), int(self._buf[i + complete, F_K]) if complete < n else None)
        return complete

    def _fsync(self) -> None:
        os.fsync(self._fd)
        self._last_fsync = time.monotonic()
        self._dirty_since_fsync = False


def _mib(n) -> str:
    if n is None:
        return "unbounded"
    return f"{n / MIB:.1f} MiB" if n >= MIB else f"{n / 1024:.1f} KiB"



#: ``kind`` in the sidecar of a ``record --out`` file: the user's, never counted nor deleted by retention
RECORD_KIND = "record"


def sidecar_bytes(path, kind: str, fmt: str, writer: str, metadata=None, **extra) -> bytes:
    """The JSON sidecar of a file of records: its name, the fields, their dtype and units, the flag bits.

    ``kind``: ``telemetry`` (the writer's series), ``trip capture`` or :data:`RECORD_KIND`; ``extra`` keys
    follow the common ones, then ``metadata`` (the caller's, JSON-serialisable).
    """
    side = {"format": fmt, "writer": writer, "kind": kind, "file": os.path.basename(os.fspath(path)), **extra,
            "fields": list(FIELDS), "dtype": RECORD_DTYPE.descr, "units": UNITS, "flag_bits": FLAG_NAMES,
            "created_unix_s": time.time(), "pid": os.getpid(), "metadata": metadata or {}}
    return (json.dumps(side, indent=2, default=str) + "\n").encode("utf-8")


def _fallback_names(path: str):
    """``path``, then ``<stem>-<8 random hex>.npy`` names: a name planted in advance cannot take a file's place."""
    yield path
    stem = path[:-4] if path.endswith(".npy") else path
    for _ in range(8):
        yield f"{stem}-{secrets.token_hex(4)}.npy"


def write_capture(path, rows, metadata=None) -> str:
    """Write records (``float64[n, N_FIELDS]`` ring rows or records) as a telemetry file of its own; returns its path.

    The file is the writer's format (``np.load`` reads it), created exclusively with
    :func:`piezo_rt.paths.open_file` (``O_EXCL``, ``O_NOFOLLOW``, 0640), with a JSON sidecar naming it: it
    counts as piezo-rt telemetry for ``daemon.telemetry_max_total_mb`` (retention may delete it, oldest
    first). A name already taken (a file, a symbolic link, a directory at the file's or its sidecar's
    name, planted in advance or not) is never written through nor replaced: the file gets a fallback
    name ``<stem>-<random>.npy`` instead, which is returned. Used for the trip capture
    (``daemon.trip_capture_s``). Raises ``OSError`` or :class:`~piezo_rt.errors.UsageError`.
    """
    rows = to_records(rows)
    err = None
    for name in _fallback_names(os.fspath(path)):
        if os.path.lexists(sidecar_path(name)):
            err = FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), sidecar_path(name))
            continue
        try:
            fd = paths.open_file(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
        except FileExistsError as exc:                 # a planted name: the next one
            err = exc
            continue
        try:
            pwrite_or_raise(fd, header_bytes(len(rows)), 0)
            pwrite_or_raise(fd, rows, HEADER_LEN)
            os.fsync(fd)
            write_atomic(sidecar_path(name), sidecar_bytes(name, "trip capture", "npy-1.0 structured array "
                                                           "(complete)", "piezo_rt.runtime.writer.write_capture",
                                                           metadata))
        except OSError as exc:                         # e.g. a directory planted at the sidecar's name
            os.close(fd)
            unlink_quietly(name)
            err = exc
            continue
        except BaseException:
            os.close(fd)
            unlink_quietly(name)
            raise
        os.close(fd)
        return name
    raise err


class RecordFile:
    """A ``.npy`` of :data:`RECORD_DTYPE` written as records come, put in place at the end (``record --out``).

    A hidden temporary file is created at once in ``directory`` (0640, :func:`piezo_rt.paths.open_file`),
    so an unwritable destination fails before anything waits; :meth:`commit` puts it at the target with
    a JSON sidecar ``<target>.json`` (``kind: record``: retention never counts nor deletes it).

    Parameters
    ----------
    directory : str or os.PathLike
    """

    def __init__(self, directory):
        self.tmp = os.path.join(os.fspath(directory), f".piezo-rt-record-{os.getpid()}.npy.tmp")
        unlink_quietly(self.tmp)                          # ours, left by a killed run with this pid
        self._fd = paths.open_file(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
        self.count = 0
        try:
            pwrite_or_raise(self._fd, HEADER, 0)
        except BaseException:
            self.discard()
            raise

    def append(self, rows) -> None:
        """Append records (raises ``OSError`` on a write error)."""
        rows = rows if getattr(rows, "dtype", None) == RECORD_DTYPE else to_records(rows)
        if len(rows):
            pwrite_or_raise(self._fd, rows, HEADER_LEN + self.count * ITEM_BYTES)
            self.count += len(rows)

    def commit(self, target, force: bool = False, metadata=None) -> None:
        """Write the count, fsync, close, and put the file at ``target``, then its sidecar.

        Without ``force`` an existing ``target`` (or its sidecar) is never replaced: ``FileExistsError``
        (the file is linked, which fails on any existing name, then the temporary name removed); the
        records stay in the temporary file, and ``commit`` may be called again with another name.
        """
        target = os.fspath(target)
        side = sidecar_bytes(target, RECORD_KIND, "npy-1.0 structured array (complete)",
                             "piezo_rt.runtime.writer.RecordFile", metadata, records=self.count)
        if not force and os.path.lexists(sidecar_path(target)):
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), sidecar_path(target))
        if self._fd >= 0:                              # once: a commit refused by a taken name can be repeated
            pwrite_or_raise(self._fd, count_field(self.count), COUNT_OFFSET)
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1
        if force:
            os.replace(self.tmp, target)
        else:
            try:
                os.link(self.tmp, target, follow_symlinks=False)   # EEXIST on any name there, a symlink too
            except FileExistsError:
                raise
            except OSError:                            # no hard links (vfat, some network file systems)
                if os.path.lexists(target):
                    raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), target) from None
                os.rename(self.tmp, target)
            unlink_quietly(self.tmp)
        write_atomic(sidecar_path(target), side)

    def discard(self) -> None:
        """Close and delete the temporary file."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        unlink_quietly(self.tmp)
