"""The exceptions of piezo_rt and the exit codes they map to (one hierarchy for every module and the CLI).

Every error the project raises on purpose is a :class:`PiezoRtError`; its class
attribute ``exit_code`` is what ``piezo-rt`` exits with. The CLI prints
``piezo-rt: error: <message>`` (one line) and exits with that code.
"""

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_DAQ, EXIT_TRIP = 0, 1, 2, 3, 4
EXIT_GOAL = 6
EXIT_CODES = ("exit codes: 0 ok, 1 internal error (a bug: a traceback is printed), 2 bad config or usage, "
              "3 DAQ or driver error, 4 safety trip, 6 ran but its goal was not met (e.g. a move not on target).")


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


class GoalNotMet(PiezoRtError):
    """The command ran but did not reach its goal, e.g. a move not on target in time (exit 6)."""

    exit_code = EXIT_GOAL
