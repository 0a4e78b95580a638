"""``piezo-rt verify``: the loop's margins measured in closed loop, on the stage that is there.

The controller runs as configured (its feedforward off: it does not change the feedback loop), holding
``verify.offset_nm``; a small multi-sine ``d`` is added to that reference through the hard loop, so that
in the 1-DOF loop ``y = T r`` and ``e = y - r = -S r`` with ``L = -K P`` broken at the command:

    S(jω) = -E/R,    L(jω) = -Y/E = (1 - S)/S,

from the recorded reading ``y`` and error ``e`` at the excited lines, averaged over whole periods.
The gain margin, phase margin and peak sensitivity come from ``L`` interpolated between the lines
(magnitude in log, phase unwrapped, over log frequency) with the same rule as the model's
(:func:`piezo_rt.tools.margins.margins`), beside the model's prediction
(:func:`piezo_rt.tools.margins.analyse`, at the stage's large-signal gain, and at its small-signal gain:
a small excitation sees the hysteresis's small-signal slope). docs/verify.md has the method and its limits.
"""

from __future__ import annotations

import numpy as np

from .. import config as C
from ..errors import ConfigError
from ..plant import model
from . import margins as mg
from . import tuning

#: the interpolation grid between measured lines (points)
GRID_POINTS = 4000


def reference_lines(cfg):
    """The excitation's lines: ``(harmonics, period_samples)`` of ``verify:`` (multiples of ``f_min_hz``)."""
    from .identify_excitation import line_grid
    v = cfg.verify
    return line_grid("verify", "the measurement", v.f_min_hz, v.f_max_fraction, v.lines, cfg.daq.sample_rate_hz, 8)


def reference_signal(cfg, schroeder):
    """The reference played, nm per sample: a raised-cosine ramp from 0 to ``verify.offset_nm``, a settle,
    then ``periods + 1`` periods of the multi-sine (rms ``verify.amplitude_nm``) on the offset.

    ``schroeder(harmonics, amplitudes, n_per)`` makes one low-crest period. Returns ``(r_nm, start, n_per,
    harmonics)``: the measured periods begin at sample ``start`` (one period after the settle is discarded).
    """
    v = cfg.verify
    fs = cfg.daq.sample_rate_hz
    h, n_per = reference_lines(cfg)
    one = schroeder(h, np.ones(len(h)), n_per)
    one = one * (v.amplitude_nm / np.sqrt(np.mean(one ** 2)))
    n_ramp = max(1, int(round(v.ramp_s * fs)))
    ramp = v.offset_nm * 0.5 * (1 - np.cos(np.pi * np.arange(n_ramp) / n_ramp))
    hold = np.full(int(round(v.settle_s * fs)), v.offset_nm)
    fade = np.minimum(1.0, np.arange(n_per) / (0.1 * n_per))        # the first (discarded) period fades in
    r = np.concatenate([ramp, hold, v.offset_nm + fade * one, v.offset_nm + np.tile(one, v.periods)])
    start = n_ramp + len(hold) + n_per
    return r, start, n_per, h


def line_spectra(x, start, n_per, periods, harmonics):
    """The lines ``harmonics`` of each measured period of ``x``: complex, shape ``(periods, lines)``."""
    seg = np.asarray(x[start:start + periods * n_per], dtype=float).reshape(periods, n_per)
    return np.fft.rfft(seg, axis=1)[:, harmonics]


def loop_from_lines(Y, E, R):
    """``L = -Y/E`` and ``S = -E/R`` from period-by-period line spectra (each ``(periods, lines)``).

    Returns ``(L, S, coherence)``: the ratios of the period-averaged spectra and, per line, the fraction of
    the error's power that is repeatable over the periods (1: no noise).
    """
    Ym, Em, Rm = Y.mean(axis=0), E.mean(axis=0), R.mean(axis=0)
    L = -Ym / Em
    S = -Em / Rm
    p = Y.shape[0]
    noise = np.sum(np.abs(E - Em) ** 2, axis=0) / max(p - 1, 1)
    coherence = np.abs(Em) ** 2 / (np.abs(Em) ** 2 + noise / p)
    return L, S, coherence


def margins_from_lines(f_hz, L):
    """:func:`~piezo_rt.tools.margins.margins` and the peak sensitivity of ``L`` measured at the lines ``f_hz``,
    interpolated between them (log magnitude, unwrapped phase, over log frequency)."""
    f = np.geomspace(f_hz[0], f_hz[-1], GRID_POINTS)
    lf = np.log(f_hz)
    mag = np.exp(np.interp(np.log(f), lf, np.log(np.abs(L))))
    ph = np.interp(np.log(f), lf, np.unwrap(np.angle(L)))
    Lg = mag * np.exp(1j * ph)
    out = mg.margins(Lg, f)
    out["peak_sensitivity_db"] = float(20 * np.log10(np.max(np.abs(1.0 / (1.0 + Lg)))))
    return out, f, Lg


