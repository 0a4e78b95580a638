"""Margins of the linearised loop on the measured response, and the family of stages the tuning must hold on.

The margins themselves, their bars and the check ``set`` runs are
:mod:`piezo_rt.runtime.loopcheck` (re-exported here: ``margins``, ``analyse``,
``loop_response``, ``frequency_grid``).
"""

from __future__ import annotations

import math

import numpy as np

from .. import config as C
from ..control import linear
from ..plant import model
from ..runtime.loopcheck import (GM_MIN_DB, LINEAR_LAWS, MAX_SENSITIVITY, PM_MIN_DEG, analyse,  # noqa: F401
                                 check_controller, frequency_grid, loop_response, margins, tuned_model)
from .identify_linear import COHERENCE_MIN

SIGMAS = 3.0                #: the measured family spans this many σ of each fitted parameter
UNMODELLED_DAMPING = 0.02   #: damping of the unmodelled mode the fit's largest residual stands for
MAX_UNMODELLED_SHARE = 0.5  #: at most this share of the gain (stage.mechanics.second_gain_fraction)
MODE_ABOVE = 1.2            #: an unmodelled mode is looked for above this x the first resonance (or slowest lag)


def measured_margins(cfg):
    """Margins on the measured response of ``identified:`` (where identify stored one), else None."""
    idf = cfg.identified
    if not idf.freqs_hz:
        return None
    f, P = _measured_response(cfg)
    K = linear.linear_controller(cfg).frequency_response(f)
    return margins(-K * P, f)


def _measured_response(cfg):
    """``(f_hz, H)``: the response ``identified:`` stores, on its lines with coherence >= COHERENCE_MIN."""
    idf = cfg.identified
    keep = np.asarray(idf.coherence) >= COHERENCE_MIN
    H = np.asarray(idf.magnitude_nm_per_v) * np.exp(1j * np.radians(idf.phase_deg))
    return np.asarray(idf.freqs_hz)[keep], H[keep]


def mode_floor_hz(cfg):
    """The lowest frequency an unmodelled mode is looked for at (Hz): :data:`MODE_ABOVE` x the model's first
    resonance, or, without one, x its slowest lag. Below it the model's misses are the hysteresis and the creep
    seen through a linear fit (at 5 Hz on a Bouc-Wen stage), not a mode: a piezo stage's first mode is its
    lowest."""
    m, st = cfg.stage.mechanics, cfg.stage
    if m.resonance_hz:
        return MODE_ABOVE * m.resonance_hz
    lags = [b for b in (st.amplifier.bandwidth_hz, st.sensor.bandwidth_hz) if b]
    return MODE_ABOVE * min(lags) if lags else 0.0


def largest_residual(cfg):
    """``(f_hz, r)``: the line above :func:`mode_floor_hz` where the stage model misses the measured response most,
    and the miss relative to
    the model, ``r = H / P - 1`` (complex), the model scaled to the measured small-signal gain (the response
    was measured at small amplitude); None without a measured response."""
    idf = cfg.identified
    if not idf.freqs_hz:
        return None
    f, H = _measured_response(cfg)
    keep = f >= mode_floor_hz(cfg)
    f, H = f[keep], H[keep]
    if f.size == 0:
        return None
    scale = (idf.small_signal_gain_nm_per_v / model.static_gain_nm_per_v(cfg)) if idf.small_signal_gain_nm_per_v \
        else 1.0
    r = H / model.linear_model(cfg, gain_scale=scale).frequency_response(f) - 1.0
    i = int(np.argmax(np.abs(r)))
    return float(f[i]), complex(r[i])


