"""A plain controller for the kernel tests: configs/sim.yaml's stage and safety with the previous session's tuned
eq. (27) (git 9123409): law boundary_layer, no feedforward, no notch, no integral. The kernel tests check formulas
and accounting, not the preset; this keeps them from following every retuning of configs/sim.yaml."""

from pathlib import Path

import numpy as np

from piezo_rt import config as C

ROOT = Path(__file__).resolve().parent.parent

PLAIN = C.replace(C.load(ROOT / "configs" / "sim.yaml"), **{
    "controller.law": "boundary_layer", "controller.time_unit_s": 0.00019255984956668626,
    "observer.xi": 890124.1406724314, "observer.alpha": 492.0032646749317, "controller.eps": 176664.5995449269,
    "controller.rho2": 1.0, "controller.rho1": 0.0, "controller.ki_v_per_nm_s": 0.0,
    "controller.feedforward.enabled": False, "controller.feedforward.preview_s": 0.0,
    "controller.feedforward.thresholds_v": [], "controller.feedforward.weights": [],
    "controller.feedforward.linear_weight": 1.0, "controller.feedforward.gain_nm_per_v": 10000.0,
    "controller.pi.kp_v_per_nm": 3.4669637427509447e-07, "controller.pi.ki_v_per_nm_s": 0.04522888907740024,
    "filters.notch_hz": [], "filters.notch_depth_db": [], "filters.notch_width_hz": [],
    "safety.slew_v_per_s": 2000.0})


def bouc_wen_forward(v, a, b, g):
    """Bouc-Wen ``v - h``, ``h += a dv - b |dv| h - g dv |h|`` per sample from rest, written out with NumPy (the
    reference the compensator's kernel tests invert against)."""
    h, prev, out = 0.0, 0.0, np.empty(len(v))
    for k, x in enumerate(v):
        dv = x - prev
        prev = x
        h = h + a * dv - b * abs(dv) * h - g * dv * abs(h)
        out[k] = x - h
    return out
