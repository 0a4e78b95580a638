"""The bias of ``piezo-rt identify``'s linear fit, by a parametric bootstrap (docs/identify.md).

On a stage with hysteresis the measured response is the best linear approximation of a nonlinear stage: the
hysteresis at the multi-sine's amplitude lags, and its lag and droop vary along the lines (the lines' amplitudes
fall as 1/f above the multi-sine's corner), which the linear structure absorbs in its lower lag and, less, in
its mode (issue 14: on a Prandtl-Ishlinskii stage the lower lag read 11-21 % low, 3.4-4.5 σ). The fitted model
holds that hysteresis separately, so the bias can be measured on it: the fitted ``stage:`` (its hysteresis and
creep) is simulated on the sim backend (virtual clock: no hardware, whatever the backend of the measurement)
under the very same run-1 sequence, its response fitted again with the chosen structure alone
(:func:`~piezo_rt.tools.identify_linear.refit`, on the measurement's lines), and ``bias = refit - fit`` per
parameter (in logarithms for the positive ones, as fitted). The corrected value is ``fit - bias``; its 1-σ
``sqrt(σ_fit² + σ_refit²)`` (:func:`correct`).
"""

from __future__ import annotations

import copy
import math

from .. import config as C
from ..errors import SafetyTrip
from . import identify_linear as lf
from . import identify_response as fr
from . import identify_run as ir

#: the parameters the correction applies to (the written stage's linear part); the fit's gain (the small-signal
#: gain of the hysteretic stage, ``identified.small_signal_gain_nm_per_v``) and its hysteresis phase lag are the
#: best linear approximation's own: reported with their bias, not corrected
CORRECTED = ("resonance_hz", "damping_ratio", "second_resonance_hz", "second_damping_ratio",
             "second_gain_fraction", "amplifier_bandwidth_hz", "sensor_bandwidth_hz")
#: the parameters fitted linearly (the others in logarithms, :func:`~piezo_rt.tools.identify_linear.unpack`)
LINEAR = ("second_gain_fraction", "hysteresis_phase_rad")
SEED_OFFSET = 1                 #: the replica's noise seed: the config's ``stage.seed`` + this (other noise)
METHOD = ("parametric bootstrap: the fitted stage simulated under run 1's sequence, its response refitted with the "
          "structure kept; value = fit - bias, sigma = sqrt(sigma_fit^2 + sigma_refit^2)")


def replica_config(cfg, stage):
    """``cfg`` with the fitted ``stage`` (a plain dict, :func:`piezo_rt.tools.identify.fitted_stage`) as the plant
    of the sim backend on the virtual clock, its noise seeded apart from the measurement's."""
    data = C.to_dict(cfg)
    st = copy.deepcopy(stage)
    st["seed"] = (int(stage["seed"]) + SEED_OFFSET) % 2 ** 31
    data["stage"] = st
    data["daq"].update(backend="sim", clock="virtual")
    return C.from_dict(data)


def replay(cfg, stage, ms, seq1):
    """The response (nm/V at the multi-sine's lines) of the fitted ``stage`` (a plain dict,
    :func:`piezo_rt.tools.identify.fitted_stage`, hysteresis and creep included) simulated under the run-1
    sequence ``seq1`` of ``cfg`` (:func:`replica_config`; the same periods and the same creep removal as the
    measurement's)."""
    rec = ir.play_sequence(replica_config(cfg, stage), seq1.u_v)
    first = seq1.parts["multisine"][0] + len(ms.u_v)
    return fr.frequency_response(rec.u_v, rec.y_nm, ms, first, cfg.identify.periods)[0]


def bootstrap(cfg, stage, linear, ms, seq1, coherence):
    """The fitted ``stage`` played the run-1 sequence ``seq1`` on the simulator (:func:`replay`), its response
    fitted again with ``linear``'s structure on the measurement's lines (``coherence``: the measurement's).

    Parameters
    ----------
    cfg : Config
        The measurement's (its safety chain, ``identify:``, ``sensor:``).
    stage : dict
        The fitted ``stage:`` with ``linear``'s parameters.
    linear : dict
        The fit (:func:`~piezo_rt.tools.identify_linear.fit_linear`).
    ms, seq1
        The multi-sine and the run-1 sequence (:mod:`piezo_rt.tools.identify_excitation`).
    coherence : ndarray
        The measurement's coherence per line.

    Returns
    -------
    refit : dict
        :func:`~piezo_rt.tools.identify_linear.refit` of the replica's response.
    H : ndarray of complex
        The replica's response.

    Raises
    ------
    SafetyTrip
        When the fitted stage trips the safety chain on the sequence the real one passed.
    """
    H = replay(cfg, stage, ms, seq1)
    return lf.refit(cfg, ms.freqs_hz, H, coherence, linear), H


