"""``from piezo_rt import Client`` costs nothing (issue 17, item 5): the standard library and numpy only, no
environment variable changed; the client finds the default daemon from any directory."""

import json
import os
import subprocess
import sys

import piezo_rt

CODE = """
import json, os, sys
before, loaded = dict(os.environ), set(sys.modules)
from piezo_rt import Client
after = dict(os.environ)
stdlib = set(sys.stdlib_module_names)
third = sorted({m.split('.')[0] for m in set(sys.modules) - loaded} - stdlib - {'piezo_rt', 'numpy'})
c = Client()
c2 = Client("paper")
c3 = Client("configs/sim.yaml")     # the README's example, outside the repository: the preset
print(json.dumps({"third": third, "env_changed": sorted(k for k in set(before) | set(after)
                                                     if before.get(k) != after.get(k)),
                  "heavy": [m for m in ("numba", "scipy", "nidaqmx", "llvmlite") if m in sys.modules],
                  "socket": c.socket_path, "paper": c2.socket_path,
                  "readme": c3.socket_path}))
"""


def test_the_client_imports_numpy_and_the_standard_library_only_and_keeps_the_environment(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    p = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120, env=env,
                       cwd=str(tmp_path))                # outside the repository
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["third"] == [] and out["env_changed"] == [], out
    assert out["socket"].endswith(".sock") and out["paper"].endswith(".sock") and out["readme"] == out["socket"]


def test_the_command_line_still_limits_blas_threads_before_numpy():
    code = "import piezo_rt.cli, os; print(os.environ.get('OPENBLAS_NUM_THREADS'), os.environ.get('MKL_NUM_THREADS'))"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert p.stdout.split() == ["1", "1"], p.stderr
    assert "Client" in dir(piezo_rt)
