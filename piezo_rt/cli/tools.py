"""The tool commands of ``piezo-rt``: design, experiment, check, tune, identify, bench, report, configs."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from .. import metrics
from ..errors import EXIT_DAQ, EXIT_OK, TuneFailed, UsageError
from .common import clean, json_default, load_config, print_json, require_matplotlib


# ------------------------------------------------------------------ design
def cmd_design(args):
    from ..control import controller as ctl
    from ..control import observer as obs
    from ..control import smc
    cfg = load_config(args.config)
    d = ctl.design_observer(cfg)
    tau = cfg.controller.time_unit_s
    lam = ctl.surface_lambdas(cfg)
    sp = smc.surface_poles(lam)
    res = {
        "time_unit_s": tau,
        "sample_period_s": cfg.period_s,
        "observer": {
            "r": d.r, "delta": cfg.observer.delta, "mu": cfg.observer.mu, "xi": cfg.observer.xi,
            "alpha": d.alpha, "method": d.method,
            "L": d.L.tolist(),
            "L_closed_form": obs.closed_form_gain(d.r, cfg.observer.delta, cfg.observer.mu, cfg.observer.xi).tolist(),
            "riccati_residual_max": d.riccati_residual,
            "poles_per_time_unit": [[p.real, p.imag] for p in d.poles],
            "poles_hz": d.poles_hz.tolist(),
            "discrete_poles_abs": np.abs(d.discrete_poles).tolist(),
            "Ad": d.Ad.tolist(), "Bd": d.Bd.tolist(), "Cd": d.Cd.tolist(), "Dd": d.Dd.tolist(),
            "warnings": list(d.warnings),
        },
        "surface": {"lambdas": list(cfg.controller.lambdas),
                    "poles_per_time_unit": [[p.real, p.imag] for p in sp],
                    "poles_hz": (np.abs(sp) / (2 * np.pi * tau)).tolist()},
    }
    if args.json:
        print_json(res)
        return EXIT_OK
    o = res["observer"]
    print(f"time unit τ = {tau:g} s, sample period T = {cfg.period_s:g} s ({cfg.daq.sample_rate_hz:g} Hz)")
    print(f"observer (eq. 16-17): r = {d.r}, δ = {o['delta']:g}, μ = {o['mu']:g}, ξ = {o['xi']:g}, α = {d.alpha:g}")
    print(f"  L (1/τ^k)          = {np.array2string(d.L, precision=6)}")
    print(f"  L closed form      = {np.array2string(np.array(o['L_closed_form']), precision=6)}")
    print(f"  Riccati residual   = {o['riccati_residual_max']:.3g}")
    print(f"  poles (1/τ)        = {np.array2string(d.poles, precision=4)}")
    print(f"  poles (Hz)         = {np.array2string(d.poles_hz, precision=2)}")
    print(f"  discretised ({d.method}): |z| = {np.array2string(np.abs(d.discrete_poles), precision=5)}")
    for name in ("Ad", "Bd", "Cd", "Dd"):
        print(f"  {name} =\n{np.array2string(getattr(d, name), precision=6, max_line_width=120)}")
    print(f"surface (eq. 19): λ = {list(cfg.controller.lambdas)}, poles (Hz) = "
          f"{np.array2string(np.array(res['surface']['poles_hz']), precision=2)}")
    for w in d.warnings:
        print(f"warning: {w}")
    return EXIT_OK


# ------------------------------------------------------------------ experiment
#: the figures beside every e_rms (docs/safety.md, "What e_rms hides")
_JUDGE_HEAD = f"{'slew %':>7} {'u_hf mV':>8} {'peak Hz':>8} {'peak nm':>8} {'LC':>4}  trip"


def _judge_cells(r):
    return (f"{100 * r['slew_limited_fraction']:7.2f} {1000 * r['u_hf_rms_v']:8.2f} {r['error_peak_hz']:8.1f} "
            f"{r['error_peak_nm']:8.2f} {'yes' if r['limit_cycle'] else 'no':>4}  {r['trip'] or 'none'}")


def _print_table1(res):
    print(f"Table 1 on the simulated stage (law {res['law']}, y_r = A + A sin(2π f t + 1.5π), A = "
          f"{res['amplitude_nm']:g} nm, e_% = e_rms / {res['span_nm']:g} nm; window "
          f"[{res['window_s'][0]:g}, {res['window_s'][1]:g}) s)")
    print(f"{'f (Hz)':>7} {'e_rms nm':>10} {'e_%':>7} {'paper e_%':>9} " + _JUDGE_HEAD)
    for r in res["rows"]:
        print(f"{r['f_hz']:7g} {r['e_rms_nm']:10.2f} {r['e_percent']:7.3f} {r['paper_e_percent']:9.2f} "
              + _judge_cells(r))
    print(f"at or below the paper: {res['at_or_below_paper']}; a limit cycle in any row: {res['limit_cycle']}")


def _print_table2(res):
    print(f"Table 2 on the simulated stage (multi-sine 1+10+50+100 Hz, window "
          f"[{res['window_s'][0]:g}, {res['window_s'][1]:g}) s)")
    p = res["paper"]
    print(f"{'':>22} {'e_rms nm':>10} {'e_%':>7} " + _JUDGE_HEAD)
    rows = [(res["law"], res["smc"]), ("pi (paper's baseline)", res["pi"])]
    if res.get("pi_feedforward"):
        rows.append(("pi + feedforward", res["pi_feedforward"]))
    for name, r in rows:
        print(f"{name:>22} {r['e_rms_nm']:10.2f} {r['e_percent']:7.2f} " + _judge_cells(r))
    extra = f", against pi + feedforward {res['ratio_pi_feedforward']:.4f}" if res.get("ratio_pi_feedforward") else ""
    print(f"  ratio {res['ratio']:.4f} (paper {p['ratio']}: {p['smc_e_rms_nm']} / {p['pi_e_rms_nm']} nm){extra}")
    g = res["pi_gains"]
    print(f"  PI gains K_P = {g['kp_v_per_nm']:.4g} V/nm, K_I = {g['ki_v_per_nm_s']:.4g} V/(nm s)")


def _print_robustness(res):
    print(f"The {res['law']} controller on the family of stages around the config's (multi-sine y_m):")
    print(f"{'stage':>20} {'GM dB':>6} {'PM deg':>7} {'stable':>6} {'e_rms nm':>9} " + _JUDGE_HEAD)
    for r in res["rows"]:
        gm = f"{r['gain_margin_db']:6.1f}" if "gain_margin_db" in r else f"{'—':>6}"
        pm = f"{r['phase_margin_deg']:7.1f}" if "phase_margin_deg" in r else f"{'—':>7}"
        st = ("yes" if r["stable"] else "NO") if "stable" in r else "—"
        print(f"{r['member']:>20} {gm} {pm} {st:>6} {r['e_rms_nm']:9.2f} " + _judge_cells(r))
    print(f"worst e_rms {res['worst_e_rms_nm']:.2f} nm; limit cycle in any row: {res['limit_cycle']}; "
          f"tripped: {', '.join(res['tripped']) or 'none'}")
    print(f"{res['note']}; the check " + ("passed" if res["passed"] else "FAILED: " + "; ".join(res["failed"])))


def _print_derivatives(res):
    print(f"Derivatives of the noisy 1 Hz tracking error (rms {res['error_rms_nm']:.2f} nm), rms estimation error "
          f"in nm/s^k; LTR time unit {res['observer_time_unit_s']:g} s (poles {res['observer_poles_hz']} Hz), "
          f"low-pass q = 20π")
    print(f"{'order':>6} {'true rms':>12} {'LTR':>12} {'LPF+diff':>12} {'LPF/LTR':>9}")
    for r in res["rows"]:
        print(f"{r['order']:6d} {r['true_rms']:12.4g} {r['ltr_rms']:12.4g} {r['lpf_rms']:12.4g} {r['lpf_over_ltr']:9.3g}")
    print("LPF/LTR error ratio over the observer's time unit τ (> 1: LTR better)")
    print(f"{'τ (s)':>8} {'poles Hz':>15} " + " ".join(f"{'order ' + str(k):>9}" for k in range(4)))
    for s in res["sweep"]:
        lo, hi = s["poles_hz"]
        poles = f"{lo:.3g}-{hi:.3g}"
        print(f"{s['time_unit_s']:8g} {poles:>15} " + " ".join(f"{x:9.3g}" for x in s["lpf_over_ltr"]))
    wins = ", ".join(f"{t:g}" for t in res["ltr_better_on_every_order_s"]) or "none"
    print(f"LTR better on every order at τ = {wins} s")


def _print_stage(st):
    print(f"stage: hysteresis {st['hysteresis_percent']:.2f} % at {metrics.SPAN_NM:g} nm, {st['hysteresis_full_stroke_percent']:.2f} % "
          f"over the full stroke; noise {st['noise_nm_rms']:g} nm rms; AI LSB {st['ai_lsb_nm']:.3g} nm; stroke "
          f"{st['stroke_um']:g} µm; resonance {st['resonance_hz']:g} Hz, ζ = {st['damping_ratio']:g}; "
          f"{st['sample_rate_hz']:g} Hz")


def cmd_experiment(args):
    from ..tools import experiments as E
    cfg = load_config(args.config)
    if args.plot:
        require_matplotlib()
    if args.amplitude_nm is not None and args.name != "table1":
        raise UsageError("--amplitude-nm goes with table1")
    if getattr(args, "learning", False):
        if args.name not in ("table1", "table2") or args.plot:
            raise UsageError("--learning goes with table1 or table2, without --plot")
        res = E.learning_table(cfg, args.name, args.amplitude_nm if args.amplitude_nm is not None else 312.5)
        if args.json:
            print_json(res)
        else:
            for r in res["rows"]:
                print(f"{r['label']:>10}: synchronous error {r['without']['sync_e_rms_nm']:9.3f} nm without, "
                      f"{r['with']['sync_e_rms_nm']:9.3f} nm with learning (x{r['sync_ratio']:.4f}); e_rms "
                      f"{r['without']['e_rms_nm']:.3f} / {r['with']['e_rms_nm']:.3f} nm; 90 % learned after "
                      f"{r['periods_to_settle']} periods")
        return EXIT_OK
    if args.name == "table1":
        res = E.table1(cfg, args.amplitude_nm if args.amplitude_nm is not None else 312.5)
    else:
        from ..tools import tuning
        res = {"table2": E.table2, "derivatives": E.derivatives, "robustness": tuning.robustness}[args.name](cfg)
    if args.name == "derivatives":
        res["stage"] = E.stage_figures(cfg)
    if args.plot:
        from ..tools import plots
        res["plots"] = plots.plot(args.name, cfg, res, Path(args.plot))
    if args.json:
        print_json(res)
    else:
        {"table1": _print_table1, "table2": _print_table2, "derivatives": _print_derivatives,
         "robustness": _print_robustness}[args.name](res)
        _print_stage(res["stage"])
        for p in res.get("plots", []):
            print(f"wrote {p}")
    return EXIT_OK


# ------------------------------------------------------------------ check, tune
def cmd_check(args):
    from .. import config as C
    sources = []
    cfg = C.from_dict(C.load_data(args.config, sources))
    from ..control import controller as ctl
    from ..control import reference as ref
    ref.check_reach(cfg)                        # what the daemon refuses at start
    if cfg.controller.learning.enabled:         # the learning's convergence, on the model and the tuning's family
        from ..runtime import learning_design
        from ..tools import margins
        lr = learning_design.check(cfg, margins.family(cfg))
        print(f"learning: margin {lr['margin']:.3f} on the model ({lr['harmonics']} harmonics of "
              f"{lr['period_s']:g} s)")
        for m in lr["family"]:
            if not m["admitted"]:
                print(f"warning: learning does not converge with margin on family member {m['name']!r}: "
                      f"|Q(1 - L G)| {m['rho']:.3f} at {m['at_hz']:g} Hz (margin {m['margin']:+.3f})",
                      file=sys.stderr)
    d = ctl.design_observer(cfg)
    for w in d.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.hardware:
        from ..runtime import daqmx
        results = daqmx.device_check(cfg.daq)
        for r in results:
            print(f"{'ok  ' if r.ok else 'FAIL'} {r.name}: {r.message}")
        if not all(r.ok for r in results):
            return EXIT_DAQ
    if args.show:                               # YAML on stdout: piping it to a file gives a config that loads
        from .. import yamlio
        chain = " over ".join(map(str, sources))
        print(f"# {args.config}: ok. The config as it runs ({chain}): every key, defaults included\n"
              f"# (piezo-rt check {args.config} --show)")
        sys.stdout.write(yamlio.dump(C.to_dict(cfg)))
        return EXIT_OK
    over = f" (over {' over '.join(map(str, sources[1:]))})" if len(sources) > 1 else ""
    print(f"{args.config}: ok{over}")
    return EXIT_OK


def stage_line(cfg, path, stage):
    """The one line that says which ``stage:`` the tune designs for: ``--stage``'s, or the config's own
    (named in the file of its ``base:`` chain that states it), which on the sim backend is the plant itself."""
    from .. import config as C
    if stage:
        return f"tune: on the stage: of {stage} (--stage), with its identified: section"
    sources = []
    C.load_data(path, sources)
    origin = next((p for p in sources if "stage" in C.parse(C.read_text(p), str(p))), None)
    where = "the defaults' stage:" if origin is None else f"the stage: section of {origin}" + \
        (f" (the base of {path})" if origin != sources[0] else "")
    note = ("on the sim backend that is the simulated plant itself, not an identified model"
            if cfg.daq.backend == "sim" else "not a model measured on this rig unless identify wrote it")
    return f"tune: on {where}: {note}; --stage MODEL.yaml tunes on an identified model"


def tuned_text(src, out, values):
    """The text ``tune --out`` writes: the config ``src`` with ``values`` (dotted keys) replaced. An overlay
    stays an overlay over the same base: only the values that differ from the base's (or that it states
    already) are written, and a relative ``base:`` path is made relative to ``out``'s directory."""
    from .. import config as C
    from .. import yamlio
    from ..tools import yamledit
    text = C.read_text(src)
    own = C.parse(text, str(src))
    if C.BASE_KEY in own:
        base = own[C.BASE_KEY]
        base_path = C.resolve(base, relative_to=src)
        below = C.flatten(C.to_dict(C.load(base_path)))
        stated = C.flatten({k: v for k, v in own.items() if k != C.BASE_KEY})
        plain = (lambda v: list(v) if isinstance(v, tuple) else v)
        values = {k: v for k, v in values.items() if k in stated or below.get(k) != plain(v)}
        if os.path.lexists(Path(src).parent / base) and not os.path.isabs(base):     # a path, not a preset's name
            moved = os.path.relpath(os.path.abspath(base_path), os.path.dirname(os.path.abspath(out)))
            if moved != base:
                values[C.BASE_KEY] = moved
    try:
        return yamledit.replace_values(text, values)
    except C.ConfigError as exc:               # a layout the editor does not handle: the values, without comments
        print(f"tune: warning: {exc}; {out} is written without {src}'s comments", file=sys.stderr)
        nested = {}
        for key, value in values.items():
            node = nested
            *parents, last = key.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[last] = list(value) if isinstance(value, tuple) else value
        return yamlio.dump(C.overlay(own, nested))


