"""One daemon per device, machine-wide: an ``flock`` on a file named after the device's identity.

The lock file is ``<system dir>/<identity>.lock`` (:func:`piezo_rt.paths.system_dir`: ``/run/lock/piezo-rt``
for every user and every config, whatever their ``daemon.lock_dir``); the identity is the device's serial
number on NI-DAQmx (``ni-<serial>``: the same board under any name), ``sim-<device>`` on the simulated
backend (:func:`device_identity`). Root's daemon and a user's, started from any directory, meet at the same
file, so the second one is refused (:class:`~piezo_rt.errors.DeviceBusy`, exit 2, naming the holder's pid).
The trip latch (:mod:`piezo_rt.daemon.latch`) lives beside it.

:class:`DeviceLock` takes an exclusive, non-blocking ``flock`` on the file. Because ``flock`` locks belong
to the open file description, the kernel releases the lock when the holding process dies for any reason
(including SIGKILL), so a crashed daemon never leaves a stale lock behind. The holder's pid is read from
the kernel (``/proc/locks``), else from the file (the holder writes it there when the file is its own).

The directory is shared (mode 1777, sticky): the first user to lock a device creates its file (0644: others
may open it to lock it, not write it); another user's daemon opens that file read-only, which is all
``flock`` needs. Nobody can remove or replace another's file in a sticky directory. The file is opened
without following a symbolic link, must be a regular file with one link, and is deliberately never
unlinked: removing it would let a second process lock a fresh inode while a third still holds the old one.
(A local user can always deny a device by holding its lock: the refusal names the pid.)

Inheritance caveats: a child created with ``fork()`` *without* ``exec`` shares the open file description
and keeps the device locked until it exits too. A child that execs drops the lock (close-on-exec), but
only once its ``exec`` has completed.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import re
import stat

from .. import paths
from ..errors import DeviceBusy, DriverError, UsageError

__all__ = ["DeviceBusy", "DeviceLock", "device_identity", "device_lock"]

log = logging.getLogger(__name__)

#: mode of a new lock file: others open it read-only to lock it
LOCK_FILE_MODE = 0o644


def device_identity(daq) -> str:
    """The name the lock and the latch of a ``daq:`` section's device go by.

    ``sim-<device>`` on the simulated backend; ``ni-<serial, 8 hex digits>`` on NI-DAQmx (the driver's
    ``DAQmx_Dev_SerialNum``: one board is one lock, whatever it is called); ``ni-name-<device>`` for a
    device without a serial number (0: NI MAX's simulated devices) or when no driver can be loaded (then
    nothing can drive the device either: the backend's open fails, exit 3).

    Raises
    ------
    DriverError
        If the driver answers but does not know the device (exit 3, before anything is touched).
    """
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", daq.device.strip()) or "_"
    if daq.backend != "daqmx":
        return f"sim-{name}"
    try:
        import nidaqmx.system
        from nidaqmx.errors import DaqError, DaqNotFoundError, DaqNotSupportedError
    except ImportError:
        return f"ni-name-{name}"
    try:
        serial = int(nidaqmx.system.Device(daq.device).serial_num)
    except (DaqNotFoundError, DaqNotSupportedError, OSError) as exc:    # no loadable libnidaqmx
        log.info("no NI-DAQmx driver (%s): the lock of %s goes by its name", " ".join(str(exc).split()), daq.device)
        return f"ni-name-{name}"
    except DaqError as exc:
        raise DriverError(f"daq.device: {daq.device!r}: cannot read its serial number (DAQmx "
                          f"{exc.error_code}): {' '.join(str(exc).split())[:200]}") from None
    return f"ni-{serial:08X}" if serial else f"ni-name-{name}"


def device_lock(daq) -> "DeviceLock":
    """The machine-wide :class:`DeviceLock` of a ``daq:`` section's device (not yet acquired)."""
    ident = device_identity(daq)
    return DeviceLock(paths.system_dir() / f"{ident}.lock", device=ident)


class DeviceLock:
    """Exclusive per-device lock, usable as a context manager.

    Parameters
    ----------
    path : str or os.PathLike
        Lock file path; its directory is made if missing and checked: the system dir as
        :func:`piezo_rt.paths.secure_system_dir` does (1777), any other as :func:`piezo_rt.paths.secure_dir`.
    device : str, optional
        Device identity used in messages (default: the file name without ``.lock``).

    Examples
    --------
    >>> with device_lock(cfg.daq):        # doctest: +SKIP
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
        self._own_file = False

    @property
    def locked(self) -> bool:
        """Whether this object currently holds the lock."""
        return self._fd is not None

    def acquire(self) -> "DeviceLock":
        """Take the lock without blocking. Returns ``self``.

        Raises
        ------
        DeviceBusy
            If another open file description holds the lock (another process, or another ``DeviceLock`` on
            the same path in this process).
        UsageError
            If the directory or the file is not one we may trust (a symbolic link, hard-linked, not a
            regular file, a directory others may write and that is not sticky).
        """
        if self._fd is not None:
            raise RuntimeError(f"{self.path} already locked by this object")
        parent = os.path.dirname(os.path.abspath(self.path))
        if os.path.abspath(paths.system_dir()) == parent:
            paths.secure_system_dir()
        else:
            paths.secure_dir(parent)
        fd, self._own_file = _open_lock_file(self.path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = holder_pid(fd)
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise DeviceBusy(self.device, self.path, holder) from None
            raise
        if self._own_file:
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
            if self._own_file:
                os.ftruncate(fd, 0)         # no stale pid for the next reader
        except OSError:
            pass
        finally:
            os.close(fd)                    # closing the last fd drops the flock
        log.info("released device %s (%s)", self.device, self.path)

    def __enter__(self) -> "DeviceLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self):
        if getattr(self, "_fd", None) is not None:
            self.release()


def _open_lock_file(path):
    """Open (or create, 0644) the lock file, never through a symbolic link; ``(fd, whether it is ours)``."""
    flags = os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
    for _ in range(8):                 # create and open race with another process doing the same
        try:
            try:
                fd = os.open(path, os.O_RDWR | flags)
            except PermissionError:    # another user's file: read-only is enough for flock
                fd = os.open(path, os.O_RDONLY | flags)
        except FileNotFoundError:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | flags, LOCK_FILE_MODE)
                os.fchmod(fd, LOCK_FILE_MODE)       # not narrowed by the umask: others must open it
            except FileExistsError:
                continue
            except OSError as exc:
                raise UsageError(f"{path}: cannot create the lock file: {exc.strerror}") from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise UsageError(f"{path}: refusing to open a symbolic link as the lock file") from None
            raise UsageError(f"{path}: cannot open the lock file: {exc.strerror}") from None
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise UsageError(f"{path}: the lock file is not a regular file")
            if st.st_nlink != 1:
                raise UsageError(f"{path}: the lock file has {st.st_nlink} hard links: refusing it")
        except BaseException:
            os.close(fd)
            raise
        return fd, st.st_uid == os.geteuid()
    raise UsageError(f"{path}: the lock file keeps appearing and disappearing: refusing it")


def holder_pid(fd: int) -> int | None:
    """The pid holding an ``flock`` on the file open at ``fd``: the kernel's (``/proc/locks``), else the file's."""
    st = os.fstat(fd)
    want = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        with open("/proc/locks") as f:
            for line in f:
                part = line.split()
                if len(part) >= 6 and part[1] == "FLOCK" and part[2] != "->" and part[5] == want:
                    return int(part[4])
    except (OSError, ValueError):
        pass
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None
