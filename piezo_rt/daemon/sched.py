"""Scheduling of the control-loop thread (SCHED_FIFO, affinity, mlockall, gc.freeze), and a report on the kernel.

Call :func:`setup_realtime` from the control-loop thread itself, after warm-up
(JIT compiled, buffers allocated) and right before the loop starts. On Linux
``sched_setscheduler(0, ...)`` and ``sched_setaffinity(0, ...)`` act on the
*calling thread* only, so the supervisor, telemetry and control-socket threads
keep their normal policy. Two steps are process-wide by nature:
``mlockall`` (locks every mapping, present and future, of the whole process)
and ``gc.freeze`` (the interpreter's collector is shared).

Nothing here fails because a step is not permitted: each refused step is
logged as a warning and returned, so a development machine runs the same code
as the rig. Under the systemd unit, ``LimitRTPRIO=49`` and
``LimitMEMLOCK=infinity`` (and the ``CAP_SYS_NICE``/``CAP_IPC_LOCK`` ambient
capabilities) make every step permitted.
"""

from __future__ import annotations

import ctypes
import errno as _errno
import gc
import logging
import os
import platform
import resource
import threading
from pathlib import Path
from typing import Iterable, List, Optional, Union

from ..libc import libc

__all__ = [
    "MIN_PRIORITY",
    "MAX_PRIORITY",
    "setup_realtime",
    "kernel_info",
    "parse_cpu_list",
    "mlockall",
    "missed_edges_warning",
    "jit_cache_cold",
]

log = logging.getLogger(__name__)

#: Lowest SCHED_FIFO priority accepted.
MIN_PRIORITY = 1
#: Highest SCHED_FIFO priority accepted: PREEMPT_RT runs its threaded IRQ
#: handlers at 50, and the loop must not starve them (the DAQ's own interrupt
#: among them).
MAX_PRIORITY = 49

# mlockall(2) flags (asm-generic/mman.h: x86-64, arm64)
MCL_CURRENT, MCL_FUTURE = 1, 2

_libc = None       # the C library once loaded (a test puts a fake here)


def _get_libc() -> ctypes.CDLL:
    global _libc
    if _libc is None:
        _libc = libc()
    return _libc


def mlockall(flags: int = MCL_CURRENT | MCL_FUTURE) -> None:
    """Call ``mlockall(2)`` through libc.

    Parameters
    ----------
    flags : int
        ``MCL_CURRENT | MCL_FUTURE`` by default.

    Raises
    ------
    OSError
        With the C ``errno`` if the call fails (``EPERM``: neither
        ``CAP_IPC_LOCK`` nor a sufficient ``RLIMIT_MEMLOCK``; ``ENOMEM``: the
        process is larger than ``RLIMIT_MEMLOCK``).
    """
    libc = _get_libc()
    if libc.mlockall(ctypes.c_int(flags)) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def _memlock_limit() -> str:
    try:
        soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    except (OSError, ValueError):  # pragma: no cover - Linux always has it
        return "unknown"
    return "unlimited" if soft == resource.RLIM_INFINITY else f"{soft} bytes"


def _rtprio_limit() -> str:
    try:
        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (AttributeError, OSError, ValueError):  # pragma: no cover
        return "unknown"
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)


def _validate_priority(priority: object) -> int:
    if isinstance(priority, bool) or not isinstance(priority, int):
        raise ValueError(
            f"SCHED_FIFO priority must be an int in {MIN_PRIORITY}..{MAX_PRIORITY}, "
            f"got {priority!r}")
    if not MIN_PRIORITY <= priority <= MAX_PRIORITY:
        raise ValueError(
            f"SCHED_FIFO priority {priority} out of the allowed range "
            f"{MIN_PRIORITY}..{MAX_PRIORITY} (PREEMPT_RT runs its IRQ threads at 50; "
            f"a control loop at or above them would starve interrupt handling)")
    return priority


def _validate_cpus(cpu: object) -> set:
    cpus = {cpu} if isinstance(cpu, int) and not isinstance(cpu, bool) else cpu
    try:
        cpus = set(cpus)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"cpu must be a CPU index or a set of them, got {cpu!r}") from None
    if not cpus or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in cpus):
        raise ValueError(f"cpu must be a non-negative CPU index or a set of them, got {cpu!r}")
    return cpus


