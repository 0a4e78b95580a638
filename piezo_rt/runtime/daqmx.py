"""NI-DAQmx backend of the hard loop: HWTSP AI + AO through the ``nidaqmx`` package.

The backend configures the tasks with the Python API (``nidaqmx`` 1.7.0, pinned:
the task handle is the private ``Task._handle``), sets the real-time properties
that the Python API lacks through the C functions, and hands the compiled loop
its state: the addresses of ``DAQmxWaitForNextSampleClock``,
``DAQmxReadAnalogScalarF64`` and ``DAQmxWriteAnalogScalarF64`` and the task
handles are data in ``bi``, called through :mod:`piezo_rt.runtime.ccall`, so
the machine code is cached on disk like every other kernel.
"""

from __future__ import annotations

import ctypes
import logging
import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import NO_DRIVER_MESSAGE, ConfigError, DaqmxDriverNotFound, DaqmxError, daqmx_status_text
from ..jit import kernel
from . import clock
from .backend import Backend
from .ccall import c_function
from ..control import trigger
from ..control.layout import TG_ON, TG_OUT
from .layout import BACKEND_DAQMX, BI_RESERVED, IO_LATE, IO_RESERVED, IO_STATUS, IO_TRIGGER, IO_TRIGGER_SIZE

_log = logging.getLogger(__name__)

# ---------------------------------------------------------------- layout / constants
# bi after the I/O protocol's slots; the trigger line (daq.trigger): its task (0: none), DAQmxWriteDigitalLines,
# the level last written, the one-byte sample written (uInt8 writeArray[1]) and sampsPerChanWritten
(BI_AI_TASK, BI_AO_TASK, BI_FN_WAIT, BI_FN_READ, BI_FN_WRITE, BI_ISLATE, BI_FN_GETTIME, BI_PERIOD_NS, BI_LAST_NS,
 BI_TS_SEC, BI_TS_NSEC, BI_DO_TASK, BI_FN_DO_WRITE, BI_DO_LEVEL, BI_DO_SAMPLE, BI_DO_WRITTEN) = \
    range(BI_RESERVED, BI_RESERVED + 16)
BI_SIZE = BI_RESERVED + 16
BF_TIMEOUT, BF_READ_VALUE = range(IO_RESERVED, IO_RESERVED + 2)
BF_SIZE = 8

#: config ``daq.wait_mode`` -> DAQmx_Val_* (nidaqmx.constants.WaitMode): the two values NI documents for
#: DAQmx_RealTime_WaitForNextSampClkWaitMode (value set WaitMode3)
WAIT_MODES = {"wait_for_interrupt": 12523, "poll": 12524}


@dataclass(frozen=True)
class CheckResult:
    """Outcome of one hardware check.

    Attributes
    ----------
    name : str
        Short identifier, e.g. ``"driver"``, ``"device"``, ``"product_type"``.
    ok : bool
        Whether the check passed.
    message : str
        Human-readable detail.
    """

    name: str
    ok: bool
    message: str


# ---------------------------------------------------------------- library access
def _nidaqmx():
    """Import ``nidaqmx`` lazily; raise :class:`DaqmxDriverNotFound` if absent."""
    try:
        import nidaqmx  # noqa: F401
        import nidaqmx.errors  # noqa: F401
        import nidaqmx.system  # noqa: F401
    except ImportError as exc:  # pragma: no cover - dependency is pinned
        raise DaqmxDriverNotFound(f"the nidaqmx package is not installed: {exc}") from exc
    return nidaqmx


def _lib_functions():
    """Return nidaqmx's ``DaqFunctionImporter`` for the loaded C library.

    Triggers the library load. nidaqmx 1.7.0 raises
    ``nidaqmx.errors.DaqNotFoundError`` when ``find_library("nidaqmx")`` finds
    nothing and ``DaqNotSupportedError`` on unsupported platforms; both become
    :class:`DaqmxDriverNotFound`.
    """
    _nidaqmx()
    from nidaqmx._lib import lib_importer  # private, pinned nidaqmx==1.7.0
    from nidaqmx.errors import DaqNotFoundError, DaqNotSupportedError

    try:
        return lib_importer.windll
    except (DaqNotFoundError, DaqNotSupportedError, OSError) as exc:
        raise DaqmxDriverNotFound(str(exc)) from exc


