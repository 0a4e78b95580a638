"""``piezo-rt report``: run the experiments and the benchmarks, write the results page (``docs/results.md``).

The page is generated, never edited: every table sits between two markers,
``<!-- results:NAME -->`` and ``<!-- /results:NAME -->``, so that
``tests/test_results.py`` can regenerate the fast ones (:data:`QUICK`: Table 1
at 312.5 nm and Table 2, deterministic simulations) and compare them with the
committed page to the printed digit. The machine, the date, the commit and the
benchmark table are outside the compared sections (they change from run to run).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import time
from pathlib import Path

from .. import config as C
from . import experiments as E

#: Table 1's amplitudes (nm): the paper's, then larger strokes
AMPLITUDES_NM = (312.5, 5000.0, 40000.0)
#: the sections ``--quick`` regenerates (and the test compares)
QUICK = ("table1-312.5", "table2")
_MARK = re.compile(r"<!-- results:(?P<name>[\w.\-]+) -->\n(?P<body>.*?)<!-- /results:(?P=name) -->", re.S)

#: what the tuner scores its candidates on (``tuning._run("multisine", ...)``): say it beside the tables
TUNER_REFERENCES = ("the multi-sine y_m of Table 2 (1 + 10 + 50 + 100 Hz at 312.5 nm) on the tuning's family of "
                    "stages")


def _table1_name(a):
    return f"table1-{a:g}"


# ------------------------------------------------------------------ running
def collect(config=None, quick=False, soak_s=5.0, log=None):
    """Run what the page shows; returns ``{section name: experiment result, "meta": ...}``.

    ``quick``: only :data:`QUICK` (seconds each). Otherwise also Table 1 at 5
    and 40 µm, the robustness runs of the config's law, of the PI with the same
    feedforward and of the paper's PI baseline, the derivatives sweep, and
    ``piezo-rt bench`` (``soak_s`` of memory soak).
    """
    from . import tuning
    log = log or (lambda s: None)
    path = config or C.default_config()
    cfg = C.load(path)
    pi_ff = C.replace(cfg, **{"controller.law": "pi"})
    pi = C.replace(pi_ff, **{"controller.feedforward.enabled": False})
    jobs = [(_table1_name(a), lambda a=a: E.table1(cfg, a)) for a in AMPLITUDES_NM[:1 if quick else None]]
    jobs.append(("table2", lambda: E.table2(cfg)))
    if not quick:
        paper = C.load(C.preset_path("paper.yaml"))
        jobs += [("paper", lambda: E.table1(C.replace(paper, **{"experiment.window_s": 1.0}))),
                 ("robustness", lambda: {"law": tuning.robustness(cfg), "pi_feedforward": tuning.robustness(pi_ff),
                                         "pi": tuning.robustness(pi)}),
                 ("derivatives", lambda: E.derivatives(cfg))]
    res = {}
    load_start = _load()
    for name, fn in jobs:
        t = time.monotonic()
        res[name] = fn()
        log(f"report: {name} in {time.monotonic() - t:.0f} s")
    from . import bench
    if not quick:
        res["bench"] = _bench(bench, path, soak_s, log)
    res["meta"] = {"config": str(path), "quick": quick, "machine": bench.machine_info(),
                   "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": commit(),
                   "load": [load_start, _load()],
                   "stage": res["table2"]["stage"]}
    return res


def _bench(bench, path, soak_s, log):
    """``piezo-rt bench`` entry by entry: one that fails (a daemon not ready in time on a loaded machine)
    is listed with its error instead of losing the page."""
    out, failed = None, []
    for name in bench.ENTRIES:
        t = time.monotonic()
        try:
            r = bench.run(soak_s=soak_s, config=path, only=(name,))
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            failed.append({"name": name, "error": str(exc).strip().splitlines()[-1][:300]})
            log(f"report: bench {name} failed: {failed[-1]['error']}")
            continue
        log(f"report: bench {name} in {time.monotonic() - t:.0f} s")
        if out is None:
            out = dict(r, results=[])
        out["results"] += r["results"]
    out = out or {"machine": bench.machine_info(), "results": [], "repeats": 0, "command": "piezo-rt bench --json"}
    out["command"] = f"piezo-rt bench --json --soak {soak_s:g}"
    out["failed"] = failed
    return out


def _load():
    """The machine's 1-minute load average (the benchmarks depend on it; the simulations do not)."""
    try:
        return round(os.getloadavg()[0], 1)
    except OSError:
        return None