def setup_realtime(priority: Optional[int] = None,
                   cpu: Union[int, Iterable[int], None] = None,
                   lock_memory: bool = False,
                   freeze_gc: bool = False) -> List[str]:
    """Make the calling thread real-time, as far as permitted.

    Steps, in this order, each only if asked for: pin the calling thread to
    ``cpu``; lock all memory (``mlockall(MCL_CURRENT | MCL_FUTURE)``); collect
    and freeze the garbage collector (``gc.collect(); gc.freeze()``); switch
    the calling thread to ``SCHED_FIFO`` at ``priority``. The scheduler comes
    last so that the slow steps run at normal priority. With both, the
    ``mlockall`` runs on a short-lived thread beside the collection.

    Parameters
    ----------
    priority : int, optional
        SCHED_FIFO priority, ``1..49``. ``None`` leaves the policy alone.
    cpu : int or iterable of int, optional
        CPU (ideally an isolated one, see :func:`kernel_info`) to pin the
        calling thread to. ``None`` leaves the affinity alone.
    lock_memory : bool
        Lock the whole process's memory, present and future (process-wide).
        With ``MCL_FUTURE`` every later allocation, thread stacks included, is
        locked and faulted in: start other threads before, or keep them few.
    freeze_gc : bool
        Move every object tracked so far to the collector's permanent
        generation (process-wide), so later collections have less to scan.
        It does not disable the collector; allocate nothing per sample.

    Returns
    -------
    list of str
        One message per step that was refused or failed (empty: all done).
        Each is also logged as a warning.

    Raises
    ------
    ValueError
        If ``priority`` is outside ``1..49`` or ``cpu`` is not a CPU index or
        set of them. These are configuration errors, checked before any step.
    """
    if priority is not None:
        priority = _validate_priority(priority)
    cpus = _validate_cpus(cpu) if cpu is not None else None

    warnings: List[str] = []

    def warn(msg: str) -> None:
        warnings.append(msg)
        log.warning("real-time setup: %s", msg)

    tid = threading.get_native_id()

    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
            log.info("real-time setup: thread %s pinned to CPU(s) %s", tid, sorted(cpus))
        except (OSError, AttributeError) as exc:
            warn(f"could not pin thread {tid} to CPU(s) {sorted(cpus)}: {_describe(exc)} "
                 f"(CPUs allowed here: {_allowed_cpus()})")

    lock_failed: List[BaseException] = []

    def lock() -> None:
        try:
            mlockall(MCL_CURRENT | MCL_FUTURE)
        except (OSError, AttributeError) as exc:
            lock_failed.append(exc)

    # mlockall faults in every mapped page in the kernel, without the GIL (ctypes releases it): with the
    # collector's pass to do as well, the two run side by side (about 0.2 s and 0.15 s of CPU each at a start)
    locker = threading.Thread(target=lock, name="piezo-rt-mlockall") if lock_memory and freeze_gc else None
    if locker is not None:
        locker.start()
    elif lock_memory:
        lock()
    if freeze_gc:
        gc.collect()
    if locker is not None:
        locker.join()
    if lock_memory and not lock_failed:
        log.info("real-time setup: process memory locked (mlockall MCL_CURRENT|MCL_FUTURE)")
    for exc in lock_failed:
        hint = ""
        if isinstance(exc, OSError) and exc.errno in (_errno.EPERM, _errno.ENOMEM):
            hint = (f"; RLIMIT_MEMLOCK is {_memlock_limit()}: needs CAP_IPC_LOCK or "
                    f"LimitMEMLOCK=infinity")
        warn(f"could not lock memory with mlockall: {_describe(exc)}{hint}")

    if freeze_gc:
        gc.freeze()
        log.info("real-time setup: gc frozen (%d objects in the permanent generation)", gc.get_freeze_count())

    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            log.info("real-time setup: thread %s now SCHED_FIFO priority %d", tid, priority)
        except (OSError, AttributeError) as exc:
            hint = ""
            if isinstance(exc, OSError) and exc.errno == _errno.EPERM:
                hint = (f"; RLIMIT_RTPRIO is {_rtprio_limit()}: needs CAP_SYS_NICE or "
                        f"LimitRTPRIO>={priority}, and no RestrictRealtime=yes")
            warn(f"could not set SCHED_FIFO priority {priority} on thread {tid}: "
                 f"{_describe(exc)}{hint}")

    return warnings


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        name = _errno.errorcode.get(exc.errno, str(exc.errno))
        return f"{name} ({exc.strerror or os.strerror(exc.errno)})"
    return f"{type(exc).__name__}: {exc}"


def _allowed_cpus() -> str:
    try:
        return ",".join(map(str, sorted(os.sched_getaffinity(0))))
    except (OSError, AttributeError):  # pragma: no cover
        return "unknown"


def parse_cpu_list(text: str) -> List[int]:
    """Parse a kernel CPU list such as ``"2-3,6"`` into ``[2, 3, 6]``.

    Parameters
    ----------
    text : str
        The list as found in sysfs (may be empty or only whitespace).

    Returns
    -------
    list of int
        Sorted CPU indices.
    """
    cpus = set()
    for part in text.strip().split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            cpus.update(range(int(lo), int(hi) + 1))
        else:
            cpus.add(int(part))
    return sorted(cpus)


