"""A real install: the presets travel with the package, editable or from a wheel, from any directory.

The wheel test builds this checkout's wheel with pip, without build isolation and without an index
(offline: setuptools, the build backend, comes with the ``test`` extra), and installs it
non-editable with ``pip install --target TARGET``. The commands then run with ``PYTHONPATH=TARGET``
from an empty working directory. A fresh venv is not used: with ``--system-site-packages`` it would
see the base interpreter's packages, not this venv's numpy/scipy/numba, so pip would have to fetch
them (minutes, and not offline). ``--target`` keeps this interpreter and its dependencies; that the
checkout and the editable install do not answer instead is asserted (``piezo_rt.__file__`` and the
presets lie in TARGET). No assertion is on time.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRESETS = sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))


def _pip(*args, cwd=None):
    r = subprocess.run([sys.executable, "-m", "pip", *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return r


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel of this checkout, built from a copy of it (the build leaves nothing in the checkout)."""
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "dist", "*.egg-info",
                                                            "__pycache__", ".pytest_cache"))
    _pip("wheel", "--no-deps", "--no-build-isolation", "-w", str(base / "dist"), str(src))
    (whl,) = (base / "dist").glob("piezo_rt-*.whl")
    return whl


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory):
    """``(target, env, workdir)``: the wheel installed non-editable, and an environment that runs it."""
    base = tmp_path_factory.mktemp("installed")
    target, work = base / "site", base / "work"
    _pip("install", "--no-deps", "--target", str(target), str(wheel))
    work.mkdir()
    for d in ("run", "state", "numba", "system"):
        (base / d).mkdir(mode=0o700)
    os.chmod(base / "system", 0o1777)          # the machine-wide lock directory, of this test's own
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "FAKE_DAQMX", "PIEZO_RT"))}
    env.update(PYTHONPATH=str(target), RUNTIME_DIRECTORY=str(base / "run"), STATE_DIRECTORY=str(base / "state"),
               NUMBA_CACHE_DIR=str(base / "numba"), PIEZO_RT_SYSTEM_DIR=str(base / "system"))
    return target, env, work


