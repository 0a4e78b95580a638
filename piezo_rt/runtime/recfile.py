"""The telemetry file format: the record dtype, the ``.npy`` header whose count is updated in place, names.

A telemetry file is a ``.npy`` (version 1.0) of :data:`RECORD_DTYPE` records with a fixed-width,
space-padded count in its header (:func:`header_bytes`, :data:`COUNT_OFFSET`) and a JSON sidecar
(:func:`sidecar_path`); the files of a rotation series are named by :func:`series_path`. Also the
whole-buffer ``pread``/``pwrite`` and the atomic small-file write the writer and the reader share.
Specified in ``docs/telemetry.md`` (file format).
"""

from __future__ import annotations

import errno
import os

import numpy as np

from .. import paths
from .layout import FIELDS, RECORD_FIELDS

#: Structured dtype of one on-disk record: the types of :data:`~piezo_rt.runtime.layout.RECORD_FIELDS`
#: (``k`` int64, ``flags`` uint16, ``t_s`` float64, the others float32; 58 bytes), packed, little-endian.
RECORD_DTYPE = np.dtype([(name, dtype) for name, _, dtype in RECORD_FIELDS])
#: The record of files written before: every field a float64 (104 bytes). Read, and retention counts them.
LEGACY_DTYPE = np.dtype([(name, "<f8") for name in FIELDS])

_SHAPE_WIDTH = 20          # digits of the in-place updatable record count
_HEADER_ALIGN = 128        # header padded to a multiple of this (npy needs 64)

#: bytes in a MiB (the unit of ``daemon.telemetry_*_mb``)
MIB = 1 << 20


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


def header_bytes(count: int, dtype=RECORD_DTYPE) -> bytes:
    """``.npy`` v1.0 header with a fixed-width, in-place updatable count."""
    d = ("{'descr': %r, 'fortran_order': False, 'shape': (%*d,), }"
         % (dtype.descr, _SHAPE_WIDTH, count))
    prefix = 10  # magic (6) + version (2) + header length (2)
    total = prefix + len(d) + 1
    total = -(-total // _HEADER_ALIGN) * _HEADER_ALIGN
    text = d + " " * (total - prefix - len(d) - 1) + "\n"
    if len(text) > 0xFFFF:  # pragma: no cover - cannot happen for 13 fields
        raise ValueError("header too long for npy v1.0")
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin1")


#: the header of a file of no records yet
HEADER = header_bytes(0)
HEADER_LEN = len(HEADER)
COUNT_OFFSET = HEADER.index(b"'shape': (") + len(b"'shape': (")  # 20-digit field
ITEM_BYTES = RECORD_DTYPE.itemsize
assert HEADER_LEN % _HEADER_ALIGN == 0


def count_field(count: int) -> bytes:
    """The header's record count as its fixed-width field (written in place at :data:`COUNT_OFFSET`)."""
    return b"%*d" % (_SHAPE_WIDTH, count)


_WRITER_HEADERS = (HEADER, header_bytes(0, LEGACY_DTYPE))


def is_writer_header(raw: bytes) -> bool:
    """Whether ``raw`` starts with the writer's fixed-width header (any count; this record or the legacy one)."""
    for head in _WRITER_HEADERS:
        at = head.index(b"'shape': (") + len(b"'shape': (")
        end = at + _SHAPE_WIDTH
        if (len(raw) >= len(head) and raw[:at] == head[:at] and raw[end:len(head)] == head[end:]
                and raw[at:end].strip().isdigit()):
            return True
    return False


def to_records(rows, out=None) -> np.ndarray:
    """Records of :data:`RECORD_DTYPE` from ring rows (``float64[n, N_FIELDS]``) or records of another dtype.

    ``k`` and ``flags`` hold integers in the ring (exact in a float64); each field is cast to its on-disk
    type. ``out``: a preallocated record array of at least ``n`` (no allocation); returns ``out[:n]``.
    """
    rows = np.asarray(rows)
    n = len(rows)
    out = np.empty(n, RECORD_DTYPE) if out is None else out[:n]
    if rows.dtype.names is None:
        rows = rows.reshape(n, len(FIELDS))
        for c, name in enumerate(FIELDS):
            out[name] = rows[:, c]
    else:
        for name in FIELDS:
            out[name] = rows[name]
    return out


def read_npy_header(f):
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


def pread_exact(fd: int, n: int, offset: int) -> bytes:
    """Up to ``n`` bytes at ``offset`` (fewer only at the end of the file)."""
    parts = []
    while n > 0:
        b = os.pread(fd, n, offset)
        if not b:
            break
        parts.append(b)
        n -= len(b)
        offset += len(b)
    return b"".join(parts)


def read_small(path, limit: int = 1 << 20) -> bytes:
    """The first ``limit`` bytes of a file (a buffer of the file's size: no large transient allocation)."""
    fd = paths.open_read(path)
    try:
        return pread_exact(fd, min(os.fstat(fd).st_size, limit), 0)
    finally:
        os.close(fd)


def pwrite_all(fd: int, buf, offset: int):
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


def pwrite_or_raise(fd: int, buf, offset: int) -> None:
    """:func:`pwrite_all`, raising its ``OSError``."""
    _, exc = pwrite_all(fd, buf, offset)
    if exc is not None:
        raise exc


def describe_write_error(exc: BaseException) -> str:
    """One line for a write error: ``write failed: ENOSPC (No space left on device)``."""
    if isinstance(exc, OSError) and exc.errno:
        return f"write failed: {errno.errorcode.get(exc.errno, exc.errno)} ({exc.strerror})"
    return f"write failed: {exc}"


def write_atomic(target: str, data: bytes) -> None:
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
        unlink_quietly(tmp)
        raise


def unlink_quietly(path) -> None:
    """Delete ``path`` if it can be deleted; never raises."""
    try:
        os.unlink(path)
    except OSError:
        pass