def _with_tuned_on(text, stage):
    """``text`` with its top-level ``tuned_on:`` section (if any) replaced by the model the controller was
    tuned on (``recorded: true`` and that ``stage:``), what ``set`` checks against (docs/tuning.md §7)."""
    from .. import yamlio
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.startswith("tuned_on:")), None)
    if start is not None:
        end = next((j for j in range(start + 1, len(lines)) if lines[j][:1] not in ("", " ", "\n", "#")),
                   len(lines))
        lines = lines[:start] + lines[end:]
    body = yamlio.dump({"recorded": True, "stage": stage}, indent=2)     # numbers read back as numbers
    block = ("\ntuned_on:                       # the stage model piezo-rt tune tuned the controller on (set checks "
             "a new controller on it)\n" + body.rstrip("\n") + "\n")
    return "".join(lines).rstrip("\n") + "\n" + block


def cmd_tune(args):
    """``piezo-rt tune [LAW] CONFIG [--stage MODEL.yaml] [--out TUNED.yaml]``: the robust tuning."""
    import time as _time
    from .. import config as C
    from ..tools import tuning_search
    if len(args.target) > 2:
        raise UsageError("tune takes [LAW] CONFIG")
    law, path = (args.target if len(args.target) == 2 else (None, args.target[0]))
    legacy = {"smc": "boundary_layer"}
    law = legacy.get(law, law)
    if law is not None and law not in ("tracking_smc", "boundary_layer", "pi"):
        raise UsageError(f"{law!r}: the law to tune must be one of tracking_smc, boundary_layer (or smc), pi")
    src = C.resolve(path)
    cfg = load_config(src)
    if args.stage:
        cfg = C.merge_fragment(cfg, args.stage)
    if law:
        cfg = C.replace(cfg, **{"controller.law": law})
    if args.out and os.path.isdir(args.out):
        raise UsageError(f"--out {args.out}: is a directory; name the file to write")
    if not args.budget_s > 0:
        raise UsageError(f"--budget-s: {args.budget_s:g} is not allowed: must be > 0 (s)")
    log = (lambda s: print(s, file=sys.stderr, flush=True))
    log(stage_line(cfg, src, args.stage))
    budget = dict(n_screen=64, maxiter=15, n_score=3) if args.quick else {}
    try:
        best, report = tuning_search.tune(cfg, log=log, workers=args.workers, fixed_filters=args.fixed_filters,
                                   budget_s=args.budget_s, **budget)
    except TuneFailed as exc:
        raise UsageError(f"tune: {exc}") from None
    report["config"] = path
    report["stage_from"] = args.stage
    if args.out:
        values = dict(report["values"])
        if law is None:
            values["controller.law"] = best.controller.law
        else:       # a second law tuned on the config's: its gains, not its law or its feedforward
            values = {k: v for k, v in values.items() if not k.startswith("controller.feedforward.")}
        full = C.to_dict(best)
        if args.stage and not args.keep_stage:
            values.update(C.flatten({"stage": full["stage"], "identified": full["identified"]}))
        text = tuned_text(src, args.out, values)
        text = _with_tuned_on(text, full["stage"])
        head = (f"# tuned by `piezo-rt tune {' '.join(sys.argv[2:])}` on {_time.strftime('%Y-%m-%d %H:%M')}: "
                f"law {best.controller.law}, gain margin {report['gain_margin_db']:.1f} dB, phase margin "
                f"{report['phase_margin_deg']:.1f} deg, crossover {report['crossover_hz'] or 0:.0f} Hz, closed-loop "
                f"bandwidth {report['closed_loop_bandwidth_hz'] or 0:.0f} Hz ({report['structure']});\n"
                f"# worst objective e_rms over the family {report['family_worst_e_rms_nm']:.2f} nm; "
                f"no trip or limit cycle on the family's steps and full-stroke triangle; {report['wall_s']:g} s on "
                f"{report['workers']} cores{' (stopped by --budget-s)' if report['stopped_by_budget'] else ''}"
                "\n")
        tmp = f"{args.out}.tmp-{os.getpid()}"
        try:
            with open(tmp, "x", encoding="utf-8") as f:
                f.write(head + text)
            C.load(tmp)                       # what is written is a valid config, or nothing is
            os.replace(tmp, args.out)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        report["out"] = args.out
    if args.json:
        print_json(report)
    else:
        for fb in report["fallbacks"]:
            print(f"  fell back from {fb['structure']}: {fb['failed']}")
        print(f"{report['structure']}: gain margin {report['gain_margin_db']:.1f} dB, phase margin "
              f"{report['phase_margin_deg']:.1f} deg, crossover {report['crossover_hz'] or 0:.0f} Hz, closed-loop "
              f"bandwidth {report['closed_loop_bandwidth_hz'] or 0:.0f} Hz; worst objective e_rms over the family "
              f"{report['family_worst_e_rms_nm']:.2f} nm; {report['wall_s']:g} s"
              + (" (stopped by --budget-s)" if report["stopped_by_budget"] else ""))
        print(f"  search: {report['convergence']}; {report['cpu_s']:g} CPU s on {report['tuner_workers']} workers "
              f"(idle estimate {report['idle_estimate_s']:g} s); "
              + ", ".join(f"{e['structure']}: {e['complete']} candidates on the whole family, {e['partial']} stopped "
                          f"early, {e['diverged']} diverged, {e['member_runs']} objective runs, "
                          f"{e['verifications']} verifications"
                          for e in report["evaluations"]))
        for row in report["family"]:
            print(f"  {row['member']:>20}: e_rms {row['e_rms_nm']:8.2f} nm, limit cycle "
                  f"{'yes' if row['limit_cycle'] else 'no'}, trip {row['trip'] or 'none'}")
        for k, v in report["values"].items():
            print(f"  {k}: {v}")
        if args.out:
            print(f"wrote {args.out}")
    return EXIT_OK


