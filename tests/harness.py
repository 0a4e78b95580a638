"""Harness for the end-to-end daemon tests (tests/test_daemon.py, tests/test_operator.py): the CLI in a
subprocess, polls that never assert on the clock, telemetry checks, and the fixtures (registered in conftest.py).
See tests/test_daemon.py for the clocks these configs use."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from piezo_rt import config as C
from piezo_rt.runtime import layout as rl
from piezo_rt.control.layout import FLAG_RAMP
from piezo_rt.daemon.connection import request

REPO = Path(__file__).resolve().parent.parent
SIM_YAML = REPO / "configs" / "sim.yaml"
_EXE = Path(sys.executable).with_name("piezo-rt")
PIEZO_RT = [str(_EXE)] if _EXE.exists() else [sys.executable, "-m", "piezo_rt.cli"]

RT_RATE_HZ = 5000
#: ``daemon.start_settle_s`` of the test configs: ``start`` returns after 0.1 s of running instead of the preset's
#: 1 s. The test of the settle itself (tests/test_unattended.py) sets the preset's value.
TEST_SETTLE_S = 0.1
CLI_TIMEOUT_S = 120          # generous: a subprocess never legitimately takes this long
POLL_TIMEOUT_S = 60


# ----------------------------------------------------------------------------- helpers
def _env(faults=None):
    env = dict(os.environ)
    env.pop("PIEZO_RT_SIM_FAULTS", None)
    if faults:
        env["PIEZO_RT_SIM_FAULTS"] = faults
    return env


def cli(*args, faults=None, check=None):
    """Run ``piezo-rt ARGS`` and return the CompletedProcess (text, captured)."""
    p = subprocess.run(PIEZO_RT + [str(a) for a in args], capture_output=True, text=True,
                       timeout=CLI_TIMEOUT_S, env=_env(faults), cwd=str(REPO))
    if check is not None:
        assert p.returncode == check, (f"piezo-rt {' '.join(map(str, args))} exited {p.returncode}, "
                                       f"expected {check}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


def cli_json(*args, check=0, **kw):
    p = cli(*args, check=check, **kw)
    return json.loads(p.stdout)


def realtime_overrides():
    """Overrides for a realtime daemon on this jittery VM (see the module docstring)."""
    return {
        "daq.clock": "realtime",
        "daq.sample_rate_hz": RT_RATE_HZ,         # 20 kHz: ~50 % of the samples late on this VM
        "daq.wait_mode": "wait_for_interrupt",    # sleep on the clock: poll mode spins one of 2 cores
        "controller.law": "pi",                   # missed samples upset the tuned SMC, not the PI
        "safety.max_late_in_row": 10**9,          # late samples are the VM's, not the controller's
        "safety.max_late_per_s": 10**9,
    }


def alive(pid):
    """Whether ``pid`` runs (a zombie counts as dead: nobody may reap the re-parented daemon)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")


