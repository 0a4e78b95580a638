"""What the start path imports (issue 15 item 8: "import only what the daemon runs"), checked as imports, never
as a timing (the time is `piezo-rt bench`'s startup entry): ``piezo-rt start`` before it spawns the daemon loads
the client's level (the standard library, numpy, yaml for the config), and the daemon on the sim backend runs
to its first samples without the tools, plotting, scipy's signal processing or the NI-DAQmx package."""

import json
import subprocess
import sys

#: what neither process may import on the way to READY (the sim backend)
NEVER = ("piezo_rt.tools", "piezo_rt.cli.tools", "matplotlib", "nidaqmx", "scipy.signal", "scipy.optimize",
         "scipy.integrate", "scipy.interpolate", "scipy.sparse.linalg", "control")
#: what ``start`` needs before the daemon runs: none of the design and kernel machinery
NOT_IN_START = NEVER + ("numba", "llvmlite", "scipy", "piezo_rt.jit", "piezo_rt.control.controller",
                        "piezo_rt.runtime.loop", "piezo_rt.daemon.process")

START = """
import json, subprocess, sys
def spawn(*a, **k):                     # the moment start would spawn the daemon: what it has loaded
    print(json.dumps(sorted(sys.modules)))
    raise SystemExit(0)
subprocess.Popen = spawn
from piezo_rt.cli import main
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


def test_start_loads_only_the_client_level_before_it_spawns_the_daemon(make_cfg):
    p = subprocess.run([sys.executable, "-c", START, str(make_cfg())], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    modules = json.loads(p.stdout.strip().splitlines()[-1])
    assert "piezo_rt.config" in modules and "piezo_rt.daemon.client" in modules    # it did load the config
    assert _loaded(modules, NOT_IN_START) == []


def test_the_daemon_runs_on_sim_without_tools_plotting_signal_processing_or_the_driver(make_cfg):
    p = subprocess.run([sys.executable, "-c", RUN, str(make_cfg())], capture_output=True, text=True,
                       timeout=900)          # a cold numba cache compiles the loop first
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["code"] == 0, p.stderr[-3000:]
    assert "piezo_rt.runtime.loop" in out["modules"]                   # it did run the loop
    assert _loaded(out["modules"], NEVER) == []
    assert out["gc"]                 # the collector, off while the daemon started, is on again after the run