def _print_identify(res):
    ex = res["excitation"]
    print(f"identified on the {res['backend']} backend: {ex['lines']} lines {ex['f_min_hz']:g}-{ex['f_max_hz']:g} Hz, "
          f"{ex['amplitude_v_rms']:g} V rms around {ex['operating_point_v']:g} V, {ex['duration_s']:.2f} s; trip: none")
    from ..tools import identify_yaml as iy
    lags = [f"{b:.0f} Hz" for b in (res["amplifier_bandwidth_hz"], res["sensor_bandwidth_hz"]) if b is not None]
    print(f"  {iy.modes_text(res)}; lags {', '.join(lags) or 'none'} (interchangeable), extra delay "
          f"{res['extra_delay_samples']} samples (structure chosen on held-out lines)")
    print(f"  static gain {res['dc_gain_nm_per_v']:.6g} nm/V, small-signal {res['small_signal_gain_nm_per_v']:.6g} "
          f"nm/V; fit {res['fit_error_db']:.3f} dB, {res['phase_error_deg']:.2f} deg rms over {res['lines_used']} "
          f"lines (coherence >= 0.9, min {res['coherence_min']:.3f})")
    r = res["hysteresis_residual_rms_nm"]
    print(f"  hysteresis {res['hysteresis_model']} (residual {r['prandtl_ishlinskii']:.3g} nm PI, "
          f"{r['bouc_wen']:.3g} nm Bouc-Wen), minor loop {res['hysteresis_percent']:.2f} % (model "
          f"{res['hysteresis_percent_model']:.2f} %); creep γ {res['creep_gamma']:.4g}; noise "
          f"{res['noise_nm_rms']:.3g} nm rms")
    print(f"wrote {res['out']}")
    for p in res.get("plots", []):
        print(f"wrote {p}")