def _address(name: str) -> int:
    """Address of a C entry point of the loaded driver (0 if it does not exist)."""
    from nidaqmx.errors import DaqFunctionNotSupportedError

    fns = _lib_functions()
    try:
        f = getattr(fns, name)
    except DaqFunctionNotSupportedError:
        return 0
    return ctypes.cast(f, ctypes.c_void_p).value or 0


def _cfunc(name: str, restype, *argtypes):
    """A private ctypes prototype for ``name`` (does not touch nidaqmx's argtypes)."""
    addr = _address(name)
    if not addr:
        return None
    return ctypes.CFUNCTYPE(restype, *argtypes)(addr)


def driver_version() -> str:
    """Return the NI-DAQmx driver version as ``"major.minor.update"``.

    Raises
    ------
    DaqmxDriverNotFound
        If no driver is installed.
    """
    _lib_functions()
    import nidaqmx.system

    v = nidaqmx.system.System.local().driver_version
    return f"{v.major_version}.{v.minor_version}.{v.update_version}"


def error_message(code: int, extended: bool = False) -> str:
    """Return the driver's text for a status code.

    Parameters
    ----------
    code : int
        DAQmx status code.
    extended : bool, optional
        Return ``DAQmxGetExtendedErrorInfo`` (the last error of the *calling
        thread*, with channel/task details) instead of ``DAQmxGetErrorString``.
        Only meaningful in the thread that got the error.

    Returns
    -------
    str
        The message; a built-in description if the driver cannot be asked.
    """
    try:
        if extended:
            f = _cfunc("DAQmxGetExtendedErrorInfo", ctypes.c_int32, ctypes.c_char_p, ctypes.c_uint32)
            if f is not None:
                buf = ctypes.create_string_buffer(4096)
                if f(buf, len(buf)) >= 0 and buf.value:
                    return buf.value.decode("utf-8", "replace")
        f = _cfunc("DAQmxGetErrorString", ctypes.c_int32, ctypes.c_int32, ctypes.c_char_p, ctypes.c_uint32)
        if f is not None:
            buf = ctypes.create_string_buffer(4096)
            if f(int(code), buf, len(buf)) >= 0 and buf.value:
                return buf.value.decode("utf-8", "replace")
    except DaqmxDriverNotFound:
        pass
    return status_name(code)


def status_name(code: int) -> str:
    """The name of a DAQmx status in ``nidaqmx.error_codes`` (e.g. ``DEVICE_REMOVED``), or ``unknown status``."""
    try:
        from nidaqmx.error_codes import DAQmxErrors, DAQmxWarnings
        return (DAQmxErrors if code < 0 else DAQmxWarnings)(int(code)).name
    except (ImportError, ValueError):
        return "unknown status"


def describe_status(code: int) -> str:
    """Trip reason text for a status code returned by wait/read/write.

    Parameters
    ----------
    code : int
        DAQmx status code.

    Returns
    -------
    str
        E.g. ``"DAQmx error -209802: WaitForNextSampleClock detected one or more
        missed sample clocks ..."``; ``"DAQmx status 0: ok"`` for 0.
    """
    code = int(code)
    if code == 0:
        return "DAQmx status 0: ok"
    msg = " ".join(error_message(code).split())
    return daqmx_status_text(code, msg)


def _task_handle(task) -> int:
    """Integer value of ``nidaqmx.Task._handle`` (a ``ctypes.c_void_p`` in 1.7.0)."""
    h = getattr(task, "_handle", None)
    if not isinstance(h, ctypes.c_void_p) or not h.value:
        raise RuntimeError(
            "nidaqmx.Task._handle is not a non-null ctypes.c_void_p: this backend is pinned "
            "to nidaqmx 1.7.0 (library interpreter); check the installed version"
        )
    return int(h.value)