def _read(path: Union[str, Path]) -> Optional[str]:
    try:
        return Path(path).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None


def _cpu_model() -> Optional[str]:
    text = _read("/proc/cpuinfo")
    if text:
        for key in ("model name", "Model", "Hardware", "cpu model", "cpu"):
            for line in text.splitlines():
                name, sep, value = line.partition(":")
                if sep and name.strip() == key and value.strip():
                    return value.strip()
    return platform.processor() or None


def kernel_info() -> dict:
    """Describe the kernel and CPU as far as real-time behaviour goes.

    Returns
    -------
    dict
        ``release`` (``uname -r``), ``version`` (``uname -v``), ``machine``,
        ``preempt_rt`` (bool: ``uname -v`` mentions ``PREEMPT_RT`` or
        ``/sys/kernel/realtime`` is 1), ``preempt`` (the preemption model
        named in ``uname -v``, e.g. ``"PREEMPT_DYNAMIC"``, or ``None``),
        ``cpu_model``, ``cpu_count``, ``isolated_cpus`` (list of int from
        ``/sys/devices/system/cpu/isolated``; empty if none or unreadable),
        ``nohz_full_cpus`` (likewise), ``sched_rt_runtime_us`` and
        ``sched_rt_period_us`` (int, ``-1`` means RT throttling is off;
        ``None`` if unreadable), ``rt_throttling`` (bool or ``None``).
    """
    uname = os.uname()
    realtime_flag = _read("/sys/kernel/realtime")
    preempt_rt = "PREEMPT_RT" in uname.version or realtime_flag == "1"
    tokens = uname.version.split()
    preempt = next((m for m in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT") if m in tokens),
                   "PREEMPT_RT" if preempt_rt else None)

    def _int(path: str) -> Optional[int]:
        raw = _read(path)
        try:
            return int(raw) if raw is not None else None
        except ValueError:
            return None

    def _cpus(path: str) -> List[int]:
        raw = _read(path)
        try:
            return parse_cpu_list(raw) if raw else []
        except ValueError:
            return []

    runtime = _int("/proc/sys/kernel/sched_rt_runtime_us")
    return {
        "release": uname.release,
        "version": uname.version,
        "machine": uname.machine,
        "preempt_rt": preempt_rt,
        "preempt": preempt,
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "isolated_cpus": _cpus("/sys/devices/system/cpu/isolated"),
        "nohz_full_cpus": _cpus("/sys/devices/system/cpu/nohz_full"),
        "sched_rt_runtime_us": runtime,
        "sched_rt_period_us": _int("/proc/sys/kernel/sched_rt_period_us"),
        "rt_throttling": None if runtime is None else runtime != -1,
    }


#: ``status`` and the summary warn when more than this fraction of the clock edges passed without a sample
MISSED_WARN_FRACTION = 0.01
_preempt_rt = None


def missed_edges_warning(missed: int, edges: int, daemon_cfg, clock: str = "realtime") -> Optional[str]:
    """The warning of ``status`` and the summary when more than 1 % of the clock edges were missed, or None.

    It names the cause (the loop thread did not get a CPU in time) and what to do that this run does not
    do yet: a real-time (PREEMPT_RT) kernel, ``daemon.rt_priority``, ``daemon.cpu``. A virtual clock
    misses no edges (None).
    """
    global _preempt_rt
    if clock == "virtual" or edges <= 0 or missed <= MISSED_WARN_FRACTION * edges:
        return None
    if _preempt_rt is None:
        _preempt_rt = kernel_info()["preempt_rt"]
    todo = [] if _preempt_rt else ["run a real-time (PREEMPT_RT) kernel"]
    if not daemon_cfg.rt_priority:
        todo.append("set daemon.rt_priority (SCHED_FIFO 1-49, e.g. 40)")
    if daemon_cfg.cpu < 0:
        todo.append("pin the loop with daemon.cpu (a CPU nothing else uses, ideally isolcpus=)")
    if not todo:
        todo.append("keep other work off daemon.cpu (isolcpus=, CPUAffinity= of other services)")
    return (f"{100.0 * missed / edges:.1f} % of the clock edges were missed ({missed} of {edges}): the loop thread "
            f"did not get a CPU in time (other processes, a kernel that is not real-time); to fix it: "
            + "; ".join(todo))


def jit_cache_cold() -> bool:
    """Whether this build's hard loop has no compiled copy in the numba cache (the next start compiles it)."""
    from ..jit import cache_dir
    base = Path(cache_dir())
    try:
        return not any(base.glob("*/loop.hard_loop-*.nbi"))
    except OSError:
        return True
