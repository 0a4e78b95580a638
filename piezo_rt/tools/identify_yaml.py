"""MODEL.yaml of ``piezo-rt identify`` (docs/identify.md): the fitted ``stage:`` and the measured
``identified:`` as a config fragment, units and provenance in comments."""

from __future__ import annotations

import dataclasses
import typing

import numpy as np

from .. import config as C
from .. import yamlio
from .identify_linear import COHERENCE_MIN


#: what the excitation cannot measure, kept from the config's ``stage:`` (or assumed), and why (dotted keys
#: under ``stage``): the one list MODEL.yaml's comments and the JSON's ``from_prior`` print
FROM_PRIOR = {
    "substeps": "simulator detail (integration steps), not a property of the stage",
    "seed": "simulator detail (noise seed), not a property of the stage",
    "amplifier.gain": "not separable from piezo.nm_per_v: only their product is measured; it is folded into "
                      "piezo.nm_per_v (measured / this gain), the gain only sets the piezo-volt scale",
    "amplifier.output_min_v": "the amplifier's clamp (datasheet): the excitation stays inside it",
    "amplifier.output_max_v": "the amplifier's clamp (datasheet): the excitation stays inside it",
    "piezo.hysteresis.rate_s_per_v": "assumed 0: the triangles run at one rate",
    "sensor.nm_per_v": "the config's sensor: calibration (identification sees calibrated nm; a calibration error "
                       "ends up in piezo.nm_per_v)",
    "sensor.offset_v": "the config's sensor: calibration",
}

#: how each measured value of the written ``stage:`` was found
MEASURED = {
    "extra_delay_samples": "chosen on held-out lines (0..3)",
    "amplifier.bandwidth_hz": "fitted: the lower lag (interchangeable with the sensor's); null: the structure "
                              "chosen has no lag",
    "piezo.nm_per_v": "fitted on the triangles: the slope with every operator moving / amplifier.gain",
    "piezo.hysteresis.model": "the better of the two fits",
    "piezo.creep.gamma": "fitted on the hold", "piezo.creep.time_constants_s": "fitted on the hold (lags chosen "
                                                                              "on its last 40 %)",
    "mechanics.resonance_hz": "fitted; null: no mode below the Nyquist frequency (no notch)",
    "mechanics.damping_ratio": "fitted",
    "mechanics.second_resonance_hz": "fitted; null: no second mode (chosen on held-out lines)",
    "mechanics.second_damping_ratio": "fitted", "mechanics.second_gain_fraction": "fitted",
    "sensor.bandwidth_hz": "fitted: the higher lag; null: the structure chosen has fewer lags",
    "sensor.noise_nm_rms": "fitted: the hold's residual without the AI quantisation",
}


def from_prior(stage):
    """``{dotted key: reason}`` of the written ``stage:``'s values that were not measured: :data:`FROM_PRIOR`,
    and the parameters the chosen structure has no use for (kept from the config, unused)."""
    out = dict(FROM_PRIOR)
    m, h = stage["mechanics"], stage["piezo"]["hysteresis"]
    if m["resonance_hz"] is None:
        out["mechanics.damping_ratio"] = "unused: no mode (the config's value)"
    if m["second_resonance_hz"] is None:
        out["mechanics.second_damping_ratio"] = "unused: no second mode (the config's value)"
    unused = ("bw_a", "bw_b", "bw_gamma", "bw_dp") if h["model"] == "prandtl_ishlinskii" else \
        ("linear_weight", "thresholds_v", "weights")
    for k in unused:
        out[f"piezo.hysteresis.{k}"] = f"unused: the model is {h['model']} (the config's value)"
    return out


def _provenance(stage):
    out = dict(MEASURED)
    model = stage["piezo"]["hysteresis"]["model"]
    for k in (("linear_weight", "thresholds_v", "weights") if model == "prandtl_ishlinskii" else
              ("bw_a", "bw_b", "bw_gamma")):
        out[f"piezo.hysteresis.{k}"] = "fitted on the triangles" + (" (NNLS, thresholds on a grid)"
                                                                    if model == "prandtl_ishlinskii" else "")
    if model == "bouc_wen":
        out["piezo.hysteresis.bw_dp"] = "1: only A/d_p is identifiable, written as A with d_p = 1"
    out.update({k: "from the config: " + v for k, v in from_prior(stage).items()})
    return out


def _yaml_value(v, indent, width=110):
    if isinstance(v, str):
        return yamlio.scalar(v)
    if isinstance(v, (list, tuple)):
        items = [yamlio.number(x) for x in v]
        lines, cur = [], "["
        for i, it in enumerate(items):
            piece = it + (", " if i < len(items) - 1 else "")
            if len(cur) + len(piece) > width and cur.strip() not in ("[", ""):
                lines.append(cur.rstrip())
                cur = " "
            cur += piece
        lines.append(cur + "]")
        return "\n".join(lines)
    return yamlio.number(v)


def _field_meta(cls, path):
    """``(unit, doc)`` of the dotted ``path`` in the dataclass ``cls``."""
    for name in path[:-1]:
        cls = _hints(cls)[name]
    f = {f.name: f for f in dataclasses.fields(cls)}.get(path[-1])
    return (f.metadata.get("unit", ""), f.metadata.get("doc", "")) if f is not None else ("", "")


def _hints(cls):
    return typing.get_type_hints(cls)


