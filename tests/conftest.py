"""Shared fixtures: the fake NI-DAQmx driver (built once per session, see conftest_fake_daqmx.py) and the
daemon harness's configs and daemons (tests/harness.py)."""

import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):     # as the command line does (piezo_rt.cli)
    os.environ.setdefault(_var, "1")

sys.path.insert(0, os.path.dirname(__file__))

from conftest_fake_daqmx import fake_daqmx, fake_daqmx_env, fake_daqmx_lib  # noqa: E402,F401  (fixtures)
from harness import base_cfg, daemons, make_cfg, sockdir  # noqa: E402,F401  (fixtures)
