"""One daemon per device: an ``flock``-based device lock.

:class:`DeviceLock` takes an exclusive, non-blocking ``flock`` on a lock file
(``<daemon.lock_dir>/<device>.lock``) and writes the holder's pid into
it. Because ``flock`` locks belong to the open file description, the kernel
releases the lock when the holding process dies for any reason (including
SIGKILL), so a crashed daemon never leaves a stale lock behind; the pid left
in the file is informational only and never trusted for the decision.

Inheritance caveats: a child created with ``fork()`` *without* ``exec``
(e.g. ``multiprocessing`` with the fork start method) shares the open file
description and keeps the device locked until it exits too. A child that
execs drops the lock, but only once its ``exec`` has completed; the kernel
resumes a ``vfork``/``posix_spawn`` parent slightly before it closes the
close-on-exec descriptors, so for a few microseconds after ``Popen()``
returns the child may still appear as a holder.

The lock file is deliberately never unlinked: removing it would let a second
process lock a fresh inode while a third still holds the old one. It is opened
with :func:`piezo_rt.paths.open_file` (close-on-exec, so helper processes spawned
by the daemon do not inherit and prolong the lock): in a checked directory,
never through a symbolic link, and only if it is a regular file of ours with one
link, so it is never someone else's file that gets truncated. New files are 0640.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os

from .. import paths
from ..errors import UsageError

__all__ = ["DeviceBusy", "DeviceLock"]

log = logging.getLogger(__name__)


class DeviceBusy(UsageError):
    """The device is already driven by another piezo-rt process.

    Attributes
    ----------
    device : str
    lock_path : str
    pid : int or None
        Pid recorded by the holder (``None`` if it could not be read).
    """

    def __init__(self, device: str, lock_path: str, pid: int | None):
        self.device = device
        self.lock_path = lock_path
        self.pid = pid
        who = f"piezo-rt pid {pid}" if pid is not None else "another piezo-rt process"
        super().__init__(f"device {device} is already driven by {who} (lock {lock_path})")


class DeviceLock:
    """Exclusive per-device lock, usable as a context manager.

    Parameters
    ----------
    path : str or os.PathLike
        Lock file path. Its parent directory is created (0750) if missing and
        checked (:func:`piezo_rt.paths.secure_dir`).
    device : str, optional
        Device name used in messages (default: the file name without
        ``.lock``).

    Examples
    --------
    >>> with DeviceLock.for_device("Dev1"):        # doctest: +SKIP
    ...     run_daemon()

    Raises
    ------
    DeviceBusy
        From :meth:`acquire` / ``__enter__`` if another process holds it.
    """

    def __init__(self, path, device: str | None = None):
        self.path = os.fspath(path)
        if device is None:
            base = os.path.basename(self.path)
            device = base[:-5] if base.endswith(".lock") else base
        self.device = device
        self._fd: int | None = None

    @classmethod
    def for_device(cls, device: str, lock_dir: str) -> "DeviceLock":
        """Lock for ``<lock_dir>/<device>.lock``.

        Parameters
        ----------
        device : str
            DAQ device name, e.g. ``"Dev1"`` (``/`` is replaced by ``_``).
        lock_dir : str
            Directory of the lock files (``daemon.lock_dir``).
        """
        safe = device.replace(os.sep, "_")
        return cls(os.path.join(lock_dir, safe + ".lock"), device=device)

    @property
    def locked(self) -> bool:
        """Whether this object currently holds the lock."""
        return self._fd is not None

    def acquire(self) -> "DeviceLock":
        """Take the lock without blocking. Returns ``self``.

        Raises
        ------
        DeviceBusy
            If another open file description holds the lock (another process,
            or another ``DeviceLock`` on the same path in this process).
        UsageError
            If the directory or the file is not one we may trust (a symbolic
            link, someone else's, hard-linked, not a regular file).
        """
        if self._fd is not None:
            raise RuntimeError(f"{self.path} already locked by this object")
        paths.secure_dir(os.path.dirname(os.path.abspath(self.path)))
        fd = paths.open_file(self.path, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_pid(fd)
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise DeviceBusy(self.device, self.path, holder) from None
            raise
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        log.info("locked device %s (%s)", self.device, self.path)
        return self

    def release(self) -> None:
        """Release the lock (idempotent). The lock file itself is kept."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)         # no stale pid for the next reader
        except OSError:
            pass
        finally:
            os.close(fd)                # closing the last fd drops the flock
        log.info("released device %s (%s)", self.device, self.path)

    def __enter__(self) -> "DeviceLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self):
        if getattr(self, "_fd", None) is not None:
            self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None
