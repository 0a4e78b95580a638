"""Where the daemon keeps its files, and how it opens them as if someone hostile had prepared the directory.

Defaults, for a config's empty ``daemon.socket_path``, ``telemetry_dir``:

- runtime dir (socket ``control.sock``): ``$RUNTIME_DIRECTORY`` (systemd's
  ``RuntimeDirectory=``); root: ``/run/piezo-rt``; a user: ``$XDG_RUNTIME_DIR/piezo-rt``.
- state dir (``telemetry/``, the last daemon's record for ``piezo-rt-zero``): ``$STATE_DIRECTORY``
  (systemd's ``StateDirectory=``); root: ``/var/lib/piezo-rt``; a user: ``$XDG_STATE_HOME/piezo-rt``
  (``~/.local/state``).
- system dir (the device locks and the trip latches, one for every user and config): ``/run/lock/piezo-rt``
  (:func:`system_dir`; ``$PIEZO_RT_SYSTEM_DIR`` overrides it, for test suites run side by side).

Every directory is checked before use (:func:`secure_dir`): it must be a real
directory (not a symlink), owned by us or root, and not writable by others
unless it is sticky. Every file is opened with ``O_NOFOLLOW | O_CLOEXEC``
(:func:`open_file`) and checked after opening: a regular file, owned by us,
one link. Files are created 0640, directories 0750. Files another user may own (a daemon's telemetry read
by a member of its group) are opened for reading with :func:`open_read`.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from .errors import UsageError

FILE_MODE = 0o640
DIR_MODE = 0o750


def _is_root():
    return os.geteuid() == 0


def runtime_dir():
    """The default directory of the control socket."""
    if os.environ.get("RUNTIME_DIRECTORY"):                 # systemd's RuntimeDirectory=
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0])
    if _is_root():
        return Path("/run/piezo-rt")
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "piezo-rt"
    return Path(f"/tmp/piezo-rt-{os.geteuid()}")             # no session: checked like any other (secure_dir)


def state_dir():
    """The default directory of the telemetry."""
    if os.environ.get("STATE_DIRECTORY"):                   # systemd's StateDirectory=
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    if _is_root():
        return Path("/var/lib/piezo-rt")
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "piezo-rt"


#: the system-wide directory of the device locks and trip latches (:func:`system_dir`)
SYSTEM_DIR = "/run/lock/piezo-rt"
#: the environment variable that overrides :data:`SYSTEM_DIR` (a test suite's own directory)
SYSTEM_DIR_ENV = "PIEZO_RT_SYSTEM_DIR"
SYSTEM_DIR_MODE = 0o1777


def system_dir():
    """The one directory, for every user and every config, of the device locks and the trip latches.

    ``/run/lock/piezo-rt`` (``$PIEZO_RT_SYSTEM_DIR`` if set): ``/run/lock`` is the FHS place of lock
    files, on a tmpfs that no session's logout cleans (unlike ``/dev/shm``, which logind's and systemd's
    ``RemoveIPC=`` empty of a user's files) and the same path for root and every user (unlike
    ``$XDG_RUNTIME_DIR``). It is root's, mode 1777 (world-writable and sticky: anyone may add a lock file,
    nobody may remove or replace another's), made at boot by ``systemd/piezo-rt.conf`` (tmpfiles.d) or by
    the first daemon that finds it missing (:func:`secure_system_dir`).
    """
    return Path(os.environ.get(SYSTEM_DIR_ENV) or SYSTEM_DIR)


def secure_system_dir():
    """:func:`system_dir`, created (1777) if missing, and checked (:func:`check_dir`); one line if unusable.

    A directory of another (non-root) user is refused, as in :func:`check_dir`: its owner could remove the
    locks in it. The message says how to make a good one.
    """
    path = Path(os.path.abspath(system_dir()))
    try:
        for parent in reversed(path.parents):
            check_dir(parent)
        try:
            os.mkdir(path, SYSTEM_DIR_MODE)
            os.chmod(path, SYSTEM_DIR_MODE)          # the umask narrowed the mkdir
        except FileExistsError:
            pass
        except OSError as exc:
            raise UsageError(f"{path}: cannot create the directory: {exc.strerror}") from None
        check_dir(path)
    except UsageError as exc:
        raise UsageError(f"the system-wide lock directory: {exc} (it must be root's, mode 1777: systemd-tmpfiles "
                         f"--create systemd/piezo-rt.conf, or install -d -m 1777 {path}; ${SYSTEM_DIR_ENV} "
                         "overrides the place)") from None
    return path


def socket_path(daemon_cfg):
    """The control socket of a config's ``daemon:`` section (its own, or the default)."""
    return Path(daemon_cfg.socket_path) if daemon_cfg.socket_path else runtime_dir() / "control.sock"


