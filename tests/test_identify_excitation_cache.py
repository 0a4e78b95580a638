"""The multi-sine design of identify is cached on what it depends on (identify_excitation.design_inputs)."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from piezo_rt import config as C
from piezo_rt.tools import identify_excitation as ex

SIM_YAML = Path(__file__).resolve().parents[1] / "configs" / "sim.yaml"

CHANGED = {                                     # each input of the design, changed so that the design changes
    "identify.f_min_hz": 4.0,
    "identify.f_max_fraction": 0.2,
    "identify.lines": 90,
    "identify.amplitude_v": 0.04,
    "daq.sample_rate_hz": 5000.0,
    "safety.slew_v_per_s": 300.0,
    "safety.max_u_hf_rms_v": 0.02,
    "safety.u_hf_window_s": 0.5,
}


@pytest.fixture(scope="module")
def sim_cfg():
    """configs/sim.yaml at 4 kHz: a period of 800 samples, the design 5 x cheaper than at 20 kHz."""
    return C.replace(C.load(SIM_YAML), **{"daq.sample_rate_hz": 4000.0})


def _same(a, b):
    for f in dataclasses.fields(a):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))


def test_the_cached_design_is_the_uncached_one(sim_cfg):
    ms = ex.multisine(sim_cfg)
    assert ex.multisine(sim_cfg) is ms                                   # reused
    _same(ms, ex.design_multisine.__wrapped__(*ex.design_inputs(sim_cfg)))   # and what a design gives
    with pytest.raises(ValueError):
        ms.u_v[0] = 1.0                                                  # nobody changes the shared design


def test_the_inputs_are_the_design_s_and_nothing_else(sim_cfg):
    base = ex.design_inputs(sim_cfg)
    assert len(base) == len(CHANGED)
    for key, value in CHANGED.items():          # each one is an input of its own
        changed = ex.design_inputs(C.replace(sim_cfg, **{key: value}))
        assert sum(a != b for a, b in zip(changed, base)) == 1, key
    assert ex.design_inputs(C.replace(sim_cfg, **{"controller.rho2": 0.1, "identify.periods": 3})) == base


@pytest.mark.parametrize("key", list(CHANGED))
def test_a_changed_input_gives_a_new_design(sim_cfg, key):
    base = ex.multisine(sim_cfg)
    cfg = C.replace(sim_cfg, **{key: CHANGED[key]})
    ms = ex.multisine(cfg)
    assert ms is not base
    assert (len(ms.u_v) != len(base.u_v) or not np.array_equal(ms.u_v, base.u_v)
            or ms.hf_rms_v != base.hf_rms_v), key
    assert ex.multisine(cfg) is ms