def unmodelled_mode(cfg):
    """The ``stage.mechanics`` keys of a lightly damped mode (:data:`UNMODELLED_DAMPING`) at the fit's largest
    residual (:func:`largest_residual`) with its magnitude there: the response the model class leaves
    unexplained, as a mode. None without a measured response, or when the model has its second mode already."""
    res = largest_residual(cfg)
    if res is None or cfg.stage.mechanics.second_resonance_hz is not None:
        return None
    f_hz, r = res
    f_hz = min(f_hz, 0.49 / cfg.period_s)
    keys = {"stage.mechanics.second_resonance_hz": f_hz, "stage.mechanics.second_damping_ratio": UNMODELLED_DAMPING}
    P0 = model.linear_model(cfg).frequency_response(f_hz)
    D = (model.linear_model(C.replace(cfg, **keys, **{"stage.mechanics.second_gain_fraction": 0.5})
                            ).frequency_response(f_hz) - P0) / 0.5     # P(g) = P0 + g D: the mode's share g
    g = abs(r) * abs(P0) / max(abs(D), 1e-300)
    g = math.copysign(min(g, MAX_UNMODELLED_SHARE), (r * P0 * np.conj(D)).real or 1.0)
    return {**keys, "stage.mechanics.second_gain_fraction": g}


def measured_deviations(cfg):
    """``[(name, {key: value})]``: the deviations the identification leaves open, or None where nothing was
    measured (no ``identified:`` response).

    ±:data:`SIGMAS` σ on the static gain, the resonance; -3σ on the damping and on each lag's bandwidth
    (less is the harder stage); the fit's largest residual as an unmodelled mode (:func:`unmodelled_mode`);
    one more sample of delay. A parameter whose σ was not estimated keeps the fixed member (the floor), and no
    measured member goes beyond the fixed one (gain x0.5 / x2, resonance ±20 %, damping x0.5, a lag x0.5):
    a σ that large says the data do not determine the parameter, and the fixed member is the prior's bound.
    """
    idf, st = cfg.identified, cfg.stage
    if not idf.freqs_hz:
        return None
    k = SIGMAS
    g, fn, z = st.piezo.nm_per_v, getattr(st.mechanics, "resonance_hz", None), st.mechanics.damping_ratio
    G = model.static_gain_nm_per_v(cfg)
    out = []
    if idf.static_gain_sigma_nm_per_v > 0:
        rel = k * idf.static_gain_sigma_nm_per_v / G
        out += [(f"gain -{k:g}σ", {"stage.piezo.nm_per_v": max(1.0 - rel, 0.5) * g}),
                (f"gain +{k:g}σ", {"stage.piezo.nm_per_v": min(1.0 + rel, 2.0) * g})]
    else:
        out += [("gain x0.5", {"stage.piezo.nm_per_v": 0.5 * g}), ("gain x2", {"stage.piezo.nm_per_v": 2.0 * g})]
    if fn:
        s = idf.resonance_sigma_hz
        out += [(f"resonance -{k:g}σ", {"stage.mechanics.resonance_hz": max(fn - k * s, 0.8 * fn)}),
                (f"resonance +{k:g}σ", {"stage.mechanics.resonance_hz": min(fn + k * s, 1.2 * fn,
                                                                                  0.49 / cfg.period_s)})] \
            if s > 0 else [("resonance -20 %", {"stage.mechanics.resonance_hz": 0.8 * fn}),
                           ("resonance +20 %", {"stage.mechanics.resonance_hz": 1.2 * fn})]
        out += [(f"damping -{k:g}σ", {"stage.mechanics.damping_ratio": max(z - k * idf.damping_sigma, 0.5 * z)})] \
            if idf.damping_sigma > 0 else [("damping x0.5", {"stage.mechanics.damping_ratio": 0.5 * z})]
    for name, key, bw, s in (("amplifier", "stage.amplifier.bandwidth_hz", st.amplifier.bandwidth_hz,
                              idf.amplifier_bandwidth_sigma_hz),
                             ("sensor", "stage.sensor.bandwidth_hz", st.sensor.bandwidth_hz,
                              idf.sensor_bandwidth_sigma_hz)):
        if bw and s > 0:
            out.append((f"{name} lag -{k:g}σ", {key: max(bw - k * s, 0.5 * bw)}))
    mode = unmodelled_mode(cfg)
    if mode:
        out.append((f"unmodelled mode {mode['stage.mechanics.second_resonance_hz']:.0f} Hz", mode))
    out.append(("delay +1 sample", {"stage.extra_delay_samples": min(st.extra_delay_samples + 1, 8)}))
    return out