def cmd_identify(args):
    from ..tools import identify as I
    from ..tools import identify_yaml as iy
    cfg = load_config(args.config)
    if args.plot:
        require_matplotlib()
    out = Path(args.out)
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: no such directory {out.parent}")
    res = I.identify(cfg, log=lambda s: print(s, file=sys.stderr, flush=True))
    out.write_text(iy.model_yaml(res, args.config))
    res["out"] = str(out)
    if args.plot:
        from ..tools import plots
        res["plots"] = plots.plot_identification(res, Path(args.plot))
    if args.json:
        print_json(res)
    else:
        _print_identify(res)
    return EXIT_OK


def cmd_verify(args):
    from ..errors import GoalNotMet
    from ..tools import verify as V
    cfg = load_config(args.config)
    res = V.verify(cfg, log=lambda s: print(s, file=sys.stderr, flush=True))
    if args.json:
        print_json(res)
    else:
        def fmt(x, unit):
            return "none" if x is None or not np.isfinite(x) else f"{x:.1f} {unit}"
        print(f"verified on the {res['backend']} backend, closed loop, {res['excitation']['lines_used']} lines "
              f"{res['excitation']['f_min_hz']:g}-{res['excitation']['f_max_hz']:g} Hz around "
              f"{res['excitation']['offset_nm']:g} nm; trip: none")
        print(f"  gain margin   {fmt(res['gain_margin_db'], 'dB'):>9} measured, "
              f"{fmt(res['predicted_gain_margin_db'], 'dB'):>9} on the model (bar {res['gain_margin_bar_db']:g} dB)")
        print(f"  phase margin  {fmt(res['phase_margin_deg'], 'deg'):>9} measured, "
              f"{fmt(res['predicted_phase_margin_deg'], 'deg'):>9} on the model (bar {res['phase_margin_bar_deg']:g} deg)")
        print(f"  peak sensitivity {fmt(res['peak_sensitivity_db'], 'dB')}; crossover "
              f"{fmt(res['crossover_hz'], 'Hz')}, phase crossover {fmt(res['phase_crossover_hz'], 'Hz')}")
        print("passed" if res["passed"] else "FAILED: the measured margins are below the bars")
    if not res["passed"]:
        raise GoalNotMet(f"verify: measured gain margin {res['gain_margin_db']:.1f} dB, phase margin "
                         f"{res['phase_margin_deg']:.1f} deg; the bars are {res['gain_margin_bar_db']:g} dB and "
                         f"{res['phase_margin_bar_deg']:g} deg (the output ramped to 0 V; nothing latched)")
    return EXIT_OK