def _from_daq_error(exc) -> DaqmxError:
    code = int(getattr(exc, "error_code", 0) or 0)
    text = " ".join(str(getattr(exc, "args", [str(exc)])[0]).split()) if exc.args else str(exc)
    return DaqmxError(code, text)


# ---------------------------------------------------------------- compiled I/O
_c_wait = c_function(("ptr", "f64", "ptr"), "int32 DAQmxWaitForNextSampleClock(TaskHandle, float64 timeout, bool32 *isLate)")
_c_read = c_function(("ptr", "f64", "ptr", "ptr"),
                     "int32 DAQmxReadAnalogScalarF64(TaskHandle, float64 timeout, float64 *value, bool32 *reserved)")
_c_write = c_function(("ptr", "i32", "f64", "f64", "ptr"),
                      "int32 DAQmxWriteAnalogScalarF64(TaskHandle, bool32 autoStart, float64 timeout, float64 value, "
                      "bool32 *reserved)")
_c_write_lines = c_function(("ptr", "i32", "i32", "f64", "i32", "ptr", "ptr", "ptr"),
                            "int32 DAQmxWriteDigitalLines(TaskHandle, int32 numSampsPerChan, bool32 autoStart, "
                            "float64 timeout, bool32 dataLayout, uInt8 writeArray[], int32 *sampsPerChanWritten, "
                            "bool32 *reserved)")
#: DAQmx_Val_GroupByChannel (nidaqmx.constants.FillMode.GROUP_BY_CHANNEL)
GROUP_BY_CHANNEL = 0


