"""Shared fixtures: the fake NI-DAQmx driver (built once per session, see conftest_fake_daqmx.py), the daemon
harness's configs and daemons (tests/harness.py), and a system-wide lock directory of the test run's own.

The device locks and trip latches are machine-wide (``/run/lock/piezo-rt``, :func:`piezo_rt.paths.system_dir`);
``$PIEZO_RT_SYSTEM_DIR`` moves them. This session's directory is a fresh one under /tmp, so that test runs of
other engineers on this machine neither collide with it nor with a real daemon, and every test gets its own
below it (``system_dir``, autouse), so that a trip latched by one test does not stop the next one's daemon;
and its own state directory (``$STATE_DIRECTORY``: the daemons' records for piezo-rt-zero, the cleared-trips
log), not root's /var/lib/piezo-rt.
"""

import os
import shutil
import sys
import tempfile

import pytest

for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):     # as the command line does (piezo_rt.cli)
    os.environ.setdefault(_var, "1")

sys.path.insert(0, os.path.dirname(__file__))

from conftest_fake_daqmx import fake_daqmx, fake_daqmx_env, fake_daqmx_lib  # noqa: E402,F401  (fixtures)
from harness import base_cfg, daemons, make_cfg, sockdir  # noqa: E402,F401  (fixtures)

_SESSION_SYSTEM_DIR = tempfile.mkdtemp(prefix="pzt-system-", dir="/tmp")
os.chmod(_SESSION_SYSTEM_DIR, 0o1777)          # as /run/lock/piezo-rt: another user's daemon may lock in it
os.environ["PIEZO_RT_SYSTEM_DIR"] = _SESSION_SYSTEM_DIR


def pytest_unconfigure(config):
    shutil.rmtree(_SESSION_SYSTEM_DIR, ignore_errors=True)


@pytest.fixture(autouse=True)
def system_dir(monkeypatch):
    """This test's machine-wide lock and latch directory (root's, 1777, like the real one), and state dir."""
    d = tempfile.mkdtemp(prefix="t-", dir=_SESSION_SYSTEM_DIR)
    os.chmod(d, 0o1777)
    state = tempfile.mkdtemp(prefix="state-", dir=_SESSION_SYSTEM_DIR)
    monkeypatch.setenv("PIEZO_RT_SYSTEM_DIR", d)
    monkeypatch.setenv("STATE_DIRECTORY", state)
    yield d
    shutil.rmtree(d, ignore_errors=True)
    shutil.rmtree(state, ignore_errors=True)
