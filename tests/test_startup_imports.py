"""What the start path imports (issue 15 item 8: "import only what the daemon runs"), checked as imports, never
as a timing (the time is `piezo-rt bench`'s startup entry): ``piezo-rt start`` spawns the daemon before it loads
anything but the standard library (the daemon imports while start checks, on the other core), and before its go
it has loaded the client's level only (the standard library, numpy, yaml for the config); the daemon on the sim
backend runs to its first samples without the tools, plotting, scipy's linear algebra or signal processing, or
the NI-DAQmx package; a daemon spawned by start that never gets its go does nothing."""

import json
import os
import socket
import subprocess
import sys

import pytest

#: what neither process may import on the way to READY (the sim backend, the default observer discretisation)
NEVER = ("piezo_rt.tools", "piezo_rt.cli.tools", "matplotlib", "nidaqmx", "scipy.linalg", "scipy.signal",
         "scipy.optimize", "scipy.integrate", "scipy.interpolate", "scipy.sparse", "control")
#: what ``start`` needs before the daemon's go: none of the design and kernel machinery
NOT_IN_START = NEVER + ("numba", "llvmlite", "scipy", "piezo_rt.jit", "piezo_rt.control.controller",
                        "piezo_rt.runtime.loop", "piezo_rt.daemon.process")
#: what ``start`` has not loaded yet when it spawns the daemon (it loads them while the daemon imports)
NOT_AT_SPAWN = NOT_IN_START + ("numpy", "yaml", "piezo_rt.config", "piezo_rt.daemon.client")

START = """
import json, subprocess, sys
seen = {}
class FakeDaemon:                       # the moment start spawns the daemon: what it has loaded
    pid = 0
    def __init__(self, *a, **k):
        seen["spawn"] = sorted(sys.modules)
        seen["argv"] = a[0]
    def poll(self):
        return None
    def kill(self):
        pass
    def wait(self, timeout=None):
        return 0
subprocess.Popen = FakeDaemon
from piezo_rt.cli import gate, main
def go(self, log_fd, config, duration_s, verbose=False):    # the moment it would give the daemon its go
    seen["go"] = sorted(sys.modules)
    seen["config"] = config
    print(json.dumps(seen))
    raise SystemExit(0)
gate.Spawned.go = go
main(["start", sys.argv[1]])
"""

RUN = """
import gc, json, sys
from piezo_rt.cli import main
code = main(["run", sys.argv[1], "--duration", "0.05"])
print(json.dumps({"code": code, "modules": sorted(sys.modules), "gc": gc.isenabled()}))
"""


def _loaded(modules, names):
    return sorted(m for m in modules if any(m == n or m.startswith(n + ".") for n in names))


def test_start_spawns_the_daemon_first_and_loads_only_the_client_level_before_its_go(make_cfg):
    p = subprocess.run([sys.executable, "-c", START, str(make_cfg())], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    seen = json.loads(p.stdout.strip().splitlines()[-1])
    assert seen["argv"][1:] == ["-m", "piezo_rt.cli", "--gated"]
    # before the spawn: not even the command line's parser or its daemon commands
    assert "piezo_rt.cli.gate" in seen["spawn"]
    assert _loaded(seen["spawn"], NOT_AT_SPAWN + ("piezo_rt.cli.parser", "piezo_rt.cli.daemon", "argparse")) == []
    assert seen["config"] == str(make_cfg())        # the go carries what start parsed
    assert "piezo_rt.config" in seen["go"] and "piezo_rt.daemon.client" in seen["go"]    # it did load the config
    assert _loaded(seen["go"], NOT_IN_START) == []


@pytest.mark.parametrize("go", [None, b"go", b'{"duration_s": 1}', b"{not json"])
def test_a_daemon_spawned_by_start_does_nothing_without_a_valid_go(make_cfg, tmp_path, go):
    make_cfg()
    ours, theirs = socket.socketpair()
    with theirs:
        p = subprocess.Popen([sys.executable, "-m", "piezo_rt.cli", "--gated"], stdin=theirs,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    if go is not None:                   # a go without the config, or not JSON, with a log fd: refused
        with open(tmp_path / "log", "w") as log:
            socket.send_fds(ours, [go], [log.fileno()])
    ours.close()                         # start refused (or went away) before the go
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert out == "" and err == ""
    assert not os.path.exists(tmp_path / "tel-cfg") and not os.path.exists(tmp_path / "lock")   # nothing made
    if go is not None:
        assert (tmp_path / "log").read_text() == ""          # it took nothing as its log


def test_the_daemon_runs_on_sim_without_tools_plotting_signal_processing_or_the_driver(make_cfg):
    cfg = str(make_cfg())
    runs = []
    for _ in range(2):      # the first may compile the loop (a cold numba cache); the second loads it from the cache
        p = subprocess.run([sys.executable, "-c", RUN, cfg], capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stderr[-3000:]
        out = json.loads(p.stdout.strip().splitlines()[-1])
        assert out["code"] == 0, p.stderr[-3000:]
        assert "piezo_rt.runtime.loop" in out["modules"]               # it did run the loop
        assert out["gc"]             # the collector, off while the daemon started, is on again after the run
        runs.append(out["modules"])
    # numba's compiler (a cold start only) loads all of numba's registries, scipy.linalg among them
    assert _loaded(runs[0], tuple(n for n in NEVER if n != "scipy.linalg")) == []
    assert _loaded(runs[1], NEVER) == []          # a warm start loads the cached loop without them


def test_start_reads_ready_as_one_line_however_it_arrives():
    from piezo_rt.cli.gate import Spawned
    ours, theirs = socket.socketpair()
    sp = Spawned.__new__(Spawned)               # the gate alone, no daemon behind it
    sp.sock, sp.went, sp._got = ours, True, b""
    with theirs, ours:
        assert sp.ready(0.01) is None                                  # nothing yet
        theirs.sendall(b'{"state": "run')
        assert sp.ready(5.0) is None                                   # half a line
        theirs.sendall(b'ning", "pid": 7}\n')
        assert sp.ready(5.0) == {"state": "running", "pid": 7}
    ours, theirs = socket.socketpair()
    sp.sock, sp._got = ours, b""
    with ours:
        theirs.sendall(b'{"state": "runn')
        theirs.close()                                                  # it went away mid-line
        assert sp.ready(5.0) is None and sp.ready(5.0) == {}
