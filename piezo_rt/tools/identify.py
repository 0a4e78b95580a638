"""``piezo-rt identify``: measure the stage in open loop and fit a ``stage:`` model to it (docs/identify.md).

Two runs of the hard loop (:mod:`piezo_rt.runtime.loop`) on the configured
backend, law ``open_loop`` (the reference is the command), the whole safety
chain active:

1. ramp to ``identify.operating_point_v``, hold ``creep_s`` (creep), a
   periodic multi-sine around the operating point (frequency response and
   coherence), ramp to 0 V;
2. ramp to the operating point, two minor triangles of ``minor_span_nm``
   (sized by the small-signal gain of run 1), two large triangles from
   ``large_min_v`` to ``large_max_v`` (hysteresis), ramp to 0 V.

Fits, in the config's own ``stage:`` schema: the linear part with
:func:`piezo_rt.plant.model.linear_model` as the model (complex log-error
least squares), the hysteresis (Prandtl-Ishlinskii by NNLS and Bouc-Wen, the
better kept), the creep factor γ and the sensor noise. :func:`identify` returns
everything; :func:`model_yaml` writes the config fragment.
"""

from __future__ import annotations

import math

import time

import numpy as np

from .. import config as C
from ..plant import model as pm
from . import identify_bias as ib
from . import identify_creep as cr
from . import identify_excitation as ex
from . import identify_hysteresis as hy
from . import identify_linear as lf
from . import identify_response as fr
from . import identify_run as ir
from . import identify_yaml as iy


#: Bouc-Wen is chosen only where its residual is below this fraction of Prandtl-Ishlinskii's. Where the loops
#: hold no hysteresis the two fit the noise alike, and Bouc-Wen degenerates (B -> 0: its h grows as A v, a gain
#: change, and its c and sigma lose their meaning); Prandtl-Ishlinskii then reduces to the linear stage.
BOUC_WEN_MIN_GAIN = 0.8


#: the linear part's keys in ``stage:`` and their names in the fit (:func:`~piezo_rt.tools.identify_linear.unpack`)
LINEAR_KEYS = (("mechanics.resonance_hz", "resonance_hz"), ("mechanics.damping_ratio", "damping_ratio"),
               ("mechanics.second_resonance_hz", "second_resonance_hz"),
               ("mechanics.second_damping_ratio", "second_damping_ratio"),
               ("mechanics.second_gain_fraction", "second_gain_fraction"),
               ("amplifier.bandwidth_hz", "amplifier_bandwidth_hz"), ("sensor.bandwidth_hz", "sensor_bandwidth_hz"))


def _sigma(x):
    """A 1-σ for ``identified:``: 0 (not estimated) where the fit gave none, or none finite."""
    x = float(x or 0.0)
    return x if math.isfinite(x) and x > 0.0 else 0.0


def choose_hysteresis(pi, bw):
    """The hysteresis fit identify keeps: Bouc-Wen where its residual is below :data:`BOUC_WEN_MIN_GAIN` x
    Prandtl-Ishlinskii's, else Prandtl-Ishlinskii."""
    return bw if bw["residual_rms_nm"] < BOUC_WEN_MIN_GAIN * pi["residual_rms_nm"] else pi


