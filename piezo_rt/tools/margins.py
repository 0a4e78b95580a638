"""Margins of the linearised loop, computed from the stage model's and the controller's frequency responses.

``L(z) = -K(z) P(z)``: the controller linearised inside the boundary layer
(:mod:`piezo_rt.control.linear`) and the stage's linear part at its
large-signal gain (:mod:`piezo_rt.plant.model`; the hysteresis only lowers
the small-signal gain, so this is the worst case). Gain margin: the factor the
loop gain may grow by before a phase crossover reaches -1; phase margin: the
phase left at the gain crossovers. Stability itself comes from the closed
loop's poles, not from the plots. The family of stages the tuning must hold
on is defined here too (:func:`family`).
"""

from __future__ import annotations

import numpy as np

from .. import config as C
from ..control import linear
from ..plant import model


def frequency_grid(cfg, n=2000, f_min_hz=0.5):
    """Log-spaced frequencies from ``f_min_hz`` to just below Nyquist."""
    return np.geomspace(f_min_hz, 0.4999 / cfg.period_s, n)


def loop_response(cfg, f_hz, plant=None, ctrl=None):
    """``L(e^{jωT}) = -K P`` at ``f_hz``: the loop broken at the command."""
    plant = plant or model.linear_model(cfg)
    ctrl = ctrl or linear.linear_controller(cfg)
    return -ctrl.frequency_response(f_hz) * plant.frequency_response(f_hz)


def margins(L, f_hz):
    """Gain margin (dB), phase margin (deg) and their frequencies from the loop response ``L`` on ``f_hz``.

    Returns
    -------
    dict
        ``gain_margin_db`` (the smallest ``-20 log10 |L|`` at a phase crossover
        below unity gain; inf without one), ``phase_crossover_hz``,
        ``phase_margin_deg`` (the smallest angle between ``L`` and -1 at a
        unity-gain crossover, ``180° - |∠L|`` with ``∠L`` in (-180°, 180°],
        so 0 to 180°; inf without one: whether the loop is stable is the
        closed loop's poles' answer, not this sign), ``crossover_hz``.
    """
    L = np.asarray(L)
    f = np.asarray(f_hz)
    gm, f_gm = np.inf, None
    im, re = L.imag, L.real
    for i in np.nonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (re[:-1] < 0) & (re[1:] < 0))[0]:
        t = im[i] / (im[i] - im[i + 1])
        mag = abs(L[i] + t * (L[i + 1] - L[i]))
        if mag < 1.0 and -20 * np.log10(mag) < gm:
            gm, f_gm = -20 * np.log10(mag), float(f[i] + t * (f[i + 1] - f[i]))
    pm, f_pm = np.inf, None
    a = np.abs(L) - 1.0
    for i in np.nonzero(np.sign(a[:-1]) != np.sign(a[1:]))[0]:
        t = a[i] / (a[i] - a[i + 1])
        z = L[i] + t * (L[i + 1] - L[i])
        p = 180.0 - abs(np.degrees(np.angle(z)))          # the angle from -1 along the unit circle
        if p < pm:
            pm, f_pm = p, float(f[i] + t * (f[i + 1] - f[i]))
    return {"gain_margin_db": float(gm), "phase_crossover_hz": f_gm, "phase_margin_deg": float(pm),
            "crossover_hz": f_pm}


def analyse(cfg, f_hz=None):
    """Margins and stability of the loop of ``cfg`` on its ``stage:`` model.

    Returns
    -------
    dict
        :func:`margins`, plus ``stable`` (every closed-loop pole inside the
        unit circle) and ``spectral_radius``.
    """
    f = frequency_grid(cfg) if f_hz is None else f_hz
    plant = model.linear_model(cfg)
    ctrl = linear.linear_controller(cfg)
    out = margins(loop_response(cfg, f, plant, ctrl), f)
    rad = float(np.max(np.abs(linear.closed_loop_poles(plant, ctrl))))
    out.update(stable=bool(rad < 1.0), spectral_radius=rad)
    return out


def measured_margins(cfg):
    """Margins on the measured response of ``identified:`` (where identify stored one), else None."""
    idf = cfg.identified
    if not idf.freqs_hz:
        return None
    f = np.asarray(idf.freqs_hz)
    coh = np.asarray(idf.coherence)
    P = np.asarray(idf.magnitude_nm_per_v) * np.exp(1j * np.radians(idf.phase_deg))
    keep = coh >= 0.9
    K = linear.linear_controller(cfg).frequency_response(f[keep])
    return margins(-K * P[keep], f[keep])


def _h_doubled(h):
    """The hysteresis with twice the loop width: Prandtl-Ishlinskii thresholds x2, Bouc-Wen A x2."""
    if h.model == "prandtl_ishlinskii":
        return {"stage.piezo.hysteresis.thresholds_v": [2 * t for t in h.thresholds_v]}
    if h.model == "bouc_wen":
        return {"stage.piezo.hysteresis.bw_a": min(2 * h.bw_a, 0.95 * h.bw_dp)}
    return {}


def family(cfg):
    """The stages the tuning must hold on, around the config's ``stage:``: ``[(name, config), ...]``.

    The model itself; gain x0.5 and x2; resonance -20 % and +20 %; damping
    x0.5; one extra sample of delay; hysteresis off and doubled.
    """
    st = cfg.stage
    g, fn, z = st.piezo.nm_per_v, st.mechanics.resonance_hz, st.mechanics.damping_ratio
    variants = [
        ("model", {}),
        ("gain x0.5", {"stage.piezo.nm_per_v": 0.5 * g}),
        ("gain x2", {"stage.piezo.nm_per_v": 2.0 * g}),
        ("resonance -20 %", {"stage.mechanics.resonance_hz": 0.8 * fn}),
        ("resonance +20 %", {"stage.mechanics.resonance_hz": 1.2 * fn}),
        ("damping x0.5", {"stage.mechanics.damping_ratio": 0.5 * z}),
        ("delay +1 sample", {"stage.extra_delay_samples": min(st.extra_delay_samples + 1, 8)}),
        ("hysteresis off", {"stage.piezo.hysteresis.model": "none"}),
        ("hysteresis doubled", _h_doubled(st.piezo.hysteresis)),
    ]
    return [(name, C.replace(cfg, **over)) for name, over in variants]