@kernel
def daqmx_wait(bi, bf):
    """Block until the next AI sample clock (``DAQmxWaitForNextSampleClock``).

    Parameters
    ----------
    bi : int64[:]
        Backend state; ``bi[IO_LATE]`` is 0 on time, else 1 plus the clock edges
        missed since the last wait (DAQmx says only isLate: the edges are counted
        from CLOCK_MONOTONIC between the two returns).
    bf : float64[:]
        Backend state; ``bf[BF_TIMEOUT]`` is the timeout in seconds.

    Returns
    -------
    int64
        DAQmx status (0 ok, >0 warning, <0 error).
    """
    bi[BI_ISLATE] = 0
    st = _c_wait(bi[BI_FN_WAIT], bi[BI_AI_TASK], bf[BF_TIMEOUT], bi.ctypes.data + 8 * BI_ISLATE)
    clock.c_clock_gettime(bi[BI_FN_GETTIME], clock.CLOCK_MONOTONIC, bi.ctypes.data + 8 * BI_TS_SEC)
    now = bi[BI_TS_SEC] * 1000000000 + bi[BI_TS_NSEC]
    late = 0
    if (bi[BI_ISLATE] & 0xFFFFFFFF) != 0:
        late = 1
        if bi[BI_LAST_NS] > 0:
            missed = (now - bi[BI_LAST_NS] + bi[BI_PERIOD_NS] // 2) // bi[BI_PERIOD_NS] - 1
            if missed > 0:
                late += missed
    bi[BI_LAST_NS] = now
    bi[IO_LATE] = late
    return np.int64(st)


@kernel
def daqmx_read(bi, bf):
    """Read the AI sample of this clock (``DAQmxReadAnalogScalarF64``).

    Parameters
    ----------
    bi : int64[:]
        Backend state; ``bi[IO_STATUS]`` receives the DAQmx status.
    bf : float64[:]
        Backend state.

    Returns
    -------
    float64
        Volts, NaN on error.
    """
    st = _c_read(bi[BI_FN_READ], bi[BI_AI_TASK], bf[BF_TIMEOUT], bf.ctypes.data + 8 * BF_READ_VALUE, 0)
    bi[IO_STATUS] = st
    if st < 0:
        return np.nan
    return bf[BF_READ_VALUE]


@kernel
def daqmx_write(bi, bf, v):
    """Write the AO value (``DAQmxWriteAnalogScalarF64``, autoStart off), and the trigger line's level.

    The value appears at the next clock edge (one sample of delay). With a trigger line
    (``daq.trigger.line``), its level of this sample (``bi[IO_TRIGGER + TG_OUT]``) is written to its
    HWTSP DO task on the same clock (``DAQmxWriteDigitalLines``, one sample of one line), every sample:
    both appear at the same edge.

    Parameters
    ----------
    bi, bf : arrays
        Backend state.
    v : float64
        Volts.

    Returns
    -------
    int64
        DAQmx status.
    """
    st = np.int64(_c_write(bi[BI_FN_WRITE], bi[BI_AO_TASK], 0, bf[BF_TIMEOUT], np.float64(v), 0))
    if bi[BI_DO_TASK] != 0:
        bi[BI_DO_SAMPLE] = bi[IO_TRIGGER + TG_OUT]      # little-endian: the slot's first byte is the uInt8 sample
        dst = np.int64(_c_write_lines(bi[BI_FN_DO_WRITE], bi[BI_DO_TASK], 1, 0, bf[BF_TIMEOUT], GROUP_BY_CHANNEL,
                                      bi.ctypes.data + 8 * BI_DO_SAMPLE, bi.ctypes.data + 8 * BI_DO_WRITTEN, 0))
        if dst >= 0:
            bi[BI_DO_LEVEL] = bi[BI_DO_SAMPLE]
        if (dst < 0 and st >= 0) or (st == 0 and dst > 0):     # the AO's error first, then the DO's
            st = dst
    return st


# ---------------------------------------------------------------- backend
class DaqmxBackend(Backend):
    """HWTSP AI+AO backend on NI-DAQmx.

    Parameters
    ----------
    cfg : object
        Any object with the attributes ``device``, ``product_type``,
        ``ai_channel``, ``ai_terminal``, ``ai_min_v``, ``ai_max_v``,
        ``ao_channel``, ``ao_min_v``, ``ao_max_v``, ``sample_rate_hz``,
        ``convert_late_errors_to_warnings``, ``wait_mode``,
        ``warmup_iterations``, ``timeout_s``.

    Notes
    -----
    Use from one thread. Keep the backend object alive while the loop runs (it
    owns the tasks).
    """

    kind = BACKEND_DAQMX
    BI_SIZE = BI_SIZE
    BF_SIZE = BF_SIZE

    def __init__(self, cfg):
        self.cfg = cfg
        self._ai = None
        self._ao = None
        self._do = None
        self.bi = None
        self.bf = None
        self.realtime_properties: dict = {}

    # -- helpers
    def _set_rt(self, task_handle: int, fn_name: str, ctype, value, required: bool = True):
        f = _cfunc(fn_name, ctypes.c_int32, ctypes.c_void_p, ctype)
        if f is None:
            if required:
                raise DaqmxError(-200452, f"the driver has no {fn_name}")
            _log.info("driver has no %s; skipped", fn_name)
            return None
        st = int(f(ctypes.c_void_p(task_handle), ctype(value)))
        if st < 0:
            raise DaqmxError(st, error_message(st, extended=True))
        if st > 0:
            _log.warning("%s: %s", fn_name, describe_status(st))
        return value

    def open(self):
        """Create, configure and start the AI and AO tasks.

        Returns
        -------
        tuple
            ``(kind, bi, bf)`` for the hard loop.

        Raises
        ------
        DaqmxDriverNotFound
            No NI-DAQmx driver on this machine.
        DaqmxError
            Any driver error while configuring (the tasks are cleared again).
        """
        cfg = self.cfg
        if self._ai is not None:
            raise RuntimeError("DaqmxBackend is already open")
        mode = WAIT_MODES[cfg.wait_mode]
        nidaqmx = _nidaqmx()
        _lib_functions()  # DaqmxDriverNotFound before anything else
        from nidaqmx.constants import AcquisitionType, LineGrouping, TerminalConfiguration
        from nidaqmx.errors import DaqError, DaqWarning
        from nidaqmx.stream_writers import AnalogSingleChannelWriter, DigitalSingleChannelWriter

        try:
            term = TerminalConfiguration[str(cfg.ai_terminal).upper()]
        except KeyError:
            raise ValueError(f"ai_terminal must be DIFF, RSE, NRSE or PSEUDO_DIFF, not {cfg.ai_terminal!r}")
        rate = float(cfg.sample_rate_hz)
        line = trigger_line(cfg)
        if line:
            check_trigger_line(cfg)         # before any task: a line the device lacks is a config error
        do_h = 0
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", DaqWarning)
                self._ai = nidaqmx.Task()
                self._ai.ai_channels.add_ai_voltage_chan(
                    cfg.ai_channel, terminal_config=term,
                    min_val=float(cfg.ai_min_v), max_val=float(cfg.ai_max_v))
                self._ai.timing.cfg_samp_clk_timing(
                    rate, sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT, samps_per_chan=1)
                self._ao = nidaqmx.Task()
                self._ao.ao_channels.add_ao_voltage_chan(
                    cfg.ao_channel, min_val=float(cfg.ao_min_v), max_val=float(cfg.ao_max_v))
                self._ao.timing.cfg_samp_clk_timing(
                    rate, source=f"/{cfg.device}/ai/SampleClock",
                    sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT, samps_per_chan=1)
                if line:                    # the trigger line: HWTSP DO on the same clock as the AO
                    self._do = nidaqmx.Task()
                    self._do.do_channels.add_do_chan(line, line_grouping=LineGrouping.CHAN_PER_LINE)
                    self._do.timing.cfg_samp_clk_timing(
                        rate, source=f"/{cfg.device}/ai/SampleClock",
                        sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT, samps_per_chan=1)
                    do_h = _task_handle(self._do)
                ai_h = _task_handle(self._ai)
                ao_h = _task_handle(self._ao)
                conv = bool(cfg.convert_late_errors_to_warnings)
                warm = int(cfg.warmup_iterations)
                for h in (ai_h, ao_h, do_h) if do_h else (ai_h, ao_h):
                    self._set_rt(h, "DAQmxSetRealTimeConvLateErrorsToWarnings", ctypes.c_uint32, int(conv))
                    self._set_rt(h, "DAQmxSetRealTimeNumOfWarmupIters", ctypes.c_uint32, warm)
                self._set_rt(ai_h, "DAQmxSetRealTimeWaitForNextSampClkWaitMode", ctypes.c_int32, mode)
                rep = self._set_rt(ai_h, "DAQmxSetRealTimeReportMissedSamp", ctypes.c_uint32, 1,
                                   required=False)
                self.realtime_properties = dict(
                    conv_late_errors_to_warnings=conv, num_of_warmup_iters=warm,
                    wait_for_next_samp_clk_wait_mode=mode, report_missed_samp=rep is not None)
                AnalogSingleChannelWriter(self._ao.out_stream, auto_start=False).write_one_sample(
                    0.0, timeout=float(cfg.timeout_s))
                if do_h:
                    DigitalSingleChannelWriter(self._do.out_stream, auto_start=False).write_one_sample_one_line(
                        False, timeout=float(cfg.timeout_s))
                    self._do.start()
                self._ao.start()
                self._ai.start()
            for w in caught:
                _log.warning("driver warning during open: %s", w.message)
        except DaqError as exc:
            self.close()
            raise _from_daq_error(exc) from exc
        except BaseException:
            self.close()
            raise
        bi = np.zeros(BI_SIZE, dtype=np.int64)
        bf = np.zeros(BF_SIZE, dtype=np.float64)
        bi[BI_AI_TASK] = ai_h
        bi[BI_AO_TASK] = ao_h
        bi[BI_FN_WAIT] = _address("DAQmxWaitForNextSampleClock")
        bi[BI_FN_READ] = _address("DAQmxReadAnalogScalarF64")
        bi[BI_FN_WRITE] = _address("DAQmxWriteAnalogScalarF64")
        bi[BI_FN_GETTIME] = clock.addresses()[0]
        bi[BI_PERIOD_NS] = int(round(1e9 / rate))
        if not (bi[BI_FN_WAIT] and bi[BI_FN_READ] and bi[BI_FN_WRITE]):
            self.close()
            raise DaqmxError(-200452, "the driver lacks WaitForNextSampleClock/ReadAnalogScalarF64/"
                                      "WriteAnalogScalarF64")
        if do_h:
            bi[BI_FN_DO_WRITE] = _address("DAQmxWriteDigitalLines")
            if not bi[BI_FN_DO_WRITE]:
                self.close()
                raise DaqmxError(-200452, "the driver lacks WriteDigitalLines (daq.trigger.line)")
            bi[BI_DO_TASK] = do_h
            trigger.configure(bi[IO_TRIGGER:IO_TRIGGER + IO_TRIGGER_SIZE], cfg.trigger)
        bf[BF_TIMEOUT] = float(cfg.timeout_s)
        self.bi, self.bf = bi, bf
        _log.info("DAQmx HWTSP started: %s -> %s%s at %g Hz (%s, wait mode %s, warm-up %d)",
                  cfg.ai_channel, cfg.ao_channel, f" + trigger {line}" if line else "", rate, cfg.ai_terminal,
                  cfg.wait_mode, warm)
        return self.checked(bi, bf)

    def close(self) -> None:
        """Stop and clear the tasks (AI, AO, the trigger's DO). Idempotent; errors are logged, not raised."""
        for attr in ("_ai", "_ao", "_do"):
            task = getattr(self, attr)
            if task is None:
                continue
            setattr(self, attr, None)
            try:
                task.stop()
            except Exception as exc:  # noqa: BLE001 - best effort on the way out
                _log.warning("stopping %s task: %s", attr[1:].upper(), exc)
            try:
                task.close()
            except Exception as exc:  # noqa: BLE001
                _log.warning("clearing %s task: %s", attr[1:].upper(), exc)
        if self.bi is not None:
            self.bi[BI_AI_TASK] = 0  # the loop must not call into cleared tasks
            self.bi[BI_AO_TASK] = 0
            self.bi[BI_DO_TASK] = 0
            self.bi = None
            self.bf = None

    def write_zero_on_demand(self) -> None:
        """Close the HWTSP tasks, then write 0 V through a fresh on-demand AO task (and the trigger line low).

        For use after the loop has died. Raises :class:`DaqmxError` when the AO write fails; a trigger
        line that cannot be driven low is logged.
        """
        self.close()
        timeout = float(getattr(self.cfg, "timeout_s", 1.0))
        write_ao_on_demand(self.cfg.ao_channel, 0.0, self.cfg.ao_min_v, self.cfg.ao_max_v, timeout)
        line = trigger_line(self.cfg)
        if line:
            try:
                write_do_on_demand(line, False, timeout)
            except DaqmxError as exc:
                _log.error("the trigger line %s could not be driven low: %s", line, exc)

    @property
    def do_task(self):
        """The trigger line's DO ``nidaqmx.Task`` (None when closed or without ``daq.trigger.line``)."""
        return self._do

    @property
    def ai_task(self):
        """The AI ``nidaqmx.Task`` (None when closed)."""
        return self._ai

    @property
    def ao_task(self):
        """The AO ``nidaqmx.Task`` (None when closed)."""
        return self._ao

    def attach_fake_plant(self, cfg):
        """When the loaded libnidaqmx is the fake driver of CI, put the simulated stage behind its AI.

        Only the fake exports ``FakeDAQmx_SetPlant``; against NI's driver this does nothing. When the
        fake has a stage of its own (``FAKE_DAQMX_PLANT``, :file:`piezo_rt/fakedaq/fake_plant.c`) that one
        answers, and nothing of the config's ``stage:`` is used.
        Returns whether a plant was attached.
        """
        try:
            addr = _address("FakeDAQmx_SetPlant")
        except DaqmxDriverNotFound:
            return False
        if not addr:
            return False
        own = _address("FakeDAQmx_OwnPlant")
        if own and ctypes.CFUNCTYPE(ctypes.c_int32)(own)():
            _log.warning("libnidaqmx is the fake driver of CI: its own stage (FAKE_DAQMX_PLANT) answers the AI "
                         "channel; the config's stage: is not used")
            return False
        from ..plant import stage as stg
        model = stg.build(cfg.stage, cfg.daq, cfg.period_s)
        self._fake_plant = (model.params.copy(), model.new_state(cfg.stage.seed))   # kept alive with the backend
        fn = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)(addr)
        p, s = self._fake_plant
        fn(stg.stage_callback_address(), p.ctypes.data, s.ctypes.data)
        _log.warning("libnidaqmx is the fake driver of CI: the simulated stage answers the AI channel")
        return True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_ao_on_demand(channel: str, volts: float, min_v: float, max_v: float,
                       timeout_s: float = 1.0) -> None:
    """Write one value to an AO channel with an on-demand (untimed) task.

    Parameters
    ----------
    channel : str
        Physical channel, e.g. ``"Dev1/ao0"``.
    volts : float
        Value to write.
    min_v, max_v : float
        Channel range.
    timeout_s : float
        Write timeout.

    Raises
    ------
    DaqmxDriverNotFound, DaqmxError
    """
    def write(t):
        from nidaqmx.stream_writers import AnalogSingleChannelWriter
        t.ao_channels.add_ao_voltage_chan(channel, min_val=float(min_v), max_val=float(max_v))
        AnalogSingleChannelWriter(t.out_stream, auto_start=True).write_one_sample(float(volts), timeout=timeout_s)
    _on_demand(write)