def fitted_stage(cfg, linear, hyst, creep):
    """The ``stage:`` section (a plain dict) of the fitted model, in the config's schema: what the structure
    has no place for (a second mode's damping, a mode's damping where there is no mode) keeps the config's
    value, unused."""
    st, sens = cfg.stage, cfg.sensor
    h = C.to_dict(st.piezo.hysteresis)
    h["rate_s_per_v"] = 0.0
    if hyst["model"] == "prandtl_ishlinskii":
        h.update(model="prandtl_ishlinskii", linear_weight=hyst["linear_weight"], thresholds_v=hyst["thresholds_v"],
                 weights=hyst["weights"])
    else:
        h.update(model="bouc_wen", bw_a=hyst["bw_a"], bw_b=hyst["bw_b"], bw_gamma=hyst["bw_gamma"],
                 bw_dp=hyst["bw_dp"])
    m = st.mechanics
    two = linear["second_resonance_hz"] is not None
    return {
        "substeps": st.substeps, "seed": st.seed, "extra_delay_samples": int(linear["extra_delay_samples"]),
        "amplifier": {"gain": st.amplifier.gain, "output_min_v": st.amplifier.output_min_v,
                      "output_max_v": st.amplifier.output_max_v, "bandwidth_hz": linear["amplifier_bandwidth_hz"]},
        "piezo": {"nm_per_v": hyst["nm_per_v"], "hysteresis": h,
                  "creep": {"gamma": creep["gamma"], "time_constants_s": list(creep["time_constants_s"])}},
        "mechanics": {"resonance_hz": linear["resonance_hz"],
                      "damping_ratio": linear["damping_ratio"] if linear["resonance_hz"] is not None
                      else m.damping_ratio,
                      "second_resonance_hz": linear["second_resonance_hz"],
                      "second_damping_ratio": linear["second_damping_ratio"] if two else m.second_damping_ratio,
                      "second_gain_fraction": linear["second_gain_fraction"] if two else 0.0},
        "sensor": {"nm_per_v": sens.nm_per_v, "offset_v": -sens.offset_nm / sens.nm_per_v + 0.0,
                   "bandwidth_hz": linear["sensor_bandwidth_hz"], "noise_nm_rms": creep["noise_nm_rms"]},
    }


def measured(stage, linear, hyst, creep, dc_gain_nm_per_v, dc_sigma, corr=None):
    """Every measured value of the fitted stage with its 1-σ from the data (dotted keys under ``stage``);
    ``sigma`` None: chosen, not estimated (the structure). The linear part's values are corrected for the fit's
    bias where ``corr`` (:func:`~piezo_rt.tools.identify_bias.correct`) has it: their ``bias`` is what was taken
    off the fitted value (``value = fit - bias``)."""
    ls, hs, cs = linear["sigma"], hyst["sigma"], creep["sigma"]
    out = {"extra_delay_samples": (stage["extra_delay_samples"], None),
           "piezo.nm_per_v": (hyst["nm_per_v"], hs["nm_per_v"]),
           "static_gain_nm_per_v": (dc_gain_nm_per_v, dc_sigma),
           "piezo.creep.gamma": (creep["gamma"], cs["gamma"]),
           "piezo.creep.time_constants_s": (creep["time_constants_s"], cs["time_constants_s"]),
           "sensor.noise_nm_rms": (creep["noise_nm_rms"], cs["noise_nm_rms"]),
           "piezo.hysteresis.model": (hyst["model"], None)}
    for key, name in LINEAR_KEYS:
        if name in ls:
            out[key] = (linear[name], ls[name])
        elif linear.get(name) is None and name.endswith(("resonance_hz", "bandwidth_hz")):
            out[key] = (None, None)          # measured as absent: the structure has none
    if hyst["model"] == "prandtl_ishlinskii":
        out["piezo.hysteresis.linear_weight"] = (hyst["linear_weight"], hs["linear_weight"])
        out["piezo.hysteresis.thresholds_v"] = (hyst["thresholds_v"], None)
        out["piezo.hysteresis.weights"] = (hyst["weights"], None)
    else:
        for k in ("bw_a", "bw_b", "bw_gamma"):
            out[f"piezo.hysteresis.{k}"] = (hyst[k], hs[k])
        out["piezo.hysteresis.bw_dp"] = (1.0, None)
    res = {k: {"value": v, "sigma": s} for k, (v, s) in out.items()}
    for key, name in LINEAR_KEYS:
        if corr and name in corr and corr[name]["corrected"] and key in res:
            res[key]["bias"] = corr[name]["bias"]
    return res