def telemetry_dir(daemon_cfg):
    """The telemetry directory of a config's ``daemon:`` section."""
    return Path(daemon_cfg.telemetry_dir) if daemon_cfg.telemetry_dir else state_dir() / "telemetry"


def _trusted_owner(uid):
    return uid in (0, os.geteuid())


def check_dir(path):
    """Raise :class:`~piezo_rt.errors.UsageError` unless ``path`` is a directory we may trust.

    Trusted: not a symlink, a directory, owned by us or root, and not writable by
    group or others unless sticky (as ``/tmp``: others cannot replace our files).
    """
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise UsageError(f"{path}: no such directory") from None
    if stat.S_ISLNK(st.st_mode):
        raise UsageError(f"{path}: refusing a symbolic link as a directory")
    if not stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{path}: not a directory")
    if not _trusted_owner(st.st_uid):
        raise UsageError(f"{path}: owned by uid {st.st_uid}, not by us ({os.geteuid()}) or root: refusing it")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
        raise UsageError(f"{path}: writable by others (mode {stat.S_IMODE(st.st_mode):04o}) and not sticky: "
                         "refusing it")
    return st


def secure_dir(path, mode=DIR_MODE, group=None):
    """Create ``path`` (and missing parents, ``mode``) and check every component from the root down.

    Parameters
    ----------
    path : path-like
    mode : int
        Permission bits of the directories it creates (default 0750).
    group : int, optional
        Group of the directories it creates (e.g. the control socket's, so that its
        members can reach the socket); existing directories are left as they are.

    Returns
    -------
    pathlib.Path
        The path, checked with :func:`check_dir`.
    """
    path = Path(os.path.abspath(path))
    parts = path.parts
    cur = Path(parts[0])
    for part in parts[1:]:
        cur = cur / part
        try:
            os.mkdir(cur, mode)
            if group is not None:
                os.chown(cur, -1, group, follow_symlinks=False)
            os.chmod(cur, mode)          # not narrowed by the umask's defaults, nor widened
        except FileExistsError:
            pass
        except OSError as exc:           # EACCES, EROFS, ENOSPC, ENOTDIR, ...: one line, not a traceback
            raise UsageError(f"{cur}: cannot create the directory{'' if group is None else f' of group {group}'}: "
                             f"{exc.strerror}") from None
        check_dir(cur)
    return path


def open_file(path, flags, mode=FILE_MODE):
    """``os.open`` with ``O_NOFOLLOW | O_CLOEXEC`` in a checked directory, the opened file checked too.

    Parameters
    ----------
    path : path-like
    flags : int
        ``os.O_*`` flags (e.g. ``O_WRONLY | O_CREAT | O_EXCL``).
    mode : int
        Permission bits of a new file (default 0640).

    Returns
    -------
    int
        The file descriptor: a regular file, owned by us, with one link.
    """
    path = Path(path)
    check_dir(path.parent)
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    except OSError as exc:
        if exc.errno == 40:   # ELOOP: the name is a symbolic link
            raise UsageError(f"{path}: refusing to open a symbolic link") from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UsageError(f"{path}: not a regular file")
        if st.st_uid != os.geteuid():
            raise UsageError(f"{path}: owned by uid {st.st_uid}, not by us ({os.geteuid()}): refusing it")
        if st.st_nlink != 1:
            raise UsageError(f"{path}: has {st.st_nlink} hard links: refusing it")
        if stat.S_IMODE(st.st_mode) & ~mode:
            os.fchmod(fd, stat.S_IMODE(st.st_mode) & mode)
    except BaseException:
        os.close(fd)
        raise
    return fd


def open_read(path):
    """Open an existing file read-only with ``O_NOFOLLOW | O_CLOEXEC | O_NONBLOCK``; it must be a regular file.

    For files another user may own (the daemon's telemetry, read by a member of its group): the owner is
    not checked, a symbolic link, a FIFO or a device is refused. The caller checks the content.

    Returns
    -------
    int
        The file descriptor.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
    except OSError as exc:
        if exc.errno == 40:   # ELOOP: the name is a symbolic link
            raise UsageError(f"{path}: refusing to open a symbolic link") from None
        raise
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UsageError(f"{path}: not a regular file")
    except BaseException:
        os.close(fd)
        raise
    return fd