def cmd_bench(args):
    from ..tools import bench
    res = bench.run(quick=args.quick, soak_s=args.soak, tune=args.tune)
    if args.json:
        print_json(res)
    else:
        bench.print_table(res)
    return EXIT_OK


def cmd_report(args):
    """``piezo-rt report [--quick] [--out docs/results.md]``: run the experiments and benchmarks, write the page."""
    from ..tools import report
    if args.out and os.path.isdir(args.out):
        raise UsageError(f"--out {args.out}: is a directory; name the file to write")
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise UsageError(f"--out {args.out}: no such directory {Path(args.out).parent}")
    res = report.collect(args.config, quick=args.quick, soak_s=args.soak,
                         log=lambda s: print(s, file=sys.stderr, flush=True))
    if args.json:
        Path(args.json).write_text(json.dumps(clean(res), indent=1, default=json_default), encoding="utf-8")
    text = report.render(res)
    if not args.out:
        sys.stdout.write(text)
        return EXIT_OK
    tmp = f"{args.out}.tmp-{os.getpid()}"
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, args.out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    print(f"wrote {args.out}")
    return EXIT_OK


# ------------------------------------------------------------------ configs
def _preset_title(path):
    """The first comment line of a preset, without its ``# piezo_rt —`` prefix."""
    with open(path, encoding="utf-8") as fh:
        first = fh.readline()
    return first.lstrip("#").strip().removeprefix("piezo_rt —").strip().rstrip(".")


