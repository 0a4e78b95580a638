"""Tests of piezo_rt.daemon.lock: one daemon per device."""

import os
import signal
import stat
import subprocess
import sys
import textwrap

import pytest

from piezo_rt.daemon.lock import DeviceBusy, DeviceLock
from piezo_rt.errors import UsageError

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root to make files of another uid")

_HOLDER = textwrap.dedent("""
    import sys, time
    from piezo_rt.daemon.lock import DeviceLock
    lock = DeviceLock(sys.argv[1], device="Dev1").acquire()
    sys.stdout.write("locked\\n")
    sys.stdout.flush()
    while True:
        time.sleep(1)
""")


def test_acquire_writes_pid_and_release(tmp_path):
    path = tmp_path / "Dev1.lock"
    with DeviceLock(path) as lk:
        assert lk.locked and lk.device == "Dev1"
        assert path.read_text() == f"{os.getpid()}\n"
    assert not lk.locked
    assert path.exists() and path.read_text() == ""      # kept, pid cleared
    with DeviceLock(path):                                # re-acquirable
        pass


def test_second_lock_in_same_process_conflicts(tmp_path):
    path = tmp_path / "Dev1.lock"
    with DeviceLock(path):
        with pytest.raises(DeviceBusy) as ei:
            DeviceLock(path).acquire()
    e = ei.value
    assert e.pid == os.getpid() and e.device == "Dev1" and e.lock_path == str(path)
    assert str(e) == (f"device Dev1 is already driven by piezo-rt pid {os.getpid()} "
                      f"(lock {path})")


def test_double_acquire_same_object_is_an_error(tmp_path):
    lk = DeviceLock(tmp_path / "d.lock").acquire()
    try:
        with pytest.raises(RuntimeError):
            lk.acquire()
    finally:
        lk.release()
    lk.release()                                          # idempotent


def test_the_holder_pid_comes_from_the_kernel_not_the_file(tmp_path):
    path = tmp_path / "Dev2.lock"
    with DeviceLock(path, device="Dev2"):
        path.write_text("garbage")
        with pytest.raises(DeviceBusy, match=rf"device Dev2 is already driven by piezo-rt pid {os.getpid()} "
                                             r"\(lock "):
            DeviceLock(path, device="Dev2").acquire()


def test_other_process_holds_then_sigkill_releases(tmp_path):
    path = tmp_path / "Dev1.lock"
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "locked\n"
        with pytest.raises(DeviceBusy) as ei:
            DeviceLock(path, device="Dev1").acquire()
        assert ei.value.pid == proc.pid
        assert f"piezo-rt pid {proc.pid}" in str(ei.value)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    # the kernel dropped the flock with the process; stale pid is not trusted
    with DeviceLock(path, device="Dev1") as lk:
        assert lk.locked
        assert path.read_text() == f"{os.getpid()}\n"


def test_lock_not_inherited_by_exec_children(tmp_path):
    path = tmp_path / "Dev1.lock"
    with DeviceLock(path):
        child = subprocess.Popen(
            [sys.executable, "-c", "import time; print('up', flush=True); time.sleep(60)"],
            close_fds=False, stdout=subprocess.PIPE, text=True)
    try:
        # Wait until the child runs Python code: exec (and its close-on-exec
        # pass) is then complete. Right after Popen() returns the kernel may
        # still be closing the child's CLOEXEC fds (the vfork parent resumes
        # before do_close_on_exec), so checking earlier would be racy.
        assert child.stdout.readline() == "up\n"
        with DeviceLock(path):               # the running child does not hold it
            pass
    finally:
        child.kill()
        child.wait()
        child.stdout.close()


# -- a runtime directory someone hostile prepared --------------------------------

def _victim(tmp_path):
    """A 0600 file of ours outside the lock directory, with content to lose."""
    victim = tmp_path / "shadow"
    victim.write_text("root:secret\n")
    victim.chmod(0o600)
    return victim


def test_new_lock_file_is_0644(tmp_path):
    """Others (another user's daemon) open it read-only to lock it."""
    with DeviceLock(tmp_path / "run" / "Dev1.lock") as lk:
        assert stat.S_IMODE(os.stat(lk.path).st_mode) == 0o644
        assert stat.S_IMODE(os.stat(tmp_path / "run").st_mode) == 0o750


def test_symlink_at_lock_path_is_refused_and_target_untouched(tmp_path):
    victim = _victim(tmp_path)
    run = tmp_path / "run"
    run.mkdir(mode=0o750)
    (run / "Dev1.lock").symlink_to(victim)
    with pytest.raises(UsageError, match="symbolic link"):
        DeviceLock(run / "Dev1.lock").acquire()
    assert victim.read_text() == "root:secret\n"
    assert stat.S_IMODE(victim.stat().st_mode) == 0o600


def test_hard_link_at_lock_path_is_refused(tmp_path):
    victim = _victim(tmp_path)
    run = tmp_path / "run"
    run.mkdir(mode=0o750)
    os.link(victim, run / "Dev1.lock")
    with pytest.raises(UsageError, match="hard links"):
        DeviceLock(run / "Dev1.lock").acquire()
    assert victim.read_text() == "root:secret\n"


@needs_root
def test_lock_file_of_another_uid_is_locked_read_only_not_truncated(tmp_path):
    """In the shared (sticky) system dir a device's lock file is whoever locked it first's: others lock it too."""
    path = tmp_path / "Dev1.lock"
    path.write_text("4242\n")
    os.chown(path, 65534, 65534)
    with DeviceLock(path) as lk:
        assert lk.locked
        with pytest.raises(DeviceBusy) as ei:
            DeviceLock(path).acquire()
        assert ei.value.pid == os.getpid()                     # from the kernel, not the file
    assert path.read_text() == "4242\n"


@needs_root
def test_lock_directory_of_another_uid_is_refused(tmp_path):
    run = tmp_path / "run"
    run.mkdir(mode=0o755)
    os.chown(run, 65534, 65534)
    with pytest.raises(UsageError, match="owned by uid 65534"):
        DeviceLock(run / "Dev1.lock").acquire()
    assert os.listdir(run) == []


def test_world_writable_lock_directory_is_refused(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    run.chmod(0o777)
    with pytest.raises(UsageError, match="writable by others"):
        DeviceLock(run / "Dev1.lock").acquire()
    assert os.listdir(run) == []
