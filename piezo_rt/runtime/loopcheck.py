"""The linearised loop's margins and the bars a controller must meet before it runs (tune, ``set``).

``L(z) = -K(z) P(z)``: the controller linearised inside the boundary layer
(:mod:`piezo_rt.control.linear`) and the stage's linear part at its
large-signal gain (:mod:`piezo_rt.plant.model`; the hysteresis only lowers
the small-signal gain, so this is the worst case). Gain margin: the factor the
loop gain may grow by before a phase crossover reaches -1; phase margin: the
phase left at the gain crossovers; peak sensitivity ``max |1/(1+L)|``.
Stability itself comes from the closed loop's poles, not from the plots.

Here (below the daemon, above control and plant) so that ``set`` can check a
new controller with the same code and the same bars as ``piezo-rt tune``
(:mod:`piezo_rt.tools.tuning`, ``docs/tuning.md``).
"""

from __future__ import annotations

import numpy as np

from .. import config as C
from ..control import linear
from ..plant import model

GM_MIN_DB = 6.0                #: gain margin of the linearised loop on the model
PM_MIN_DEG = 40.0              #: phase margin of the linearised loop on the model
MAX_SENSITIVITY = 4.0          #: peak sensitivity |1/(1+L)| on the model and every family member (12 dB)
#: laws with a linearisation (sgn is a relay, open_loop has no loop)
LINEAR_LAWS = ("tracking_smc", "boundary_layer", "pi")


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
        unit circle), ``spectral_radius`` and ``peak_sensitivity_db``.
    """
    f = frequency_grid(cfg) if f_hz is None else f_hz
    plant = model.linear_model(cfg)
    ctrl = linear.linear_controller(cfg)
    L = loop_response(cfg, f, plant, ctrl)
    out = margins(L, f)
    rad = float(np.max(np.abs(linear.closed_loop_poles(plant, ctrl))))
    out.update(stable=bool(rad < 1.0), spectral_radius=rad,
               peak_sensitivity_db=float(20 * np.log10(np.max(np.abs(1.0 / (1.0 + L))))))
    return out


def tuned_model(cfg):
    """``cfg`` on the stage model its controller was tuned on: ``tuned_on.stage`` where ``piezo-rt tune``
    recorded it (``tuned_on.recorded``), else the config's own ``stage:``."""
    if not cfg.tuned_on.recorded:
        return cfg
    d = C.to_dict(cfg)
    d["stage"] = d["tuned_on"]["stage"]
    return C.from_dict(d)


def check_controller(cfg):
    """Whether the controller of ``cfg`` meets the tuning's bars on the model it was tuned on.

    Returns
    -------
    None or str
        None when the linearised loop on :func:`tuned_model` is stable with a gain margin of at
        least :data:`GM_MIN_DB`, a phase margin of at least :data:`PM_MIN_DEG` and a peak
        sensitivity of at most :data:`MAX_SENSITIVITY`; else the reason, naming the margin the
        controller would have and the bar. A law without a linearisation (sgn) is refused.
    """
    law = cfg.controller.law
    if law not in LINEAR_LAWS:
        return (f"controller.law {law!r} has no linear model: its margins cannot be checked, so it is not "
                f"started at run time (allowed: {', '.join(LINEAR_LAWS)})")
    m = tuned_model(cfg)
    where = "the model it was tuned on (tuned_on:)" if cfg.tuned_on.recorded else "the config's stage: model"
    try:
        a = analyse(m)
    except (C.ConfigError, ValueError, np.linalg.LinAlgError) as exc:
        return f"the controller cannot be linearised on {where}: {exc}"
    bar_s = 20 * np.log10(MAX_SENSITIVITY)
    if not a["stable"]:
        return (f"the loop would be unstable on {where}: closed-loop spectral radius {a['spectral_radius']:.4f} "
                f"(bar: < 1), gain margin {a['gain_margin_db']:.1f} dB, phase margin {a['phase_margin_deg']:.1f} deg "
                f"(bars {GM_MIN_DB:g} dB, {PM_MIN_DEG:g} deg)")
    if a["gain_margin_db"] < GM_MIN_DB:
        return (f"gain margin {a['gain_margin_db']:.1f} dB on {where} is below the bar of {GM_MIN_DB:g} dB "
                f"(phase margin {a['phase_margin_deg']:.1f} deg)")
    if a["phase_margin_deg"] < PM_MIN_DEG:
        return (f"phase margin {a['phase_margin_deg']:.1f} deg on {where} is below the bar of {PM_MIN_DEG:g} deg "
                f"(gain margin {a['gain_margin_db']:.1f} dB)")
    if a["peak_sensitivity_db"] > bar_s:
        return (f"peak sensitivity {a['peak_sensitivity_db']:.1f} dB on {where} is above the bar of {bar_s:.1f} dB "
                f"(gain margin {a['gain_margin_db']:.1f} dB, phase margin {a['phase_margin_deg']:.1f} deg)")
    return None
