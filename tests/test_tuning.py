"""The tuner: grid, then Nelder-Mead, under the margin and effort conditions."""

import math

import numpy as np

from piezo_rt import config as C
from piezo_rt.tools import experiments as E
from piezo_rt.tools import tuning


def _cfg():
    cfg = C.replace(C.load("configs/sim.yaml"), **{"controller.law": "pi", "experiment.settle_s": 0.5,
                                                   "experiment.window_s": 1.0})
    return E.sine_config(cfg, E.MULTISINE_HZ)


def test_tune_returns_no_worse_than_the_best_grid_point():
    cfg = _cfg()
    t0, t1 = E.steady_window(cfg)
    grid = ([1e-7, 3e-7], [0.02, 0.04])
    scores = {(kp, ki): tuning.score(cfg, {tuning.PI_KEYS[0]: kp, tuning.PI_KEYS[1]: ki}, t1, t0)
              for kp in grid[0] for ki in grid[1]}
    best, v = tuning.tune(cfg, tuning.PI_KEYS, grid, log=lambda s: None, maxiter=6)
    assert math.isfinite(v) and v <= min(scores.values()) + 1e-9
    assert v == tuning.score(cfg, best, t1, t0)


def test_unstable_gains_score_infinity():
    cfg = _cfg()
    t0, t1 = E.steady_window(cfg)
    assert tuning.score(cfg, {"controller.pi.ki_v_per_nm_s": 1.0}, t1, t0) == math.inf


def test_gain_scaled_doubles_the_linear_gain():
    cfg = C.load("configs/sim.yaml")
    ov = tuning.gain_scaled(cfg, 2.0)
    c2 = C.replace(cfg, **ov)
    k1 = cfg.controller.rho1 + cfg.controller.rho2 / cfg.controller.eps
    k2 = c2.controller.rho1 + c2.controller.rho2 / c2.controller.eps
    assert np.isclose(k2, 2 * k1)
    pi = C.replace(cfg, **{"controller.law": "pi"})
    ov = tuning.gain_scaled(pi, 2.0)
    assert np.isclose(ov["controller.pi.ki_v_per_nm_s"], 2 * pi.controller.pi.ki_v_per_nm_s)