def _h_doubled(h):
    """The hysteresis with twice the loop width: Prandtl-Ishlinskii thresholds x2, Bouc-Wen A x2."""
    if h.model == "prandtl_ishlinskii":
        return {"stage.piezo.hysteresis.thresholds_v": [2 * t for t in h.thresholds_v]}
    if h.model == "bouc_wen":
        return {"stage.piezo.hysteresis.bw_a": min(2 * h.bw_a, 0.95 * h.bw_dp)}
    return {}


def family(cfg):
    """The stages the tuning must hold on, around the config's ``stage:``: ``[(name, config), ...]``.

    Where ``identified:`` holds a measured response (MODEL.yaml): the model, the deviations the
    identification leaves open (:func:`measured_deviations`: ±3σ of the fit, its largest residual as an
    unmodelled mode, one more sample of delay), hysteresis off and doubled (its thresholds and weights
    have no σ). Where nothing was measured (the preset), the fixed floor: gain x0.5 and x2; resonance
    -20 % and +20 %; damping x0.5; one extra sample of delay; hysteresis off and doubled.
    """
    st = cfg.stage
    measured = measured_deviations(cfg)
    if measured is None:
        g, fn, z = st.piezo.nm_per_v, getattr(st.mechanics, "resonance_hz", None), st.mechanics.damping_ratio
        mode = [] if not fn else [        # a model without a resonance (identify found none) has no such members
            ("resonance -20 %", {"stage.mechanics.resonance_hz": 0.8 * fn}),
            ("resonance +20 %", {"stage.mechanics.resonance_hz": 1.2 * fn}),
            ("damping x0.5", {"stage.mechanics.damping_ratio": 0.5 * z})]
        measured = [("gain x0.5", {"stage.piezo.nm_per_v": 0.5 * g}), ("gain x2", {"stage.piezo.nm_per_v": 2.0 * g}),
                    *mode, ("delay +1 sample", {"stage.extra_delay_samples": min(st.extra_delay_samples + 1, 8)})]
    variants = [("model", {}), *measured,
                ("hysteresis off", {"stage.piezo.hysteresis.model": "none"}),
                ("hysteresis doubled", _h_doubled(st.piezo.hysteresis))]
    return [(name, C.replace(cfg, **over)) for name, over in variants]


def evaluation_members(cfg):
    """Stages beyond the tuning's family, for ``experiment robustness``: two of its deviations combined.

    The strongest gain with one more sample of delay (and, when measured, the slower lags and the
    unmodelled mode); the weakest gain with the hysteresis doubled. The tuner never scores on them.
    Without a measurement, gain x2 and x0.5. (Resonance -20 % with half the damping is not among them:
    far beyond what identify leaves uncertain, it destabilises the preset, whose notch then misses the mode.)
    """
    st = cfg.stage
    g = st.piezo.nm_per_v
    delay = {"stage.extra_delay_samples": min(st.extra_delay_samples + 1, 8)}
    dev = dict(measured_deviations(cfg) or [])
    if dev and f"gain +{SIGMAS:g}σ" in dev:
        hi, lo = f"gain +{SIGMAS:g}σ", f"gain -{SIGMAS:g}σ"
        worse = {k: v for name, d in dev.items() if "lag" in name or name.startswith("unmodelled") for k, v in d.items()}
        corners = [(f"{hi} + delay +1" + (" + lags, mode" if worse else ""), {**dev[hi], **delay, **worse}),
                   (f"{lo} + hysteresis x2", {**dev[lo], **_h_doubled(st.piezo.hysteresis)})]
    else:
        corners = [("gain x2 + delay +1", {"stage.piezo.nm_per_v": 2.0 * g, **delay}),
                   ("gain x0.5 + hysteresis x2", {"stage.piezo.nm_per_v": 0.5 * g, **_h_doubled(st.piezo.hysteresis)})]
    return [(name, C.replace(cfg, **over)) for name, over in corners]