def verify_config(cfg):
    """``cfg`` set up for the measurement: the reference is the played file (one value per sample, amplitude 1,
    offset 0, no slew limit), the feedforward off; controller, filters and safety as configured."""
    return C.replace(cfg, **{
        "controller.feedforward.enabled": False,
        "reference.kind": "file", "reference.file": "verify", "reference.file_rate_hz": cfg.daq.sample_rate_hz,
        "reference.amplitude_nm": 1.0, "reference.offset_nm": 0.0, "reference.slew_nm_s": 1e12})


def judge(measured, predicted):
    """The JSON of ``piezo-rt verify``: measured margins beside the prediction, ``passed`` against the tuning's
    bars (:data:`~piezo_rt.tools.tuning.GM_MIN_DB`, :data:`~piezo_rt.tools.tuning.PM_MIN_DEG`)."""
    gm, pm = measured["gain_margin_db"], measured["phase_margin_deg"]
    return {"gain_margin_db": gm, "phase_margin_deg": pm, "peak_sensitivity_db": measured["peak_sensitivity_db"],
            "phase_crossover_hz": measured["phase_crossover_hz"], "crossover_hz": measured["crossover_hz"],
            "predicted_gain_margin_db": predicted["gain_margin_db"],
            "predicted_phase_margin_deg": predicted["phase_margin_deg"],
            "gain_margin_bar_db": tuning.GM_MIN_DB, "phase_margin_bar_deg": tuning.PM_MIN_DEG,
            "passed": bool(gm >= tuning.GM_MIN_DB and pm >= tuning.PM_MIN_DEG)}


def verify(cfg, log=None):
    """Measure the margins of the loop of ``cfg`` on its backend (sim or daqmx), closed loop.

    Parameters
    ----------
    cfg : Config
        Controller, filters and safety as they will run; ``verify:`` the excitation; ``daq:`` the backend.
    log : callable, optional
        Progress lines.

    Returns
    -------
    dict
        :func:`judge`'s keys, plus ``lines`` (``f_hz``, ``L``, ``S``, ``coherence`` per line), ``excitation``
        and ``run`` (the run's figures: trip, late, missed, slew-limited samples).

    Raises
    ------
    SafetyTrip
        When the safety chain stopped the run (ramped to 0 V).
    """
    from .identify_excitation import schroeder
    from .identify_run import DeviceLockFor, play
    log = log or (lambda s: None)
    v = cfg.verify
    r, start, n_per, h = reference_signal(cfg, schroeder)
    c = verify_config(cfg)
    fs = cfg.daq.sample_rate_hz
    log(f"verify: {len(h)} lines {h[0] * v.f_min_hz:g}-{h[-1] * v.f_min_hz:g} Hz, {v.amplitude_nm:g} nm rms around "
        f"{v.offset_nm:g} nm, {len(r) / fs:.2f} s on the {cfg.daq.backend} backend")
    with DeviceLockFor(cfg):
        rec = play(c, r, "verify")
    y = rec.y_nm
    e = y - r
    Y = line_spectra(y, start, n_per, v.periods, h)
    E = line_spectra(e, start, n_per, v.periods, h)
    R = line_spectra(r, start, n_per, v.periods, h)
    L, S, coh = loop_from_lines(Y, E, R)
    f = h * v.f_min_hz
    keep = coh >= 0.5
    if np.count_nonzero(keep) < 8:
        raise ConfigError(f"verify.amplitude_nm: {v.amplitude_nm:g} nm rms is too small for this stage's noise: "
                          f"{np.count_nonzero(keep)} of {len(h)} lines are repeatable (coherence >= 0.5); raise it")
    measured, _, _ = margins_from_lines(f[keep], L[keep])
    predicted = mg.analyse(cfg)
    f_grid = mg.frequency_grid(cfg)
    small = mg.margins(mg.loop_response(cfg, f_grid, plant=model.linear_model(cfg, small_signal=True)), f_grid)
    out = judge(measured, predicted)
    out["predicted_small_signal_gain_margin_db"] = small["gain_margin_db"]
    out["predicted_small_signal_phase_margin_deg"] = small["phase_margin_deg"]
    out.update(backend=cfg.daq.backend, run=rec.figures,
               excitation={"lines": int(len(h)), "f_min_hz": float(f[0]), "f_max_hz": float(f[-1]),
                           "amplitude_nm_rms": v.amplitude_nm, "offset_nm": v.offset_nm, "periods": v.periods,
                           "duration_s": len(r) / fs, "lines_used": int(np.count_nonzero(keep))},
               lines={"f_hz": f, "loop_gain_db": 20 * np.log10(np.abs(L)), "loop_phase_deg": np.degrees(np.angle(L)),
                      "sensitivity_db": 20 * np.log10(np.abs(S)), "coherence": coh})
    return out