def cmd_configs(args):
    """List the packaged presets, or copy one (``--out PATH``; refuses to overwrite without ``--force``)."""
    from .. import config as C
    if not args.name:
        if args.out or args.force:
            raise UsageError("--out and --force need a preset NAME: piezo-rt configs NAME --out PATH")
        print(f"presets (installed in {C.default_config().parent}):")
        for name in C.presets():
            default = "  [default]" if name == C.DEFAULT_PRESET else ""
            print(f"  {name.removesuffix('.yaml'):<14} {_preset_title(C.preset_path(name))}{default}")
        print("copy one to edit: piezo-rt configs NAME --out PATH")
        return EXIT_OK
    src = C.preset_path(args.name)
    data = src.read_bytes()
    if args.out == "-":
        sys.stdout.write(data.decode("utf-8"))
        return EXIT_OK
    out = Path(args.out) if args.out else Path(src.name)
    if out.is_dir():
        out = out / src.name
    try:
        with open(out, "wb" if args.force else "xb") as fh:
            fh.write(data)
    except FileExistsError:
        raise UsageError(f"{out}: exists; not overwritten (--force to overwrite)") from None
    except OSError as exc:
        raise UsageError(f"{out}: cannot write: {exc.strerror}") from None
    print(f"wrote {out} (preset {src.name}); check it with: piezo-rt check {out}")
    return EXIT_OK