def identify(cfg, log=None):
    """Identify the stage behind ``cfg``'s backend (the procedure of docs/identify.md).

    Parameters
    ----------
    cfg : Config
        Backend, safety chain, ``identify:`` (the excitation), ``sensor:`` (the calibration) and, for the
        sim backend and the fake driver, ``stage:`` (the truth). The fitted model keeps from the config only
        what the excitation cannot measure (:func:`~piezo_rt.tools.identify_yaml.from_prior`, with the reason).
    log : callable, optional
        Progress messages.

    Returns
    -------
    dict
        ``stage`` (the fitted ``stage:`` section), ``identified`` (the measured response), the figures
        (``resonance_hz``, ``damping_ratio``, ``dc_gain_nm_per_v``, ``fit_error_db``, ``coherence_min``,
        ``hysteresis_percent``, ...), ``structure`` (the one chosen and the held-out scores), ``sigma``,
        ``measured`` (value and 1-σ per key), ``from_prior`` (key: reason), ``excitation`` and ``runs`` (each
        run's figures), and under ``_series``
        the data for the plots.

    Raises
    ------
    ConfigError
        An excitation the safety limits or the sensor range do not allow.
    SafetyTrip, DriverError
        From the runs (the output ramped to 0 V).
    """
    log = log or (lambda msg: None)
    idf, T = cfg.identify, cfg.period_s
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    ms = ex.multisine(cfg)
    ex.check_excitation(cfg, ms)
    seq1 = ex.first_sequence(cfg, ms)
    N = len(ms.u_v)
    with ir.DeviceLockFor(cfg):
        log(f"run 1: ramp to {idf.operating_point_v:g} V, hold {idf.creep_s:g} s, multi-sine {len(ms.freqs_hz)} lines "
            f"{ms.freqs_hz[0]:g}-{ms.freqs_hz[-1]:g} Hz, {idf.amplitude_v:g} V rms, {idf.periods} + 1 periods")
        clock, cpu0 = [time.perf_counter()], time.process_time()
        rec1 = ir.play_sequence(cfg, seq1.u_v)
        clock.append(time.perf_counter())
        creep = cr.fit_creep(cfg, rec1.y_nm, seq1.parts["hold"])
        clock.append(time.perf_counter())
        H, coh = fr.frequency_response(rec1.u_v, rec1.y_nm, ms, seq1.parts["multisine"][0] + N, idf.periods)
        lin = lf.fit_linear(cfg, ms.freqs_hz, H, coh)
        clock.append(time.perf_counter())
        log(f"linear fit: {lin['structure']['modes']} mode(s), {lin['structure']['lags']} lag(s), "
            f"{lin['structure']['extra_delay_samples']} extra delay sample(s) (held-out lines); creep "
            f"{creep['lags']} lag(s)")
        K = lin["gain_nm_per_v"]
        minor_v = idf.minor_span_nm / K
        top = ex.large_loop_top(cfg, creep, K)
        seq2 = ex.second_sequence(cfg, minor_v, top)
        log(f"run 2: minor loop {minor_v:.4g} V around {idf.operating_point_v:g} V, large loop "
            f"{idf.large_min_v:g}-{top:.4g} V, {idf.triangle_hz:g} Hz")
        rec2 = ir.play_sequence(cfg, seq2.u_v)
        clock.append(time.perf_counter())
    G = cfg.stage.amplifier.gain
    tau = lf.group_delay_samples(cfg, lin)
    v = hy.piezo_volts(cfg, rec2.u_v, tau)
    u_al = v / G
    y2 = rec2.y_nm
    n_tri = int(round(1.0 / (idf.triangle_hz * T)))
    m0, m1 = seq2.parts["minor"]
    l0 = seq2.parts["large"][0]
    end = seq2.parts["ramp_down"][0]
    weights = np.ones(end)
    weights[m0:m1] = max(1.0, (top - idf.large_min_v) / minor_v)      # both loops' relative errors count
    grid = hy.threshold_grid(G * minor_v, G * (top - idf.large_min_v))
    pi = hy.fit_prandtl_ishlinskii(cfg, v[:end], y2[:end], weights, creep, grid)
    bw = hy.fit_bouc_wen(cfg, v[:end], y2[:end], weights, creep)
    hyst = choose_hysteresis(pi, bw)
    if hyst is pi:                  # Σθ's σ with the threshold grid's and the creep's: refits on the same data
        hyst = pi = hy.with_systematic(cfg, v[:end], y2[:end], weights, creep, grid, pi)
    # the loops without the creep: at the operating point it drifts by tens of nm/s, as wide as the minor loop
    y2_0 = cr.remove_creep(creep, T, y2)
    fit_0 = cr.remove_creep(creep, T, hyst["fit_nm"])
    minor = hy.loop_figures(u_al, y2_0, m0 + n_tri, n_tri)
    large = hy.loop_figures(u_al, y2_0, l0 + n_tri, n_tri)
    minor_model = hy.loop_figures(u_al[:end], fit_0, m0 + n_tri, n_tri)
    large_model = hy.loop_figures(u_al[:end], fit_0, l0 + n_tri, n_tri)
    clock.append(time.perf_counter())
    # the linear fit's bias, measured on the fitted model (a simulated run 1, the structure kept), and corrected
    lin, bias = ib.corrected(cfg, lin, lambda p: fitted_stage(cfg, p, hyst, creep), ms, seq1, H, coh)
    stage = fitted_stage(cfg, lin, hyst, creep)
    clock.append(time.perf_counter())
    phase = fr.phase_on_model_deg(H, lin["model_response"])
    identified = {
        "freqs_hz": [float(x) for x in ms.freqs_hz], "magnitude_nm_per_v": [float(x) for x in np.abs(H)],
        "phase_deg": [float(x) for x in phase], "coherence": [float(min(max(x, 0.0), 1.0)) for x in coh],
        "operating_point_v": idf.operating_point_v, "amplitude_v": idf.amplitude_v,
        "small_signal_gain_nm_per_v": K, "fit_error_db": lin["fit_error_db"],
        "hysteresis_percent": minor["hysteresis_percent"]}
    f_dense = np.geomspace(0.5 * ms.freqs_hz[0], 0.499 / T, 600)
    H_dense = lf.model_response(cfg, lin, f_dense)
    data = C.to_dict(cfg)
    data["stage"], data["identified"] = stage, identified
    fitted_cfg = C.from_dict(data)            # the fragment validates in the config it came from
    dc = pm.static_gain_nm_per_v(fitted_cfg)
    dc_sigma = dc * hyst["sigma"]["nm_per_v"] / hyst["nm_per_v"]
    meas = measured(stage, lin, hyst, creep, dc, dc_sigma, bias["parameters"])
    ls = lin["sigma"]
    identified.update({"static_gain_sigma_nm_per_v": _sigma(dc_sigma),    # what the tuner's family spans
                       **{f"{k}_sigma{u}": _sigma(ls.get(n)) for k, n, u in (
                           ("resonance", "resonance_hz", "_hz"), ("damping", "damping_ratio", ""),
                           ("amplifier_bandwidth", "amplifier_bandwidth_hz", "_hz"),
                           ("sensor_bandwidth", "sensor_bandwidth_hz", "_hz"))}})
    res = {
        "started": started, "backend": cfg.daq.backend, "sample_rate_hz": cfg.daq.sample_rate_hz,
        "resonance_hz": lin["resonance_hz"], "damping_ratio": lin["damping_ratio"], "dc_gain_nm_per_v": dc,
        "fit_error_db": lin["fit_error_db"], "phase_error_deg": lin["phase_error_deg"],
        "coherence_min": lin["coherence_min"], "lines_used": lin["lines_used"],
        "hysteresis_percent": minor["hysteresis_percent"],
        "hysteresis_percent_model": minor_model["hysteresis_percent"],
        "hysteresis_percent_with_creep": hy.loop_figures(u_al, y2, m0 + n_tri, n_tri)["hysteresis_percent"],
        "large_loop_hysteresis_percent": large["hysteresis_percent"],
        "large_loop_hysteresis_percent_model": large_model["hysteresis_percent"],
        "minor_span_nm": minor["span_nm"], "large_span_nm": large["span_nm"],
        "small_signal_gain_nm_per_v": K,
        "amplifier_bandwidth_hz": lin["amplifier_bandwidth_hz"], "sensor_bandwidth_hz": lin["sensor_bandwidth_hz"],
        "extra_delay_samples": lin["extra_delay_samples"],
        "hysteresis_phase_deg": float(np.degrees(lin["hysteresis_phase_rad"])),
        "bias": bias,
        "second_resonance_hz": lin["second_resonance_hz"], "second_damping_ratio": lin["second_damping_ratio"],
        "second_gain_fraction": lin["second_gain_fraction"],
        "structure": {**lin["structure"], "creep_lags": creep["lags"], "rule": lin["holdout_rule"],
                      "holdout_rms": lin["holdout_rms"], "creep_holdout_rms_nm": creep["holdout_rms_nm"]},
        "sigma": {"resonance_hz": lin["sigma"].get("resonance_hz"), "damping_ratio": lin["sigma"].get("damping_ratio"),
                  "dc_gain_nm_per_v": dc_sigma, "amplifier_bandwidth_hz": lin["sigma"].get("amplifier_bandwidth_hz"),
                  "sensor_bandwidth_hz": lin["sigma"].get("sensor_bandwidth_hz"),
                  "creep_gamma": creep["sigma"]["gamma"], "noise_nm_rms": creep["sigma"]["noise_nm_rms"]},
        "measured": meas, "from_prior": iy.from_prior(stage),
        "hysteresis_model": hyst["model"], "piezo_nm_per_v": hyst["nm_per_v"],
        "static_gain_systematic": hyst.get("systematic"),       # Bouc-Wen: None
        "hysteresis_residual_rms_nm": {"prandtl_ishlinskii": pi["residual_rms_nm"], "bouc_wen": bw["residual_rms_nm"]},
        "creep_gamma": creep["gamma"], "creep_time_constants_s": creep["time_constants_s"],
        "noise_nm_rms": creep["noise_nm_rms"],
        "hold_residual_rms_nm": creep["residual_rms_nm"],
        "excitation": {
            "operating_point_v": idf.operating_point_v, "lines": len(ms.freqs_hz),
            "f_min_hz": float(ms.freqs_hz[0]), "f_max_hz": float(ms.freqs_hz[-1]), "amplitude_v_rms": idf.amplitude_v,
            "corner_hz": ms.corner_hz, "crest_factor": ms.crest_factor, "max_step_v": ms.max_step_v,
            "slew_step_limit_v": cfg.safety.slew_v_per_s * T, "hf_rms_v": ms.hf_rms_v,
            "hf_rms_limit_v": cfg.safety.max_u_hf_rms_v, "period_s": N * T, "periods": idf.periods,
            "minor_loop_v": minor_v, "large_loop_v": [idf.large_min_v, top], "triangle_hz": idf.triangle_hz,
            "duration_s": (len(seq1.u_v) + len(seq2.u_v)) * T},
        "runs": [rec1.figures, rec2.figures],
        "wall_s": {**dict(zip(("run_1", "creep_fit", "linear_fit", "run_2", "hysteresis_fits", "bias"),
                              map(float, np.diff(clock)))),
                   "total": clock[-1] - clock[0], "cpu_total": time.process_time() - cpu0},
        "trip": None,
        "stage": stage, "identified": identified,
        "_series": {"H": H, "H_model": lin["model_response"], "coherence": coh, "freqs_hz": ms.freqs_hz,
                    "phase_deg": phase, "f_dense_hz": f_dense, "H_dense": H_dense,
                    "minor": minor, "large": large, "minor_model": minor_model, "large_model": large_model,
                    "pi": {k: v for k, v in pi.items() if k != "fit_nm"}, "bw": {k: v for k, v in bw.items()
                                                                                 if k != "fit_nm"}},
    }
    return res