def write_do_on_demand(line: str, level: bool, timeout_s: float = 1.0) -> None:
    """Write one level to a DO line with an on-demand (untimed) task (the trigger line low after the loop).

    Raises
    ------
    DaqmxDriverNotFound, DaqmxError
    """
    def write(t):
        from nidaqmx.constants import LineGrouping
        from nidaqmx.stream_writers import DigitalSingleChannelWriter
        t.do_channels.add_do_chan(line, line_grouping=LineGrouping.CHAN_PER_LINE)
        DigitalSingleChannelWriter(t.out_stream, auto_start=True).write_one_sample_one_line(bool(level),
                                                                                            timeout=timeout_s)
    _on_demand(write)


def _on_demand(write):
    """Run ``write(task)`` in a new on-demand task, stopped and cleared after (nidaqmx and its C library checked
    first: ``write`` may import from nidaqmx); a DaqError as the project's."""
    nidaqmx = _nidaqmx()
    _lib_functions()
    from nidaqmx.errors import DaqError
    try:
        with nidaqmx.Task() as t:
            write(t)
            t.stop()
    except DaqError as exc:
        raise _from_daq_error(exc) from exc


# ---------------------------------------------------------------- trigger line
def trigger_line(cfg) -> str:
    """The trigger's DO line of a ``daq`` section (``daq.trigger.line``), without a leading ``/``; '' for none."""
    t = getattr(cfg, "trigger", None)
    return str(t.line).strip().lstrip("/") if t is not None and t.line else ""


