"""systemd notification (``sd_notify``): READY, STATUS, STOPPING and a watchdog fed only while the loop runs.

The unit runs the daemon as ``Type=notify``: systemd considers it started on
``READY=1`` and, with ``WatchdogSec=``, kills it with SIGABRT unless
``WATCHDOG=1`` arrives at least once per period. A notification is one datagram
of ``KEY=VALUE`` lines to ``$NOTIFY_SOCKET`` (a leading ``@``: the abstract
namespace). Nothing is sent when the variable is unset; a failed send is logged
once, never raised.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from typing import Callable

log = logging.getLogger(__name__)

_warned = False


def notify(*lines: str | None) -> bool:
    """Send the ``KEY=VALUE`` lines (``None`` skipped) as one datagram to ``$NOTIFY_SOCKET``; True if sent."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    data = "\n".join(line.replace("\n", " ") for line in lines if line is not None).encode()
    target = b"\0" + addr[1:].encode() if addr.startswith("@") else addr
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.settimeout(1.0)            # systemd reads promptly; this bounds a pathological case
            sock.sendto(data, target)
    except (OSError, ValueError) as exc:
        global _warned
        if not _warned:
            _warned = True
            log.warning("sd_notify: sending to NOTIFY_SOCKET=%r failed: %s (further failures are not logged)",
                        addr, exc)
        return False
    return True


def _status(text: str | None) -> str | None:
    return None if text is None else f"STATUS={text}"


def ready(status: str | None = None) -> bool:
    """``READY=1``: start-up is complete (optionally with a ``STATUS=`` line)."""
    return notify("READY=1", _status(status))


def status(text: str) -> bool:
    """``STATUS=text``: the line ``systemctl status`` shows."""
    return notify(_status(text))


def stopping(status: str | None = None) -> bool:
    """``STOPPING=1``: the service is shutting down (optionally with a status line)."""
    return notify("STOPPING=1", _status(status))


def watchdog_interval_s() -> float | None:
    """Half of ``$WATCHDOG_USEC`` in s (as ``sd_watchdog_enabled(3)`` recommends), or None when not for us.

    None when the variable is unset or not a positive integer, or ``$WATCHDOG_PID`` names another process.
    """
    pid, raw = os.environ.get("WATCHDOG_PID"), os.environ.get("WATCHDOG_USEC", "")
    if pid and pid != str(os.getpid()):
        return None
    return int(raw) / 2e6 if raw.isdigit() and int(raw) > 0 else None


class Watchdog:
    """Feed the systemd watchdog only while the control loop makes progress.

    A daemon thread reads ``heartbeat()`` every ``interval_s`` and sends ``WATCHDOG=1`` only when the
    counter changed since the previous check. When it did not (or ``heartbeat()`` raised), nothing is
    sent and an error is logged once per stall: after ``WatchdogSec=`` systemd kills the service. If the
    counter moves again before that, feeding resumes.

    Parameters
    ----------
    heartbeat : callable
        The loop's iteration counter (any change counts as progress); cheap and thread-safe.
    interval_s : float, optional
        Check period; default :func:`watchdog_interval_s` (None: :meth:`start` does nothing).
    """

    def __init__(self, heartbeat: Callable[[], int], interval_s: float | None = None):
        self.heartbeat = heartbeat
        self.interval_s = watchdog_interval_s() if interval_s is None else float(interval_s)
        self.stalled = False
        self._last: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def check_once(self) -> bool:
        """One check: True if the heartbeat advanced since the last one and ``WATCHDOG=1`` was sent (or tried)."""
        try:
            count = int(self.heartbeat())
        except Exception:  # noqa: BLE001 - a broken heartbeat is a stall, not a crash
            log.exception("watchdog: heartbeat() raised; treating it as a stall")
            count = None
        if count is not None and self._last is None:
            self._last = count                   # the baseline
            return False
        if count is None or count == self._last:
            if not self.stalled:
                self.stalled = True
                log.error("watchdog: control-loop heartbeat stalled at %s; no longer feeding the systemd "
                          "watchdog (systemd aborts the service after WatchdogSec)", self._last)
            return False
        self._last = count
        if self.stalled:
            self.stalled = False
            log.warning("watchdog: control-loop heartbeat advancing again (%s); feeding resumed", count)
        notify("WATCHDOG=1")
        return True

    def start(self) -> bool:
        """Read the baseline and start the thread; False (nothing started) when no interval is known."""
        if self.interval_s is None:
            log.info("watchdog: WATCHDOG_USEC not set for this process; not started")
            return False
        self.check_once()                        # the baseline: the loop is already running
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()
        return True

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.check_once()

    def stop(self) -> None:
        """Stop the thread (no more ``WATCHDOG=1``) and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join((self.interval_s or 0.0) + 1.0)
            self._thread = None