def commit():
    """The checkout's commit (``+ local changes`` when the code, configs or pyproject.toml differ), or ``unknown``."""
    here = Path(__file__).resolve().parent

    def git(*a):
        return subprocess.run(["git", *a], cwd=here, capture_output=True, text=True, timeout=30, check=True).stdout
    try:
        sha = git("rev-parse", "--short=10", "HEAD").strip()
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", "piezo_rt", "configs",
                    "pyproject.toml").strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return sha + (" + local changes" if dirty else "")


# ------------------------------------------------------------------ rendering
def _finite(x):
    return x is not None and math.isfinite(x)


def _pct(x):
    return f"{100 * x:.2f}"


def _mv(v):
    return f"{1000 * v:.2f}"


def _trip(r):
    return r["trip"] or "none"


def _lc(r):
    return "yes" if r["limit_cycle"] else "no"


def render_table1(res):
    """Table 1 at one amplitude: markdown lines."""
    a = res["amplitude_nm"]
    out = [f"eq. (25) with A = {a:g} nm (offset = amplitude = A), e_percent = e_rms / {res['span_nm']:g} nm; "
           f"`piezo-rt experiment table1 --amplitude-nm {a:g}`", "",
           "| f | e_rms | e_percent | paper e_percent | ÷ paper | slew-limited | command above 1 kHz | error peak "
           "| limit cycle | trip |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        if not _finite(r["e_rms_nm"]):          # a trip ended the run: no steady state to judge
            out.append(f"| {r['f_hz']:g} Hz | — | — | {r['paper_e_percent']:.2f} % | — | "
                       f"{_pct(r['slew_limited_fraction'])} % | {_mv(r['u_hf_rms_v'])} mV | "
                       f"{r['error_peak_nm']:.2f} nm at {r['error_peak_hz']:.1f} Hz | {_lc(r)} | {_trip(r)} |")
            continue
        out.append(f"| {r['f_hz']:g} Hz | {r['e_rms_nm']:.2f} nm | {r['e_percent']:.3f} % | "
                   f"{r['paper_e_percent']:.2f} % | {r['e_percent'] / r['paper_e_percent']:.3f} | "
                   f"{_pct(r['slew_limited_fraction'])} % | {_mv(r['u_hf_rms_v'])} mV | "
                   f"{r['error_peak_nm']:.2f} nm at {r['error_peak_hz']:.1f} Hz | {_lc(r)} | {_trip(r)} |")
    tripped = [r for r in res["rows"] if not _finite(r["e_rms_nm"])]
    if tripped:
        out += ["", f"{len(tripped)} of {len(res['rows'])} runs ended in a trip (ramped to 0 V): no e_rms."]
    else:
        worst = max(res["rows"], key=lambda r: r["e_percent"] / r["paper_e_percent"])
        out += ["", f"At most {worst['e_percent'] / worst['paper_e_percent']:.3f} of the paper's e_percent (at "
                f"{worst['f_hz']:g} Hz); limit cycle in any row: {'yes' if res['limit_cycle'] else 'no'}."]
    return out


def render_paper(res):
    """Table 1 with the paper's own settings (``configs/paper.yaml``): markdown lines."""
    out = ["`configs/paper.yaml`: eq. (27) alone with the paper's gains (ρ2 = 0.7 V, ε = 10, τ = 1 ms), window "
           f"[{res['window_s'][0]:g}, {res['window_s'][1]:g}) s: `piezo-rt experiment table1 --config "
           "configs/paper.yaml`", ""] + render_table1(res)[2:]
    out += ["", "With a thin boundary layer the law acts as a relay on σ̂; on a 10 µm/V stage its 0.7 V switching "
            "excites the resonance until a trip ends the run and ramps to 0 V "
            "([background.md](background.md#the-papers-gains-in-a-sampled-loop)). The paper's gains carry units it "
            "does not state; the product's controller is tuned ([tuning.md](tuning.md))."]
    return out


def render_table2(res):
    """Table 2: markdown lines."""
    p = res["paper"]
    rows = [(f"`{res['law']}`", res["smc"]), ("PI, the paper's baseline (no feedforward)", res["pi"])]
    if res.get("pi_feedforward"):
        rows.append(("PI + the same feedforward", res["pi_feedforward"]))
    out = ["multi-sine y_m (1 + 10 + 50 + 100 Hz, eq. 25's offset and amplitude 312.5 nm): "
           "`piezo-rt experiment table2`", "",
           "| controller | e_rms | e_percent | slew-limited | command above 1 kHz | limit cycle | trip |",
           "|---|---|---|---|---|---|---|"]
    for name, r in rows:
        out.append(f"| {name} | {r['e_rms_nm']:.2f} nm | {r['e_percent']:.2f} % | {_pct(r['slew_limited_fraction'])} % "
                   f"| {_mv(r['u_hf_rms_v'])} mV | {_lc(r)} | {_trip(r)} |")
    out += ["", f"Ratio to the paper's baseline: **{res['ratio']:.4f}** (paper {p['ratio']}: {p['smc_e_rms_nm']} / "
            f"{p['pi_e_rms_nm']} nm)" + (f"; to the PI with the same feedforward: {res['ratio_pi_feedforward']:.4f}"
                                          if res.get("ratio_pi_feedforward") else "") + ". PI gains K_P = "
            f"{res['pi_gains']['kp_v_per_nm']:.4g} V/nm, K_I = {res['pi_gains']['ki_v_per_nm_s']:.4g} V/(nm·s)."]
    if res.get("ratio_pi_feedforward"):
        out += ["", "Most of the ratio to the paper's baseline is the feedforward (the identified stage's static gain "
                "and the exact inverse of its Prandtl–Ishlinskii hysteresis), not the sliding mode: compare the law "
                "with the PI that has the same feedforward."]
    if res["pi_gains"]["kp_v_per_nm"] < 1e-6:
        out += ["", "The PI is tuned by the same robust rule as the law ([tuning.md](tuning.md)); it settles on "
                "integral control (K_P negligible): with the stage's one-sample delay, its resonance and the "
                "family's gain ×2, a proportional term buys no bandwidth the margins allow."]
    return out


def _gm_pm(r):
    if "gain_margin_db" not in r:
        return "—"
    gm, pm = r["gain_margin_db"], r["phase_margin_deg"]
    g = f"{gm:.1f} dB" if gm is not None and math.isfinite(gm) else "∞"
    p = f"{pm:.1f}°" if pm is not None and math.isfinite(pm) else "∞"
    return f"{g} / {p}" + ("" if r.get("stable", True) else " (unstable)")


def render_robustness(res):
    """The family of stages: margins and multi-sine runs of three controllers, markdown lines."""
    law, ff, pi = res["law"], res["pi_feedforward"], res["pi"]
    by = {n: {r["member"]: r for r in x["rows"]} for n, x in (("ff", ff), ("pi", pi))}
    out = ["The controller fixed, each member of the family: the linearised loop's gain and phase margins on the "
           "member's linear model, and a nonlinear multi-sine run of the hard loop on it: "
           "`piezo-rt experiment robustness [--config CONFIG]` (the PI columns: the config with `controller.law: pi`, "
           "with and without `controller.feedforward.enabled`).", "",
           f"| member | `{law['law']}` GM / PM | e_rms | PI + feedforward GM / PM | e_rms | PI (paper's baseline) "
           "e_rms |", "|---|---|---|---|---|---|"]
    for r in law["rows"]:
        f, p = by["ff"].get(r["member"]), by["pi"].get(r["member"])
        ff_cells = f"{_gm_pm(f)} | {f['e_rms_nm']:.2f} nm" if f else "— | —"
        pi_cell = f"{p['e_rms_nm']:.2f} nm" if p else "—"
        out.append(f"| {r['member']} | {_gm_pm(r)} | {r['e_rms_nm']:.2f} nm | {ff_cells} | {pi_cell} |")
    every = [r for x in (law, ff, pi) for r in x["rows"]]
    tripped = sorted({f"{r['member']}" for r in every if r["trip"]})
    cycles = sorted({f"{r['member']}" for r in every if r["limit_cycle"]})
    unstable = sorted({f"{r['member']}" for r in every if r.get("stable") is False})
    out += ["", f"Over the three controllers and every member: unstable {', '.join(unstable) or 'none'}; tripped "
            f"{', '.join(tripped) or 'none'}; limit cycle {', '.join(cycles) or 'none'}; at most "
            f"{_pct(max(r['slew_limited_fraction'] for r in every))} % of samples slew-limited; the command above "
            f"1 kHz at most {_mv(max(r['u_hf_rms_v'] for r in every))} mV rms. Worst e_rms of "
            f"`{law['law']}`: {law['worst_e_rms_nm']:.2f} nm "
            f"({max(law['rows'], key=lambda r: r['e_rms_nm'])['member']}).",
            "", "The feedforward's model is the identified stage: on a member whose gain or hysteresis differs, its "
            "inverse is wrong by that much (with hysteresis off it adds the hysteresis it meant to cancel), so "
            "those rows show what identification is worth. The notch sits at the identified resonance; a member "
            "whose resonance moved keeps less gain margin: re-identify after a change to the stage."]
    return out


_ORDERS = ("e (nm)", "ė (nm/s)", "ë (nm/s²)", "e⃛ (nm/s³)")


def render_derivatives(res):
    """Figs. 7-8 at the config's τ and the sweep over τ: markdown lines."""
    tau = res["observer_time_unit_s"]
    out = [f"The error of the 1 Hz run of eq. (27) alone (noise on; rms {res['error_rms_nm']:.1f} nm) fed to the LTR "
           f"observer (the paper's δ = μ = 1, ξ = {res['observer_xi']:g}) and to the low-pass (q = 20π) + backward "
           "differences of eq. (26); the truth is the simulator's noise-free error, differentiated spectrally below "
           f"{res['truth_band_hz']:g} Hz: `piezo-rt experiment derivatives`. At the config's time unit "
           f"τ = {tau:g} s (`experiment.derivatives_time_unit_s`; observer poles "
           f"{min(res['observer_poles_hz']):.2f}–{max(res['observer_poles_hz']):.2f} Hz):", "",
           "| order | true rms | LTR error | low-pass + difference error | low-pass ÷ LTR |", "|---|---|---|---|---|"]
    for r, name in zip(res["rows"], _ORDERS):
        out.append(f"| {name} | {r['true_rms']:.4g} | {r['ltr_rms']:.4g} | {r['lpf_rms']:.4g} | "
                   f"{r['lpf_over_ltr']:.3g} |")
    out += ["", "The same error over the observer's time unit τ (the low-pass's error does not depend on it): "
            "low-pass error ÷ LTR error per order, above 1 where LTR is better.", "",
            "| τ | observer poles | " + " | ".join(_ORDERS) + " |", "|---|---|---|---|---|---|"]
    for s in res["sweep"]:
        lo, hi = s["poles_hz"]
        cells = " | ".join(f"**{x:.3g}**" if x < 1.0 else f"{x:.3g}" for x in s["lpf_over_ltr"])
        out.append(f"| {s['time_unit_s']:g} s | {lo:.3g}–{hi:.3g} Hz | {cells} |")
    wins = res["ltr_better_on_every_order_s"]
    loses = []
    for k, name in enumerate(_ORDERS):
        bad = [(s["time_unit_s"], 1.0 / s["lpf_over_ltr"][k]) for s in res["sweep"] if s["lpf_over_ltr"][k] < 1.0]
        if bad:
            loses.append(f"{name.split()[0]} at τ = {', '.join(f'{t:g}' for t, _ in bad)} s (up to "
                         f"{max(x for _, x in bad):.3g}× worse)")
    out += ["", f"LTR is better on every order at τ = {', '.join(f'{t:g}' for t in wins) or 'none of these'} s "
            "(bold: where the low-pass is better)" + (f"; it loses on {'; '.join(loses)}." if loses else "."),
            "A slower observer (large τ) lags the error's derivatives; a faster one (small τ) amplifies the 2 nm "
            "sensor noise in the higher derivatives. The tracking loop's observer runs at "
            f"τ = {res['tracking_time_unit_s']:.3g} s, near a kilohertz: one parameter set cannot serve a 1 Hz "
            "derivative estimate and a 100 Hz loop (background: [the time unit](background.md#time-unit))."]
    return out


def sections(res):
    """``{section name: markdown text}`` of every section ``res`` holds (the text between the markers)."""
    out = {}
    for a in AMPLITUDES_NM:
        if _table1_name(a) in res:
            out[_table1_name(a)] = render_table1(res[_table1_name(a)])
    out["table2"] = render_table2(res["table2"])
    if "paper" in res:
        out["paper"] = render_paper(res["paper"])
    if "robustness" in res:
        out["robustness"] = render_robustness(res["robustness"])
    if "derivatives" in res:
        out["derivatives"] = render_derivatives(res["derivatives"])
    if "bench" in res:
        from . import bench
        out["bench"] = bench.markdown(res["bench"]).splitlines()
        out["bench"] += [f"- `{f['name']}` did not run: {f['error']}" for f in res["bench"].get("failed", [])]
    return {k: "\n".join(v) + "\n" for k, v in out.items()}


def read_sections(text):
    """``{section name: text}`` of a results page (what :func:`sections` wrote)."""
    return {m["name"]: m["body"] for m in _MARK.finditer(text)}


_TITLES = {"table1-312.5": "Table 1 at the paper's amplitude, 312.5 nm", "table1-5000": "Table 1 at 5 µm",
           "table1-40000": "Table 1 at 40 µm (80 % of the stroke)", "table2": "Table 2: the multi-sine",
           "paper": "The paper's own gains on this stage",
           "robustness": "Margins and robustness on the family of stages",
           "derivatives": "Derivatives (Figs. 7–8) over the observer's time unit",
           "bench": "Benchmarks (`piezo-rt bench`)"}


def _provenance(m):
    """The page's first paragraph: the command, the date, the commit, the machine and its load."""
    mc = m["machine"]
    cmd = "piezo-rt report" + (" --quick" if m["quick"] else "") + " --out docs/results.md"
    line = (f"Generated by `{cmd}` on {m['date']}, commit {m['commit']}, config `{Path(m['config']).name}`; machine: "
            f"{mc['cpu']} ({mc['cores']} cores), Linux {mc['kernel']}, Python {mc['python']}, numba {mc['numba']}, "
            f"numpy {mc['numpy']}")
    load = m.get("load")
    if load and None not in load:
        line += (f"; load average {load[0]:g} at the start, {load[1]:g} at the end ({mc['cores']} cores: the "
                 "benchmarks' figures, ratios included, depend on it; the simulations do not)")
    line += (". Do not edit: `tests/test_results.py` regenerates Table 1 at 312.5 nm and Table 2 and compares them "
             "with this page to the printed digit.")
    return line + (" `--quick`: only those two tables." if m["quick"] else "")


def render(res):
    """The whole results page (markdown)."""
    m = res["meta"]
    st = m["stage"]
    secs = sections(res)
    head = ["# Results", "", _provenance(m), "",
        "Every run is the hard loop itself (the daemon's compiled loop, safety chain and telemetry included) on the "
        "simulated stage with a virtual clock. The stage is not made easy: open-loop hysteresis "
        f"{st['hysteresis_percent']:.1f} % of the span at 625 nm and {st['hysteresis_full_stroke_percent']:.1f} % over "
        f"the {st['stroke_um']:g} µm stroke, {st['noise_nm_rms']:g} nm rms sensor noise, 16-bit AI and AO "
        f"({st['ai_lsb_nm']:.3g} nm per AI code), creep (γ = {st['creep_gamma']:g}), a {st['resonance_hz']:g} Hz "
        f"resonance with ζ = {st['damping_ratio']:g}, {st['amplifier_bandwidth_hz']:g} Hz amplifier and "
        f"{st['sensor_bandwidth_hz']:g} Hz sensor bandwidths, and the one-sample AO delay of hardware-timed single "
        f"point at {st['sample_rate_hz']:g} Hz. e_rms is the rms tracking error in steady state, over "
        "t ∈ [1 s, 3 s) of each run (`experiment.settle_s`, `window_s`); e_percent is e_rms over 2A, the sine's "
        "peak-to-peak span, as in the paper (625 nm at its amplitude A = 312.5 nm; Table 2 and the robustness rows "
        "use 625 nm too). The columns beside e_rms (slew-limited fraction, command above 1 kHz, "
        "the error's dominant line, limit cycle, trip) are what one e_rms figure can hide: "
        "[safety.md](safety.md#what-e_rms-hides).", "",
        f"**In-sample.** The tuner that made the config's controller scored its candidates on {TUNER_REFERENCES}. "
        "Table 2 is therefore in-sample, and Table 1's four sines are that multi-sine's components; the robustness "
        "table replays the tuner's own family and two members it never scored. The Table 1 amplitudes of 5 and "
        "40 µm, the derivatives and the benchmarks were not optimised against. (`piezo-rt tune` now scores on "
        "4 + 16 + 64 + 124 Hz, disjoint from both tables; the presets were tuned before that change.)", "",
        "Each table's command prints the same figures (`--json` for the machine-readable result, `--plot DIR` for "
        "the paper's Figs. 7–10 as PNG, with `pip install -e '.[plot]'`).", ""]
    body = []
    for name, text in secs.items():
        body += [f"## {_TITLES[name]}", "", f"<!-- results:{name} -->", text.rstrip("\n"), f"<!-- /results:{name} -->",
                 ""]
        if name == "bench":
            body += ["What each figure is, and the one-hour soak: [performance.md](performance.md).", ""]
    return "\n".join(head + body)