def _run(installed, *cmd, timeout=300):
    target, env, work = installed
    exe = [str(target / "bin" / cmd[0])] if cmd[0].startswith("piezo-rt") else [sys.executable, cmd[0]]
    return subprocess.run(exe + list(cmd[1:]), cwd=work, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.install
def test_wheel_holds_every_package_and_the_presets(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    packages = sorted(p.parent.relative_to(ROOT).as_posix() for p in (ROOT / "piezo_rt").rglob("__init__.py"))
    for pkg in packages:                            # pyproject.toml lists them: a new one must be added there
        assert f"{pkg}/__init__.py" in names, f"{pkg} is not in the wheel: add it to [tool.setuptools] packages"
    for name in PRESETS:
        assert f"piezo_rt/presets/{name}" in names
    for src in ("fake_nidaqmx.c", "fake_plant.c", "fake_do.c", "fake_messages.c", "fake_codes.h"):   # the fake builds
        assert f"piezo_rt/fakedaq/{src}" in names, src
    assert not any(n.startswith(("configs/", "tests/")) for n in names)


@pytest.mark.install
def test_wheel_install_runs_from_any_directory(installed):
    target, env, work = installed
    code = ("import json, piezo_rt, piezo_rt.presets as p; from piezo_rt import config as C; "
            "print(json.dumps([piezo_rt.__file__, p.__file__, str(C.default_config()), C.presets()]))")
    r = _run(installed, "-c", code)
    assert r.returncode == 0, r.stderr
    pkg, presets_pkg, default, names = json.loads(r.stdout)
    for path in (pkg, presets_pkg, default):
        assert Path(path).is_relative_to(target), path      # not the checkout, not the editable install
    assert Path(default).name == "sim.yaml" and names == PRESETS

    r = _run(installed, "piezo-rt", "configs")
    assert r.returncode == 0, r.stderr
    assert all(n.removesuffix(".yaml") in r.stdout for n in PRESETS) and str(target) in r.stdout
    r = _run(installed, "piezo-rt", "configs", "sim", "--out", "sim.yaml")
    assert r.returncode == 0, r.stderr
    assert (work / "sim.yaml").read_bytes() == (ROOT / "configs" / "sim.yaml").read_bytes()

    r = _run(installed, "piezo-rt", "check", "sim.yaml")
    assert r.returncode == 0 and "sim.yaml: ok" in r.stdout, r.stderr
    r = _run(installed, "piezo-rt", "design", "--json")           # the packaged default
    assert r.returncode == 0, r.stderr
    assert len(json.loads(r.stdout)["observer"]["L"]) == 4
    r = _run(installed, "piezo-rt", "experiment", "table1", "--json")
    assert r.returncode == 0, r.stderr
    assert [row["f_hz"] for row in json.loads(r.stdout)["rows"]] == [1.0, 10.0, 50.0, 100.0]
    # the preset paces in real time; on a shared CI machine late samples may trip it (exit 4): the same
    # config on the virtual clock is the deterministic run
    virtual = (work / "sim.yaml").read_text().replace("clock: realtime ", "clock: virtual  ")
    assert "clock: virtual" in virtual
    (work / "sim_virtual.yaml").write_text(virtual)
    r = _run(installed, "piezo-rt", "run", "sim_virtual.yaml", "--duration", "0.5", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["backend"] == "sim" and s["samples"] >= 10000 and s["trip"] is None and s["final_output_v"] == 0.0
    assert Path(s["telemetry"]).is_relative_to(env["STATE_DIRECTORY"])
    r = _run(installed, "piezo-rt-zero", "sim.yaml")
    assert r.returncode == 0 and "nothing to zero" in r.stderr, r.stderr
    assert sorted(p.name for p in work.iterdir()) == ["sim.yaml", "sim_virtual.yaml"]   # nothing else in the cwd


def test_editable_install_finds_the_presets_in_configs(tmp_path):
    """The editable install maps piezo_rt.presets to the checkout's configs/: one home, found from anywhere."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    code = "from piezo_rt import config as C; print(C.default_config()); print(C.preset_path('paper'))"
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    if not Path(r.stdout.split()[0]).is_relative_to(ROOT):
        pytest.skip("piezo_rt is not installed editable from this checkout")
    assert r.stdout.split() == [str(ROOT / "configs" / "sim.yaml"), str(ROOT / "configs" / "paper.yaml")]


def test_configs_command_copies_and_refuses_to_overwrite(tmp_path):
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "piezo_rt.cli", "configs", *args], cwd=tmp_path,
                              capture_output=True, text=True, timeout=120)
    r = cli()
    assert r.returncode == 0 and "[default]" in r.stdout
    assert all(n.removesuffix(".yaml") in r.stdout for n in PRESETS)
    r = cli("paper")                                              # default: ./paper.yaml
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "paper.yaml").read_bytes() == (ROOT / "configs" / "paper.yaml").read_bytes()
    (tmp_path / "mine.yaml").write_text("daq:\n  backend: daqmx\n")
    r = cli("sim", "--out", "mine.yaml")
    assert r.returncode == 2 and "exists" in r.stderr and "--force" in r.stderr and "Traceback" not in r.stderr
    assert (tmp_path / "mine.yaml").read_text() == "daq:\n  backend: daqmx\n"
    r = cli("sim", "--out", "mine.yaml", "--force")
    assert r.returncode == 0 and (tmp_path / "mine.yaml").read_bytes() == (ROOT / "configs" / "sim.yaml").read_bytes()
    (tmp_path / "d").mkdir()
    assert cli("paper", "--out", "d").returncode == 0 and (tmp_path / "d" / "paper.yaml").is_file()
    r = cli("sim", "--out", "-")
    assert r.returncode == 0 and r.stdout == (ROOT / "configs" / "sim.yaml").read_text()
    r = cli("nope")
    assert r.returncode == 2 and "no such preset" in r.stderr and "paper" in r.stderr
