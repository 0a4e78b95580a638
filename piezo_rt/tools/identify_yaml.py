"""MODEL.yaml of ``piezo-rt identify`` (docs/identify.md): the fitted ``stage:`` and the measured
``identified:`` as a config fragment, units and provenance in comments."""

from __future__ import annotations

import dataclasses
import typing

import numpy as np

from .. import config as C
from .. import yamlio
from .identify_response import COHERENCE_MIN


#: where each value of the written ``stage:`` comes from (dotted keys under ``stage``)
PROVENANCE = {
    "substeps": "the config's (simulator detail)", "seed": "the config's (simulator detail)",
    "extra_delay_samples": "fitted (0..3)",
    "amplifier.gain": "the config's (E-503 datasheet; not identifiable apart from piezo.nm_per_v)",
    "amplifier.output_min_v": "the config's (datasheet)", "amplifier.output_max_v": "the config's (datasheet)",
    "amplifier.bandwidth_hz": "fitted: the lower of the two lags (interchangeable with the sensor's)",
    "piezo.nm_per_v": "fitted: the slope with every operator moving",
    "piezo.hysteresis.model": "the better of the two fits",
    "piezo.hysteresis.rate_s_per_v": "not identified (one triangle rate)",
    "piezo.creep.gamma": "fitted on the hold", "piezo.creep.time_constants_s": "the config's",
    "mechanics.resonance_hz": "fitted", "mechanics.damping_ratio": "fitted",
    "sensor.nm_per_v": "the config's sensor: calibration (identification sees calibrated nm)",
    "sensor.offset_v": "from the config's sensor: calibration",
    "sensor.bandwidth_hz": "fitted: the higher of the two lags",
    "sensor.noise_nm_rms": "fitted: the hold's residual without the AI quantisation",
}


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


def _provenance(stage):
    out = dict(PROVENANCE)
    model = stage["piezo"]["hysteresis"]["model"]
    fitted = ("linear_weight", "thresholds_v", "weights") if model == "prandtl_ishlinskii" else \
        ("bw_a", "bw_b", "bw_gamma")
    unused = ("bw_a", "bw_b", "bw_gamma", "bw_dp") if model == "prandtl_ishlinskii" else \
        ("linear_weight", "thresholds_v", "weights")
    for k in unused:
        out[f"piezo.hysteresis.{k}"] = f"the config's (unused: the model is {model})"
    for k in fitted:
        out[f"piezo.hysteresis.{k}"] = "fitted on the triangles" + (" (NNLS, thresholds on a grid)"
                                                                    if model == "prandtl_ishlinskii" else "")
    if model == "bouc_wen":
        out["piezo.hysteresis.bw_dp"] = "the config's (fixed: only A/d_p is identifiable)"
    return out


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
        f"# fit: resonance {res['resonance_hz']:.6g} Hz, damping {res['damping_ratio']:.4g}, static gain "
        f"{res['dc_gain_nm_per_v']:.6g} nm/V (sensor nm per AO V),",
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
    lines = head + ["", "stage:"]
    _emit(lines, res["stage"], C.StageConfig, (), 2, _provenance(res["stage"]))
    lines += ["", "identified:                             # what was measured (the controller ignores it)"]
    _emit(lines, res["identified"], C.IdentifiedConfig, (), 2, None)
    return "\n".join(lines) + "\n"