def poll(cond, what, timeout_s=POLL_TIMEOUT_S, every_s=0.05):
    """Wait until ``cond()``; fail the test naming ``what`` after ``timeout_s`` (a hang guard, not a timing test)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(every_s)


def wait_dead(pid, timeout_s=POLL_TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive(pid):
            return True
        time.sleep(0.05)
    return False


def status(sock):
    s = request(sock, {"cmd": "status"}, timeout_s=10.0)
    assert s["ok"], s
    return s


def wait_samples(sock, n, timeout_s=POLL_TIMEOUT_S):
    """Poll ``status`` until the daemon has run at least ``n`` samples; returns that status."""
    deadline = time.monotonic() + timeout_s
    while True:
        s = status(sock)
        assert s["state"] == "running", s
        if s["samples"] >= n:
            return s
        if time.monotonic() > deadline:     # a hang guard (generous), not a timing expectation
            pytest.fail(f"daemon stuck at {s['samples']} < {n} samples: {s}")
        time.sleep(0.05)


def load_telemetry(path):
    d = np.load(path)
    assert d.dtype.names == rl.FIELDS
    return d


def assert_contiguous(d):
    k = d["k"]
    assert len(k) > 0
    np.testing.assert_array_equal(k, np.arange(len(k), dtype=float), err_msg="telemetry k has gaps")


def flags_of(d):
    return d["flags"].astype(np.int64)


def assert_ends_in_ramp_to_zero(d):
    """Last u_v exactly 0 V; the ramp (FLAG_RAMP) is one block at the end, monotone toward 0 V."""
    u, f = d["u_v"], flags_of(d)
    assert u[-1] == 0.0, f"last u_v {u[-1]!r} is not exactly 0 V"
    assert u[-2] == 0.0, "0 V is held for two samples before the loop returns"
    assert np.all(f[-3:] & FLAG_RAMP), "the last records must carry FLAG_RAMP"
    ramp = np.nonzero(f & FLAG_RAMP)[0]
    r0 = int(ramp[0])
    np.testing.assert_array_equal(ramp, np.arange(r0, len(d)), err_msg="FLAG_RAMP only at the end")
    a = np.abs(u[r0:])
    assert np.all(np.diff(a) <= 1e-12), "the ramp must approach 0 V without turning back"
    return r0


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def base_cfg():
    with open(SIM_YAML) as f:
        return yaml.safe_load(f)


@pytest.fixture
def sockdir():
    # Unix socket paths must be < 108 bytes; tmp_path can be longer than that.
    d = tempfile.mkdtemp(prefix="pzt-", dir="/tmp")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def make_cfg(tmp_path, sockdir, base_cfg):
    """``make_cfg(name, **{"dotted.key": value})`` → path of a config YAML in tmp_path (``daemon.start_settle_s``
    :data:`TEST_SETTLE_S` unless given)."""

    def make(name="cfg", socket_name=None, lock_dir=None, **dotted):
        cfg = json.loads(json.dumps(base_cfg))            # deep copy
        cfg["daemon"]["socket_path"] = os.path.join(sockdir, (socket_name or name) + ".sock")
        cfg["daemon"]["lock_dir"] = str(lock_dir or tmp_path / "lock")
        cfg["daemon"]["telemetry_dir"] = str(tmp_path / f"tel-{name}")
        cfg["daq"]["clock"] = "virtual"
        cfg["daemon"]["start_settle_s"] = TEST_SETTLE_S
        for key, value in dotted.items():
            node = cfg
            *parents, leaf = key.split(".")
            for p in parents:
                node = node[p]
            assert leaf in node, f"{key}: not in configs/sim.yaml"
            node[leaf] = value
        path = tmp_path / f"{name}.yaml"
        with open(path, "w") as f:
            yaml.safe_dump(cfg, f, sort_keys=False)
        C.load(path)                                      # a bad test config fails here, not in the daemon
        return path

    return make


class Daemons:
    """Starts background daemons with ``piezo-rt start`` and always cleans them up."""

    def __init__(self):
        self.started = []   # (socket, pid)

    def start(self, cfg_path):
        cfg = yaml.safe_load(Path(cfg_path).read_text())
        sock = cfg["daemon"]["socket_path"]
        p = cli("start", cfg_path, "--json")
        if p.returncode == 0:
            s = json.loads(p.stdout)
            self.started.append((sock, s["pid"]))
        assert p.returncode == 0, f"start failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
        assert s["state"] == "running", s
        return sock, s

    def cleanup(self):
        for sock, pid in self.started:
            if not alive(pid):
                continue
            try:
                request(sock, {"cmd": "stop"}, timeout_s=30.0)
            except (OSError, ValueError):
                pass
            if not wait_dead(pid, 30.0):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                wait_dead(pid, 10.0)


@pytest.fixture
def daemons():
    d = Daemons()
    yield d
    d.cleanup()