def _emit(lines, data, cls, prefix, indent, provenance):
    for key, v in data.items():
        path = (*prefix, key)
        pad = " " * indent
        if isinstance(v, dict):
            lines.append(f"{pad}{key}:")
            _emit(lines, v, _hints(cls)[key], path, indent + 2, provenance)
            continue
        unit, doc = _field_meta(cls, (key,))
        note = provenance.get(".".join(path), "") if provenance is not None else ""
        comment = ", ".join(x for x in (unit, note or doc) if x)
        text = _yaml_value(v, indent + 2)
        if "\n" in text:                    # a long list: the key and its comment, then the list below it
            lines.append(f"{pad}{key}:".ljust(40) + (f" # {comment}" if comment else ""))
            lines.extend(f"{pad}  {t.strip()}" if i == 0 else f"{pad}   {t.strip()}"
                         for i, t in enumerate(text.split("\n")))
        else:
            line = f"{pad}{key}: {text}"
            lines.append(f"{line:<40} # {comment}" if comment else line)


def modes_text(res):
    if res["resonance_hz"] is None:
        return "no resonance below the Nyquist frequency"
    sig = res.get("sigma", {}).get("resonance_hz")
    text = f"resonance {res['resonance_hz']:.6g} Hz" + (f" ± {sig:.2g}" if sig is not None else "") + \
        f", damping {res['damping_ratio']:.4g}"
    if res.get("second_resonance_hz") is not None:
        text += (f", second mode {res['second_resonance_hz']:.6g} Hz, damping {res['second_damping_ratio']:.4g}, "
                 f"share {res['second_gain_fraction']:.4g}")
    return text


def model_yaml(res, config_path=None):
    """MODEL.yaml: a config fragment with the fitted ``stage:`` and the measured ``identified:`` sections,
    comments at the top (what was measured, when, with which config), units in comments, numbers at full
    precision. Drops into any config as it is."""
    ex, s = res["excitation"], res["hysteresis_residual_rms_nm"]
    runs = res["runs"]
    slew = sum(r["slew_limited"] for r in runs)
    uhf = max(r["u_hf_rms_max_v"] for r in runs)
    head = [
        "# piezo_rt stage model, identified by `piezo-rt identify` (piezo_rt/tools/identify*.py; procedure: "
        "docs/identify.md)",
        f"# measured: {res['started']} on the {res['backend']} backend at {res['sample_rate_hz']:g} Hz, config "
        f"{config_path or '(in memory)'}",
        f"# excitation (open loop, safety chain active): ramp to {ex['operating_point_v']:g} V, hold (creep); "
        f"multi-sine of {ex['lines']} lines",
        f"#   {ex['f_min_hz']:g}-{ex['f_max_hz']:g} Hz, {ex['amplitude_v_rms']:g} V rms (1/f above {ex['corner_hz']:.4g} Hz, "
        f"crest factor {ex['crest_factor']:.3g}), {ex['periods']} + 1 periods of {ex['period_s']:g} s;",
        f"#   triangles at {ex['triangle_hz']:g} Hz: minor {ex['minor_loop_v']:.4g} V around the operating point, "
        f"large {ex['large_loop_v'][0]:g}-{ex['large_loop_v'][1]:.4g} V; {ex['duration_s']:.2f} s in all",
        f"#   trip: none; slew-limited samples: {slew}; largest step {ex['max_step_v']:.4g} V "
        f"(limit {ex['slew_step_limit_v']:.4g} V); rms above 1 kHz {uhf:.4g} V (trip {ex['hf_rms_limit_v']:g} V)",
        f"# structure (chosen on held-out lines: {res['structure']['rule']}): {res['structure']['modes']} mode(s), "
        f"{res['structure']['lags']} lag(s), {res['structure']['extra_delay_samples']} extra delay sample(s); "
        f"creep {res['structure']['creep_lags']} lag(s)",
        f"# fit: {modes_text(res)}, static gain {res['dc_gain_nm_per_v']:.6g} nm/V (sensor nm per AO V),",
        f"#   small-signal gain {res['small_signal_gain_nm_per_v']:.6g} nm/V; {res['fit_error_db']:.3g} dB and "
        f"{res['phase_error_deg']:.3g} deg rms over {res['lines_used']} lines with coherence >= {COHERENCE_MIN:g} "
        f"(min {res['coherence_min']:.3f});",
        f"#   hysteresis {res['hysteresis_model']} (residual {s['prandtl_ishlinskii']:.4g} nm rms Prandtl-Ishlinskii, "
        f"{s['bouc_wen']:.4g} nm Bouc-Wen);",
        f"#   minor loop {res['hysteresis_percent']:.3g} % of its {res['minor_span_nm']:.4g} nm span (model "
        f"{res['hysteresis_percent_model']:.3g} %)",
        "# the amplifier and the sensor lag are interchangeable in the response: the lower bandwidth is the "
        "amplifier's.",
        f"# feedforward: controller.feedforward.gain_nm_per_v: {yamlio.number(res['dc_gain_nm_per_v'])}",
    ]
    head += ["# from the config's stage:, not measured (key: reason):"]
    head += [f"#   {k}: {v}" for k, v in res["from_prior"].items()]
    lines = head + ["", "stage:"]
    _emit(lines, res["stage"], C.StageConfig, (), 2, _provenance(res["stage"]))
    lines += ["", "identified:                             # what was measured (the controller ignores it)"]
    _emit(lines, res["identified"], C.IdentifiedConfig, (), 2, None)
    return "\n".join(lines) + "\n"
