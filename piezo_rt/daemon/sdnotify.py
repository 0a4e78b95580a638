"""systemd notification (``sd_notify``): READY, STATUS, STOPPING and a watchdog fed only while the loop runs.

The unit runs the daemon as ``Type=notify``: systemd considers it started on
``READY=1`` and, with ``WatchdogSec=``, kills it with SIGABRT unless
``WATCHDOG=1`` arrives at least once per period. A notification is one datagram
of ``KEY=VALUE`` lines to ``$NOTIFY_SOCKET`` (a leading ``@``: the abstract
namespace). Everything is a no-op returning ``False`` when the variable is
unset, and a failed send is logged once, never raised.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from typing import Callable, Optional, Union


log = logging.getLogger(__name__)

#: Seconds a single send may block before it is given up (systemd reads its
#: notification socket promptly; this only bounds a pathological case).
SEND_TIMEOUT_S = 1.0

_warn_lock = threading.Lock()
_warned = False


def _warn_once(message: str, *args: object) -> None:
    """Log ``message`` as a warning the first time only (per process)."""
    global _warned
    with _warn_lock:
        if _warned:
            return
        _warned = True
    log.warning(message + " (further sd_notify failures are not logged)", *args)


def notify_socket_address(environ: Optional[dict] = None) -> Optional[Union[str, bytes]]:
    """Return the address to send notifications to, or ``None``.

    Parameters
    ----------
    environ : dict, optional
        Environment to read ``NOTIFY_SOCKET`` from; defaults to ``os.environ``.

    Returns
    -------
    str or bytes or None
        A filesystem path (``str``), an abstract-namespace name as ``bytes``
        starting with ``b"\\0"``, or ``None`` when the variable is unset or
        empty.
    """
    env = os.environ if environ is None else environ
    addr = env.get("NOTIFY_SOCKET")
    if not addr:
        return None
    if addr.startswith("@"):
        # Abstract namespace: the leading '@' stands for a NUL byte.
        return b"\0" + addr[1:].encode()
    return addr


def notify_raw(msg: Union[str, bytes]) -> bool:
    """Send one raw notification datagram to ``$NOTIFY_SOCKET``.

    Parameters
    ----------
    msg : str or bytes
        The complete message, e.g. ``"READY=1\\nSTATUS=running"``.

    Returns
    -------
    bool
        ``True`` if the datagram was sent, ``False`` if ``$NOTIFY_SOCKET`` is
        unset or the send failed (the failure is logged once, never raised).
    """
    addr = notify_socket_address()
    if addr is None:
        return False
    data = msg.encode() if isinstance(msg, str) else bytes(msg)
    if isinstance(addr, str) and not addr.startswith("/"):
        # systemd >= 254 may hand out "vsock:..." addresses (VMs); unsupported here.
        _warn_once("sd_notify: unsupported NOTIFY_SOCKET address %r", addr)
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.settimeout(SEND_TIMEOUT_S)
            sock.sendto(data, addr)
    except (OSError, ValueError) as exc:
        _warn_once("sd_notify: sending to NOTIFY_SOCKET=%r failed: %s",
                   os.environ.get("NOTIFY_SOCKET"), exc)
        return False
    return True


def _format_value(value: object) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    # A newline would end the field early and inject another KEY=VALUE.
    return str(value).replace("\n", " ")


def notify(**fields: object) -> bool:
    """Send ``KEY=VALUE`` fields in one datagram.

    Keys are upper-cased (``notify(ready=1, status="ok")`` sends
    ``READY=1`` and ``STATUS=ok``); booleans become ``1``/``0``; newlines in
    values are replaced by spaces. Fields whose value is ``None`` are skipped.

    Parameters
    ----------
    **fields
        The fields to send, see ``sd_notify(3)``.

    Returns
    -------
    bool
        ``True`` if sent; ``False`` if ``$NOTIFY_SOCKET`` is unset, there was
        nothing to send, or the send failed.
    """
    lines = [f"{key.upper()}={_format_value(val)}" for key, val in fields.items()
             if val is not None]
    if not lines:
        return False
    return notify_raw("\n".join(lines))


def ready(status: Optional[str] = None) -> bool:
    """``READY=1``: start-up is complete (optionally with a ``STATUS=`` line); True if sent."""
    return notify(READY=1, STATUS=status)


def status(text: str) -> bool:
    """``STATUS=text``: the line ``systemctl status`` shows; True if sent."""
    return notify(STATUS=text)


def stopping(status: Optional[str] = None) -> bool:
    """``STOPPING=1``: the service is shutting down (optionally with a status line); True if sent."""
    return notify(STOPPING=1, STATUS=status)


def watchdog_usec(environ: Optional[dict] = None) -> Optional[int]:
    """Return the watchdog period systemd expects, in microseconds, or ``None``.

    ``WATCHDOG_USEC`` is honoured only if ``WATCHDOG_PID`` is unset or equals
    :func:`os.getpid` (so a child process does not inherit the duty).

    Parameters
    ----------
    environ : dict, optional
        Environment to read from; defaults to ``os.environ``.

    Returns
    -------
    int or None
        The period in microseconds, or ``None`` if the watchdog is not enabled
        for this process (unset, not for this PID, or not a positive integer).
    """
    env = os.environ if environ is None else environ
    raw = env.get("WATCHDOG_USEC")
    if not raw:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        usec = int(raw)
    except ValueError:
        log.warning("ignoring malformed WATCHDOG_USEC=%r", raw)
        return None
    return usec if usec > 0 else None


class Watchdog:
    """Feed the systemd watchdog only while the control loop makes progress.

    A daemon thread checks ``heartbeat()`` every ``interval_s`` seconds and
    sends ``WATCHDOG=1`` only if the counter changed since the previous check.
    When it does not, the watchdog is *not* fed and an error is logged (once
    per stall): after ``WatchdogSec=`` systemd kills the service with SIGABRT
    and ``Restart=on-failure`` plus ``ExecStopPost=`` take over. If the counter
    moves again before that, feeding resumes.

    Parameters
    ----------
    heartbeat : callable
        Returns the loop's iteration counter (an int). Any change counts as
        progress, so a counter that wraps around is fine. It is called from
        the watchdog thread, so it must be cheap and thread-safe (reading an
        int or a numpy scalar is).
    interval_s : float, optional
        Check period. Default: half of ``$WATCHDOG_USEC`` (as ``sd_watchdog_enabled(3)``
        recommends). With neither, the watchdog is disabled and :meth:`start`
        does nothing.

    Notes
    -----
    The first check after :meth:`start` compares against the counter read by
    :meth:`start`, so the loop must already be running (start the watchdog
    right after :func:`ready`). :meth:`check_once` runs one check step
    synchronously, for tests or for a caller that drives its own timer.
    """

    def __init__(self, heartbeat: Callable[[], int], interval_s: Optional[float] = None):
        if not callable(heartbeat):
            raise TypeError("heartbeat must be a callable returning an int counter")
        if interval_s is None:
            usec = watchdog_usec()
            interval_s = usec / 2e6 if usec else None
        elif interval_s <= 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s!r}")
        self._heartbeat = heartbeat
        self._interval_s = interval_s
        self._last: Optional[int] = None
        self._primed = False
        self._stalled = False
        self._feeds = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    @property
    def interval_s(self) -> Optional[float]:
        """float or None: the check period (``None``: watchdog disabled)."""
        return self._interval_s

    @property
    def enabled(self) -> bool:
        """bool: whether a check period is known (the thread can run)."""
        return self._interval_s is not None

    @property
    def stalled(self) -> bool:
        """bool: whether the last check found the heartbeat not advancing."""
        return self._stalled

    @property
    def feeds(self) -> int:
        """int: how many ``WATCHDOG=1`` were attempted so far."""
        return self._feeds

    @property
    def running(self) -> bool:
        """bool: whether the watchdog thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def _read(self) -> Optional[int]:
        try:
            return int(self._heartbeat())
        except Exception:  # noqa: BLE001 - a broken heartbeat is a stall, not a crash
            log.exception("watchdog: heartbeat() raised; treating it as a stall")
            return None

    def prime(self) -> None:
        """Record the current heartbeat as the baseline for the next check."""
        with self._lock:
            self._last = self._read()
            self._primed = True
            self._stalled = False

    def check_once(self) -> bool:
        """Run one check step synchronously.

        The first call on an unprimed watchdog (no :meth:`start` or
        :meth:`prime` yet) only records the baseline.

        Returns
        -------
        bool
            ``True`` if the heartbeat advanced and ``WATCHDOG=1`` was sent
            (or attempted: without ``$NOTIFY_SOCKET`` the send is a no-op),
            ``False`` if it was only primed or the loop stalled.
        """
        with self._lock:
            if not self._primed:
                self._last = self._read()
                self._primed = True
                return False
            count = self._read()
            advanced = count is not None and count != self._last
            if count is not None:
                self._last = count
            if not advanced:
                if not self._stalled:
                    self._stalled = True
                    log.error("watchdog: control-loop heartbeat stalled at %s; no longer "
                              "feeding the systemd watchdog (systemd will abort and "
                              "restart the service after WatchdogSec)", count)
                return False
            if self._stalled:
                self._stalled = False
                log.warning("watchdog: control-loop heartbeat advancing again (%s); "
                            "feeding resumed", count)
            self._feeds += 1
        notify(WATCHDOG=1)
        return True

    def _run(self) -> None:
        assert self._interval_s is not None
        while not self._stop.wait(self._interval_s):
            self.check_once()

    def start(self) -> bool:
        """Prime the baseline and start the daemon thread.

        Returns
        -------
        bool
            ``True`` if the thread was started (or already running), ``False``
            if the watchdog is disabled (no interval and no ``$WATCHDOG_USEC``).
        """
        if self.running:
            return True
        if not self.enabled:
            log.info("watchdog: WATCHDOG_USEC not set for this process; not started")
            return False
        self.prime()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()
        log.info("watchdog: feeding every %.3f s while the heartbeat advances",
                 self._interval_s)
        return True

    def stop(self, timeout: Optional[float] = None) -> None:
        """Stop the thread (no more ``WATCHDOG=1``) and wait for it to end.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait for the thread; default: one interval plus a second.
        """
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            wait = timeout if timeout is not None else (self._interval_s or 0) + 1.0
            thread.join(wait)

    def __enter__(self) -> "Watchdog":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