def correct(fit, refit):
    """The fit corrected by the bias the refit shows, with the correction's uncertainty.

    ``bias = refit - fit`` (for a positive parameter in logarithms: ``log refit - log fit``), the corrected value
    ``fit - bias`` (``fit² / refit``). The corrected value's error is the fit's (``σ_fit``) less the refit's
    (``σ_refit``: the replica carries its own noise, and its own misfit of the model class), independent, so
    ``σ = sqrt(σ_fit² + σ_refit²)``; the bias's own dependence on where it is evaluated (at the fit, not at the
    truth) is of second order in their difference.

    Parameters
    ----------
    fit, refit : dict
        :func:`~piezo_rt.tools.identify_linear.fit_linear` and
        :func:`~piezo_rt.tools.identify_linear.refit` of one structure.

    Returns
    -------
    dict
        Per fitted parameter: ``fit`` (the value fitted), ``refit``, ``bias`` (``fit - corrected``, in the
        parameter's unit), ``value`` (corrected where :data:`CORRECTED` lists it, else the fit's), ``sigma``
        (of ``value``: combined where corrected, else the fit's), ``sigma_fit``, ``sigma_refit``.
    """
    out = {}
    for name, s_fit in fit["sigma"].items():
        a, b = fit[name], refit[name]
        s_re = refit["sigma"].get(name, 0.0)
        if name in LINEAR:
            c = a - (b - a)
        else:
            c = a * math.exp(-(math.log(b) - math.log(a)))
        applied = name in CORRECTED
        out[name] = {"fit": a, "refit": b, "bias": a - c, "value": c if applied else a,
                     "sigma": math.hypot(s_fit, s_re) if applied else s_fit,
                     "sigma_fit": s_fit, "sigma_refit": s_re, "corrected": applied}
    return out


def corrected_linear(fit, corr, cfg, f_hz, H, coherence):
    """``fit`` with the corrected values and σ of ``corr`` (:func:`correct`), its figures against the
    measurement ``H`` (:func:`~piezo_rt.tools.identify_linear.figures`) for the corrected linear part."""
    p = dict(fit)
    p["sigma"] = dict(fit["sigma"])
    for name, c in corr.items():
        p[name] = c["value"]
        p["sigma"][name] = c["sigma"]
    p.update(lf.figures(cfg, p, f_hz, H, coherence))
    return p


def corrected(cfg, fit, stage_of, ms, seq1, H, coherence):
    """The fit corrected for its bias (:func:`bootstrap`, :func:`correct`), and the report of it.

    ``stage_of(p)`` is the fitted ``stage:`` (a plain dict) with the linear part ``p``. The check on the data:
    the written stage, simulated with its hysteresis under ``seq1`` (:func:`replay`), against the measured
    response ``H``, beside the uncorrected stage's (the bootstrap's replica). When a simulation of the fitted
    stage trips the safety chain (on the sequence the stage itself passed) the fit is kept uncorrected and the
    report says why.

    Returns
    -------
    linear : dict
        :func:`corrected_linear` (or ``fit`` itself).
    report : dict
        ``method``, ``fit_error_db_uncorrected`` and ``phase_error_deg_uncorrected`` (the fit's figures),
        ``replayed`` (``fitted`` and ``corrected``: :func:`~piezo_rt.tools.identify_linear.error_figures` of the
        simulated stage against the measurement), ``parameters`` (:func:`correct`; None: not corrected),
        ``skipped`` (None, or the reason).
    """
    report = {"method": METHOD, "fit_error_db_uncorrected": fit["fit_error_db"],
              "phase_error_deg_uncorrected": fit["phase_error_deg"], "replayed": None, "parameters": None,
              "skipped": None}
    try:
        refit, H_fit = bootstrap(cfg, stage_of(fit), fit, ms, seq1, coherence)
        corr = correct(fit, refit)
        lin = corrected_linear(fit, corr, cfg, ms.freqs_hz, H, coherence)
        H_lin = replay(cfg, stage_of(lin), ms, seq1)
    except SafetyTrip as exc:
        report["skipped"] = f"not corrected: the fitted stage's simulation tripped the safety chain ({exc})"
        return fit, report
    report.update(replayed={"fitted": lf.error_figures(H_fit, H, coherence),
                            "corrected": lf.error_figures(H_lin, H, coherence)}, parameters=corr)
    return lin, report
