"""The exceptions of piezo_rt and the exit codes they map to (one hierarchy for every module and the CLI).

Every error the project raises on purpose is a :class:`PiezoRtError`; its class
attribute ``exit_code`` is what ``piezo-rt`` exits with. The CLI prints
``piezo-rt: error: <message>`` (one line) and exits with that code.
"""

from __future__ import annotations

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_DAQ, EXIT_TRIP = 0, 1, 2, 3, 4
EXIT_GOAL = 6
EXIT_CODES = ("exit codes: 0 ok, 1 internal error (a bug: a traceback is printed), 2 bad config or usage, "
              "3 DAQ or driver error, 4 safety trip, 6 ran but its goal was not met (verify's margins, a move not on target).")


class PiezoRtError(Exception):
    """Base of every error piezo_rt raises on purpose; ``exit_code`` is the CLI's exit status."""

    exit_code = EXIT_ERROR


class ConfigError(PiezoRtError, ValueError):
    """A configuration value is invalid; the message names key path, value and rule (exit 2)."""

    exit_code = EXIT_USAGE


class UsageError(PiezoRtError):
    """Bad command-line usage or a request the daemon refuses (exit 2)."""

    exit_code = EXIT_USAGE


class DriverError(PiezoRtError):
    """The DAQ or its driver failed (exit 3)."""

    exit_code = EXIT_DAQ


class SafetyTrip(PiezoRtError):
    """The safety chain stopped the loop (exit 4)."""

    exit_code = EXIT_TRIP


# -- the control socket (piezo_rt.daemon.framing, server, connection) -------------------------------

class RequestError(UsageError):
    """A request the daemon refuses: a handler raises it to reply ``{"ok": false, "error": str(exc)}``.

    ``key`` (the dotted config key refused) and ``allowed`` (what it must be, e.g. ``"must be in [0, 20]
    (V)"``) go into the reply too when given; :func:`piezo_rt.daemon.framing.refusal` rebuilds the
    exception on the client side.
    """

    def __init__(self, message, key: str | None = None, allowed: str | None = None):
        super().__init__(message)
        self.key, self.allowed = key, allowed


class ClientError(UsageError):
    """The client could not get a reply it may believe (one line, exit 2)."""


class DaemonNotRunning(ClientError, ConnectionError):
    """No daemon is listening on the control socket."""


class SocketPermissionError(ClientError, PermissionError):
    """The socket file's permissions do not let this user connect."""


class SocketBusy(ClientError, ConnectionError):
    """The listen backlog stayed full: the daemon accepts no connections."""


class UntrustedDaemon(ClientError):
    """The socket is served by a process of a uid the client does not trust."""


class NoReply(ClientError, TimeoutError):
    """The daemon did not reply (in time, or at all, or with a valid line)."""


class NoEvent(UsageError):
    """:meth:`piezo_rt.daemon.client.Client.capture`: the trigger's event did not come within the timeout (exit 2)."""


# -- the NI-DAQmx backend (piezo_rt.runtime.daqmx) ----------------------------------------------

#: The message of :class:`DaqmxDriverNotFound`.
NO_DRIVER_MESSAGE = "no NI-DAQmx driver on this machine"


def daqmx_status_text(code: int, message: str) -> str:
    """``"DAQmx error|warning|status <code>: <message>"`` (negative codes are errors, positive warnings)."""
    kind = "DAQmx error" if code < 0 else ("DAQmx warning" if code > 0 else "DAQmx status")
    return f"{kind} {code}: {message}"


class DaqmxError(DriverError):
    """A DAQmx driver error or warning turned into an exception or trip reason.

    Parameters
    ----------
    code : int
        DAQmx status code (negative: error, positive: warning).
    message : str
        Driver text for the code.
    """

    def __init__(self, code: int, message: str):
        self.code = int(code)
        self.message = message
        super().__init__(daqmx_status_text(self.code, message))


class DaqmxDriverNotFound(DaqmxError):
    """``nidaqmx`` could not find ``libnidaqmx`` (or the package is missing)."""

    def __init__(self, detail: str = ""):
        DriverError.__init__(self, NO_DRIVER_MESSAGE + (f" ({detail})" if detail else ""))
        self.code = 0
        self.message = NO_DRIVER_MESSAGE


# -- controller design (piezo_rt.control) ---------------------------------------------------------

class ObserverDesignError(ConfigError):
    """The observer cannot be discretised at the requested sample period (a config error: exit 2)."""


# -- the device lock and the trip latch (piezo_rt.daemon.lock, latch) ---------------------------

class DeviceBusy(UsageError):
    """The device is already driven by another piezo-rt process (exit 2).

    Attributes
    ----------
    device : str
        The device's identity (:func:`piezo_rt.daemon.lock.device_identity`).
    lock_path : str
    pid : int or None
        The holder's pid (``None`` if it could not be found).
    """

    def __init__(self, device: str, lock_path: str, pid: int | None):
        self.device = device
        self.lock_path = lock_path
        self.pid = pid
        who = f"piezo-rt pid {pid}" if pid is not None else "another piezo-rt process"
        super().__init__(f"device {device} is already driven by {who} (lock {lock_path})")


class TripLatched(SafetyTrip):
    """A safety trip of an earlier run is latched on the device: nothing runs on it until it is cleared (exit 4).

    Attributes
    ----------
    latch : dict
        The latch record (:mod:`piezo_rt.daemon.latch`): what tripped, when, the values, the capture file.
    """

    def __init__(self, message: str, latch: dict):
        self.latch = latch
        super().__init__(message)


class GoalNotMet(PiezoRtError):
    """The command ran to its end, but what it measured does not meet its goal (exit 6); nothing latches."""

    exit_code = EXIT_GOAL


# -- tuning (piezo_rt.tools.tuning) ----------------------------------------------------------

class TuneFailed(UsageError):
    """``piezo-rt tune`` found no controller that passes; the message names the check and by how much (exit 2)."""


class BudgetSpent(PiezoRtError):
    """A search spent its time budget (``tune --budget-s``); the search catches it and keeps its best."""