def device_do_lines(device: str) -> list:
    """The device's DO lines (``DAQmx_Dev_DO_Lines``), e.g. ``["Dev1/port0/line0", ...]``."""
    _lib_functions()
    import nidaqmx.system
    from nidaqmx.errors import DaqError

    try:
        return list(nidaqmx.system.Device(device).do_lines.channel_names)
    except DaqError as exc:
        raise _from_daq_error(exc) from exc


def check_trigger_line(cfg) -> str:
    """Refuse a trigger line the device does not have; returns the line.

    Raises
    ------
    ConfigError
        Naming ``daq.trigger.line``, the line and the device's DO lines.
    DaqmxDriverNotFound, DaqmxError
        When the device cannot be asked.
    """
    line = trigger_line(cfg)
    have = device_do_lines(cfg.device)
    if line.lower() not in {h.lower() for h in have}:
        raise ConfigError(f"daq.trigger.line: {line!r} is not allowed: {cfg.device} has no such digital output line "
                          f"(its DO lines: {_ranges(have) or 'none'})")
    return line


def _ranges(lines) -> str:
    """``Dev1/port0/line0:7, Dev1/port1/line0:7`` for a list of lines (the device's, shortened)."""
    groups, out = {}, []
    for name in lines:
        head, _, tail = name.rpartition("line")
        groups.setdefault(head, []).append(tail)
    for head, tails in groups.items():
        out.append(f"{head}line{tails[0]}" + (f":{tails[-1]}" if len(tails) > 1 else ""))
    return ", ".join(out)


