"""Tests for piezo_rt.daemon.sched (real-time setup of the calling thread)."""

import errno
import gc
import logging
import os
import subprocess
import sys
import threading

import pytest

from piezo_rt.daemon import sched as rt

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"),
                                reason="needs Linux scheduling calls")


@pytest.mark.parametrize("prio", [0, -1, 50, 99, 1.5, "10", True])
def test_priority_outside_range_is_rejected(prio):
    with pytest.raises(ValueError, match=r"1\.\.49"):
        rt.setup_realtime(priority=prio)


@pytest.mark.parametrize("cpu", [-1, "1", [], [0, -2], True])
def test_bad_cpu_is_rejected(cpu):
    with pytest.raises(ValueError):
        rt.setup_realtime(cpu=cpu)


def test_nothing_requested_is_a_noop():
    assert rt.setup_realtime() == []


@linux_only
def test_refused_scheduler_returns_warning(monkeypatch, caplog):
    def refuse(*args):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING, logger="piezo_rt.daemon.sched"):
        warnings = rt.setup_realtime(priority=20)
    assert len(warnings) == 1
    assert "SCHED_FIFO" in warnings[0] and "EPERM" in warnings[0]
    assert "RLIMIT_RTPRIO" in warnings[0]
    assert any("SCHED_FIFO" in r.getMessage() for r in caplog.records)


@linux_only
def test_every_failure_is_collected(monkeypatch):
    def refuse(*args):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    def no_lock(flags=0):
        raise OSError(errno.ENOMEM, os.strerror(errno.ENOMEM))

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    monkeypatch.setattr(rt, "mlockall", no_lock)
    warnings = rt.setup_realtime(priority=10, cpu=0, lock_memory=True)
    assert len(warnings) == 3
    assert any("pin" in w for w in warnings)
    assert any("mlockall" in w and "ENOMEM" in w and "RLIMIT_MEMLOCK" in w for w in warnings)


def test_mlockall_reports_errno(monkeypatch):
    class FakeLibc:
        @staticmethod
        def mlockall(flags):
            import ctypes
            ctypes.set_errno(errno.EPERM)
            return -1

    monkeypatch.setattr(rt, "_libc", FakeLibc())
    with pytest.raises(OSError) as info:
        rt.mlockall()
    assert info.value.errno == errno.EPERM


def test_unavailable_cpu_is_a_warning():
    warnings = rt.setup_realtime(cpu=4096)
    assert len(warnings) == 1 and "4096" in warnings[0]


def test_freeze_gc():
    try:
        assert rt.setup_realtime(freeze_gc=True) == []
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_lock_memory_in_subprocess():
    # mlockall is process-wide: check it in a child, not in the test runner.
    code = (
        "from piezo_rt.daemon import sched as rt\n"
        "w = rt.setup_realtime(lock_memory=True)\n"
        "lck = [l for l in open('/proc/self/status') if l.startswith('VmLck')]\n"
        "print(repr(w)); print(lck[0].split()[1] if lck else 'none')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    if out[0] != "[]":
        pytest.skip(f"mlockall not permitted here: {out[0]}")
    assert int(out[1]) > 0


@linux_only
def test_sets_fifo_in_fresh_thread_only():
    main_policy = os.sched_getscheduler(0)
    main_affinity = os.sched_getaffinity(0)
    result = {}

    def body():
        cpu = min(os.sched_getaffinity(0))
        result["warnings"] = rt.setup_realtime(priority=10, cpu=cpu)
        result["policy"] = os.sched_getscheduler(0)
        result["param"] = os.sched_getparam(0).sched_priority
        result["affinity"] = os.sched_getaffinity(0)
        result["cpu"] = cpu

    t = threading.Thread(target=body)
    t.start()
    t.join(10)
    assert not t.is_alive()
    if result["warnings"]:
        pytest.skip(f"SCHED_FIFO not permitted here: {result['warnings']}")
    assert result["policy"] == os.SCHED_FIFO
    assert result["param"] == 10
    assert result["affinity"] == {result["cpu"]}
    # The main thread is untouched: policy and affinity are per thread.
    assert os.sched_getscheduler(0) == main_policy != os.SCHED_FIFO
    assert os.sched_getaffinity(0) == main_affinity


def test_parse_cpu_list():
    assert rt.parse_cpu_list("") == []
    assert rt.parse_cpu_list("\n") == []
    assert rt.parse_cpu_list("3") == [3]
    assert rt.parse_cpu_list("2-3,6,8-9") == [2, 3, 6, 8, 9]


def test_kernel_info_shape():
    info = rt.kernel_info()
    assert info["release"] == os.uname().release
    assert isinstance(info["preempt_rt"], bool)
    assert isinstance(info["isolated_cpus"], list)
    for key in ("cpu_model", "sched_rt_runtime_us", "version", "rt_throttling"):
        assert key in info
    if os.path.exists("/proc/sys/kernel/sched_rt_runtime_us"):
        assert isinstance(info["sched_rt_runtime_us"], int)


def test_kernel_info_detects_preempt_rt(monkeypatch):
    real = os.uname()
    fake = os.uname_result((real.sysname, real.nodename, "6.6.0-rt", "#1 SMP PREEMPT_RT",
                            real.machine))
    monkeypatch.setattr(os, "uname", lambda: fake)
    info = rt.kernel_info()
    assert info["preempt_rt"] is True and info["preempt"] == "PREEMPT_RT"
