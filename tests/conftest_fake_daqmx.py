"""pytest fixtures for the fake NI-DAQmx driver (import these from conftest.py).

``from tests.conftest_fake_daqmx import *`` (or ``from conftest_fake_daqmx import
...`` with ``tests`` on ``sys.path``) makes these fixtures available:

``fake_daqmx_lib`` (session)
    Builds ``libnidaqmx.so.1`` once into a temporary directory, prepends that
    directory to ``os.environ["LD_LIBRARY_PATH"]`` (so subprocesses and
    nidaqmx's ``find_library`` see it) and preloads it by full path so that the
    in-process ``nidaqmx`` (whose ``dlopen("libnidaqmx.so.1")`` ignores
    LD_LIBRARY_PATH changes made after process start) binds to it. Skips the
    session's fake-driver tests if gcc is missing or ``nidaqmx`` already loaded
    another library in this process.
``fake_daqmx`` (function)
    The ``ctypes.CDLL`` of the fake with its state reset, ``FAKE_DAQMX_*``
    variables removed from the environment (use ``monkeypatch.setenv`` to set
    faults: they are parsed at CreateTask/StartTask).
``fake_daqmx_env`` (function)
    A callable ``env(**FAKE_vars) -> dict`` for ``subprocess.run(..., env=...)``.
"""

from __future__ import annotations

import os
import shutil

import pytest

from piezo_rt.fakedaq.build import build, fake_env, load_in_process

_FAKE_VARS = (
    "FAKE_DAQMX_CLOCK", "FAKE_DAQMX_FAULTS", "FAKE_DAQMX_AO_LOG", "FAKE_DAQMX_DEVICE",
    "FAKE_DAQMX_PRODUCT_TYPE", "FAKE_DAQMX_AO_INITIAL", "FAKE_DAQMX_NO_INTERNAL", "FAKE_DAQMX_DO_LOG",
)


@pytest.fixture(scope="session")
def fake_daqmx_lib(tmp_path_factory):
    """Path of the fake ``libnidaqmx.so.1``, loaded in-process and on LD_LIBRARY_PATH."""
    if shutil.which(os.environ.get("CC", "gcc")) is None:
        pytest.skip("no C compiler: cannot build the fake NI-DAQmx driver")
    lib = build(tmp_path_factory.mktemp("fake_nidaqmx"))
    old = os.environ.get("LD_LIBRARY_PATH")
    try:
        load_in_process(lib)
    except RuntimeError as exc:
        pytest.skip(f"cannot use the fake NI-DAQmx driver in this process: {exc}")
    yield lib
    if old is None:
        os.environ.pop("LD_LIBRARY_PATH", None)
    else:
        os.environ["LD_LIBRARY_PATH"] = old


@pytest.fixture
def fake_daqmx(fake_daqmx_lib, monkeypatch):
    """The fake driver's ``ctypes.CDLL``, reset, with a clean ``FAKE_DAQMX_*`` environment."""
    for var in _FAKE_VARS:
        monkeypatch.delenv(var, raising=False)
    h = load_in_process(fake_daqmx_lib)
    h.FakeDAQmx_Reset()
    yield h
    h.FakeDAQmx_Reset()


@pytest.fixture
def fake_daqmx_env(fake_daqmx_lib):
    """Factory of subprocess environments that see the fake driver."""
    def make(**fake_vars):
        base = {k: v for k, v in os.environ.items() if k not in _FAKE_VARS}
        return fake_env(fake_daqmx_lib, base=base, **fake_vars)
    return make