# ---------------------------------------------------------------- device check
def device_check(cfg) -> list:
    """Check the machine against the config (``piezo-rt check CONFIG --hardware``).

    Parameters
    ----------
    cfg : object
        As for :class:`DaqmxBackend` (``device``, ``product_type``,
        ``ai_channel``, ``ao_channel``, ``sample_rate_hz`` are used).

    Returns
    -------
    list of CheckResult
        ``driver``, then (if a driver exists) ``device``, ``product_type``,
        ``ai_channel``, ``ao_channel``, ``sample_rate``. Checks that cannot run
        because an earlier one failed are reported as failed with the reason.
    """
    out = []
    try:
        ver = driver_version()
    except DaqmxDriverNotFound as exc:
        return [CheckResult("driver", False, str(exc))]
    except Exception as exc:  # noqa: BLE001
        return [CheckResult("driver", False, f"{NO_DRIVER_MESSAGE}: {exc}")]
    out.append(CheckResult("driver", True, f"NI-DAQmx {ver}"))
    import nidaqmx.system
    from nidaqmx.errors import DaqError

    try:
        names = list(nidaqmx.system.System.local().devices.device_names)
    except DaqError as exc:
        out.append(CheckResult("device", False, f"listing devices failed: {_from_daq_error(exc)}"))
        return out
    if cfg.device not in names:
        out.append(CheckResult("device", False, f"device {cfg.device!r} not found; present: "
                               f"{', '.join(names) or 'none'}"))
        for n in ("product_type", "ai_channel", "ao_channel", "sample_rate"):
            out.append(CheckResult(n, False, f"not checked: device {cfg.device!r} missing"))
        return out
    out.append(CheckResult("device", True, f"device {cfg.device!r} present"))
    dev = nidaqmx.system.Device(cfg.device)

    def attempt(name, fn):
        try:
            out.append(fn())
        except DaqError as exc:
            out.append(CheckResult(name, False, str(_from_daq_error(exc))))

    def product():
        pt = dev.product_type
        ok = pt == cfg.product_type
        return CheckResult("product_type", ok, f"product type {pt!r}" + (
            "" if ok else f", config expects {cfg.product_type!r}"))

    def chan(name, listing, wanted):
        def f():
            have = list(listing().channel_names)
            w = str(wanted).lstrip("/")
            ok = w in have
            return CheckResult(name, ok, f"{w} present" if ok else
                               f"{w} not found on {cfg.device}; has: {', '.join(have) or 'none'}")
        return f

    def rate():
        mx = float(dev.ai_max_single_chan_rate)
        want = float(cfg.sample_rate_hz)
        ok = 0 < want <= mx
        return CheckResult("sample_rate", ok, f"{want:g} Hz requested, AI max single-channel "
                           f"rate {mx:g} Hz" + ("" if ok else ": not supported"))

    attempt("product_type", product)
    attempt("ai_channel", chan("ai_channel", lambda: dev.ai_physical_chans, cfg.ai_channel))
    attempt("ao_channel", chan("ao_channel", lambda: dev.ao_physical_chans, cfg.ao_channel))
    attempt("sample_rate", rate)
    if trigger_line(cfg):
        def trig():
            try:
                return CheckResult("trigger_line", True, f"{check_trigger_line(cfg)} present")
            except (ConfigError, DaqmxError) as exc:
                return CheckResult("trigger_line", False, str(exc))
        attempt("trigger_line", trig)
    return out
