"""The rig procedure on a stage that is not in the repository: ``piezo-rt identify`` -> ``piezo-rt tune --stage
MODEL.yaml`` -> ``piezo-rt verify`` -> ``piezo-rt run`` per reference.

Two kinds of unseen stage:

* ``plant="key=value,..."``: the fake NI-DAQmx driver's own plant (``FAKE_DAQMX_PLANT``,
  piezo_rt/fakedaq/fake_plant.c: a class of its own), through the NI-DAQmx backend; the config's ``stage:``
  stays the preset's, a prior the procedure must not rely on, and no config holds the truth.
* ``plant={"stage.KEY": value, ...}``: the simulator's class with other values, on the sim backend (there the
  config's ``stage:`` is the plant: identify reads it, so ``tune --keep-stage`` keeps it for the runs).

Each stage's figures (identify, tune with its cost and how it ended, verify, each Table 1 row) go to a JSON
file (:func:`write_report`: ``<workdir>/report.json``, and ``$PIEZO_RT_RIG_REPORT/<stage>.json`` when that
variable names a directory), so that a run under xdist, which prints nothing, still yields the table.
Used by tests/test_rig_procedure.py, and by hand::

    python tests/rig_procedure.py WORKDIR 'resonance_hz=1100,zeta=0.03,asym=0.4' [--quick] [--table1]
    python tests/rig_procedure.py WORKDIR stage.mechanics.resonance_hz=420 stage.piezo.hysteresis.model=bouc_wen
    python tests/rig_procedure.py --all WORKDIR [--tune-only] [--only NAME,...] [--budget-s S]   # every stage, one by one
    python tests/rig_procedure.py --table DIR        # the markdown tables of DIR/*.json

(needs gcc for the fake driver). ``--table1`` tracks eq. (25) at 312.5 nm, 5 um and 40 um at 1, 10, 50, 100 Hz;
``--all`` tracks :data:`TABLE1_SMALL` (the tests' references) and writes ``WORKDIR/<stage>.json``;
``--tune-only`` stops after the tune (its cost and convergence are the figures of issue 14 item 2).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
_EXE = Path(sys.executable).with_name("piezo-rt")
PIEZO_RT = [str(_EXE)] if _EXE.exists() else [sys.executable, "-m", "piezo_rt.cli"]
TABLE1 = [(a, f) for a in (312.5, 5000.0, 40000.0) for f in (1.0, 10.0, 50.0, 100.0)]
TABLE1_SMALL = [(a, f) for a in (312.5, 5000.0) for f in (1.0, 10.0, 50.0, 100.0)]
PAPER_E_PERCENT = {1.0: 2.35, 10.0: 4.11, 50.0: 9.09, 100.0: 14.85}
REPORT_ENV = "PIEZO_RT_RIG_REPORT"     #: a directory: each stage's figures also go to DIR/<stage>.json

#: a plain first-order 2 kHz stage: no resonance at all
FIRST_ORDER = "resonance_hz=0,lag_hz=2000,hyst=0.12,creep_gain=0.01,creep_tau_s=0.3,seed=11"

#: corners of issue 14's space: asymmetry +-60 %, droop to 5 % at 10 V, a second mode at 1.5-4x with 3-5 %,
#: 0-2 samples of extra delay, a cubic sensor to 0.3 % of full scale, creep of one 0.2-0.5 s lag,
#: resonance 500-1500 Hz, damping 0.015-0.1, gain x0.8-x1.3
CORNERS = {
    "soft-light-slow": "resonance_hz=500,zeta=0.015,gain_nm_per_v=8000,asym=0.6,droop=0.05,mode2_ratio=4,"
                       "mode2_gain=0.05,delay_samples=2,sensor_cubic=0.003,creep_gain=0.02,creep_tau_s=0.5,seed=21",
    "stiff-damped-fast": "resonance_hz=1500,zeta=0.1,gain_nm_per_v=13000,asym=-0.6,droop=0.0,mode2_ratio=1.5,"
                         "mode2_gain=0.03,delay_samples=0,sensor_cubic=0.0,creep_gain=0.01,creep_tau_s=0.2,seed=22",
    "soft-damped-delayed": "resonance_hz=500,zeta=0.1,gain_nm_per_v=13000,asym=-0.6,droop=0.05,mode2_ratio=1.5,"
                           "mode2_gain=0.05,delay_samples=2,sensor_cubic=0.003,creep_gain=0.02,creep_tau_s=0.2,"
                           "seed=23",
    "stiff-light": "resonance_hz=1500,zeta=0.015,gain_nm_per_v=8000,asym=0.6,droop=0.05,mode2_ratio=4,"
                   "mode2_gain=0.03,delay_samples=1,sensor_cubic=0.003,creep_gain=0.02,creep_tau_s=0.5,seed=24",
}

#: the soft Bouc-Wen stage of issue 14, in the simulator's class (sim backend: stage: is the plant)
BOUC_WEN = {"stage.mechanics.resonance_hz": 420.0, "stage.mechanics.damping_ratio": 0.03,
            "stage.piezo.nm_per_v": 700.0, "stage.amplifier.bandwidth_hz": 2000.0,
            "stage.sensor.bandwidth_hz": 3000.0, "stage.piezo.hysteresis.model": "bouc_wen"}

#: issue 14's acceptance stages, and the preset's stage with its 1100 Hz x1.3 neighbour (the sim backend)
STAGES = {"first-order": FIRST_ORDER, **CORNERS, "bouc-wen": BOUC_WEN, "preset": {},
          "1100hz-x1.3": {"stage.mechanics.resonance_hz": 1100.0, "stage.piezo.nm_per_v": 1300.0}}


def set_dotted(cfg, dotted):
    """``cfg`` (a nested dict) with the dotted keys of ``dotted`` set; every key must exist."""
    for key, value in dotted.items():
        node = cfg
        *parents, leaf = key.split(".")
        for p in parents:
            node = node[p]
        if leaf not in node:
            raise KeyError(key)
        node[leaf] = value
    return cfg


def cli(env, *args, ok=(0,), log=None):
    """``piezo-rt ARGS --json`` -> ``(exit code, parsed JSON)``; raises with the stderr on a code not in ``ok``;
    ``log``: a file for the stderr (the tuner's progress)."""
    cmd = PIEZO_RT + [str(a) for a in args]
    if log is None:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(REPO), timeout=3600)
        err = p.stderr
    else:           # as it goes: the progress of a long tune can be followed
        with open(log, "w") as f:
            p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=f, text=True, env=env, cwd=str(REPO), timeout=3600)
        err = Path(log).read_text()
    if p.returncode not in ok:
        raise RuntimeError(f"piezo-rt {' '.join(map(str, args))}: exit {p.returncode}\n{err[-4000:]}")
    return p.returncode, json.loads(p.stdout)


def procedure(workdir, plant, env, quick=False, references=(), run_s=3.0, budget_s=None, tune_only=False):
    """Identify, tune, verify and track an unseen stage (see the module docstring for ``plant``).

    ``budget_s``: the tune's ``--budget-s`` (default the tuner's); ``tune_only``: stop after the tune.
    Returns ``{"identify": JSON, "tune": JSON, "verify": JSON (with "exit"), "runs": [(amplitude_nm, f_hz,
    run summary), ...]}`` (``verify`` None and ``runs`` empty with ``tune_only``).
    """
    w = Path(workdir)
    w.mkdir(parents=True, exist_ok=True)
    cfg = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    over = {"daemon.lock_dir": str(w / "lock"), "daemon.telemetry_dir": str(w / "tel"),
            "daemon.socket_path": str(w / "s.sock")}
    env = dict(env)
    if isinstance(plant, str):
        over.update({"daq.backend": "daqmx", "daq.clock": "virtual", "daq.wait_mode": "wait_for_interrupt"})
        env["FAKE_DAQMX_PLANT"] = plant
        keep = []
    else:
        over.update({"daq.clock": "virtual", **plant})
        keep = ["--keep-stage"]
    set_dotted(cfg, over)
    rig = w / "rig.yaml"
    rig.write_text(yaml.safe_dump(cfg, sort_keys=False))
    _, ident = cli(env, "identify", rig, "--out", w / "model.yaml", "--json")
    _, tune = cli(env, "tune", rig, "--stage", w / "model.yaml", *keep, "--out", w / "tuned.yaml", "--json",
                  *(["--quick"] if quick else []), *(["--budget-s", budget_s] if budget_s else []),
                  log=w / "tune.log")
    if tune_only:
        return {"identify": ident, "tune": tune, "verify": None, "runs": []}
    code, ver = cli(env, "verify", w / "tuned.yaml", "--json", ok=(0, 6))
    ver["exit"] = code
    tuned = yaml.safe_load((w / "tuned.yaml").read_text())
    runs = []
    for amplitude_nm, f_hz in references:
        set_dotted(tuned, {"reference.kind": "sine", "reference.offset_nm": amplitude_nm,
                           "reference.amplitude_nm": amplitude_nm, "reference.freqs_hz": [f_hz]})
        track = w / "track.yaml"
        track.write_text(yaml.safe_dump(tuned, sort_keys=False))
        runs.append((amplitude_nm, f_hz, cli(env, "run", track, "--duration", run_s, "--json", ok=(0, 4))[1]))
    return {"identify": ident, "tune": tune, "verify": ver, "runs": runs}


# ------------------------------------------------------------------ the figures
_TUNE_KEYS = ("structure", "law", "gain_margin_db", "phase_margin_deg", "crossover_hz", "closed_loop_bandwidth_hz",
              "peak_sensitivity_db", "family_worst_e_rms_nm", "wall_s", "cpu_s", "parent_cpu_s", "idle_estimate_s",
              "tuner_workers", "load_average", "converged", "ended_by", "stopped_by", "convergence", "budget_s",
              "nonlinear_evaluations")
_VERIFY_KEYS = ("exit", "passed", "gain_margin_db", "phase_margin_deg", "peak_sensitivity_db",
                "predicted_gain_margin_db", "predicted_phase_margin_deg")


def figures(name, plant, res):
    """One stage's figures (a JSON-able dict): identify, tune (margins, bandwidth, cost, how it ended),
    verify (measured beside predicted) and each Table 1 row beside the paper."""
    ident, tune, ver = res["identify"], res["tune"], res["verify"]
    ev = tune.get("evaluations") or []
    counts = {k: sum(e.get(k, 0) for e in ev) for k in ("complete", "partial", "diverged", "refused", "member_runs",
                                                        "cached", "verifications")}
    rows = [{"amplitude_nm": a, "f_hz": f, "e_rms_nm": s.get("e_rms_nm"), "e_percent": s.get("e_percent"),
             "paper_e_percent": PAPER_E_PERCENT[f], "slew_limited_percent":
             None if s.get("slew_limited_fraction") is None else 100 * s["slew_limited_fraction"],
             "u_hf_rms_mv": None if s.get("u_hf_rms_v") is None else 1e3 * s["u_hf_rms_v"],
             "limit_cycle": s.get("limit_cycle"), "trip": s.get("trip"), "final_output_v": s.get("final_output_v")}
            for a, f, s in res["runs"]]
    return {"stage": name, "plant": plant, "time_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            "load_average": list(os.getloadavg()), "cpu_count": os.cpu_count(),
            "identify": {k: ident.get(k) for k in ("resonance_hz", "damping_ratio", "dc_gain_nm_per_v",
                                                   "fit_error_db", "structure", "trip")},
            "tune": {**{k: tune.get(k) for k in _TUNE_KEYS},
                     "evaluations": counts,
                     "nelder_mead": [{k: e.get(k) for k in ("ended_by", "iterations", "calls", "best_nm")}
                                     for s in ev for e in s.get("nelder_mead", [])],
                     "fallbacks": tune.get("fallbacks"), "work": tune.get("work")},
            "verify": None if ver is None else {k: ver.get(k) for k in _VERIFY_KEYS},
            "table1": rows}


def write_report(name, plant, res, workdir):
    """The stage's :func:`figures` to ``workdir/report.json`` and, when ``$PIEZO_RT_RIG_REPORT`` names a
    directory, to ``DIR/<name>.json``; returns them."""
    fig = figures(name, plant, res)
    text = json.dumps(fig, indent=1, default=str)
    Path(workdir, "report.json").write_text(text)
    out = os.environ.get(REPORT_ENV)
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        Path(out, f"{name}.json").write_text(text)
    return fig


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def print_report(plant, res):
    """The procedure's figures, as the README's tables show them."""
    ident, tune, ver = res["identify"], res["tune"], res["verify"]
    print(f"plant: {plant}")
    print(f"identify: resonance {_fmt(ident.get('resonance_hz'), '.1f')} Hz, damping "
          f"{_fmt(ident.get('damping_ratio'), '.4f')}, static gain {_fmt(ident.get('dc_gain_nm_per_v'), '.0f')} nm/V, "
          f"fit {_fmt(ident.get('fit_error_db'), '.2f')} dB, trip {ident.get('trip')}")
    print(f"tune: GM {_fmt(tune.get('gain_margin_db'), '.1f')} dB, PM {_fmt(tune.get('phase_margin_deg'), '.1f')} deg, "
          f"crossover {_fmt(tune.get('crossover_hz'), '.0f')} Hz, closed-loop bandwidth "
          f"{_fmt(tune.get('closed_loop_bandwidth_hz'), '.0f')} Hz; {_fmt(tune.get('wall_s'), 'g')} s wall, "
          f"{_fmt(tune.get('cpu_s'), 'g')} CPU s, idle estimate {_fmt(tune.get('idle_estimate_s'), 'g')} s; "
          f"converged {tune.get('converged')}, ended by {tune.get('ended_by')}, stopped by {tune.get('stopped_by')}")
    if ver is not None:
        print(f"verify (exit {ver['exit']}): GM {_fmt(ver.get('gain_margin_db'), '.1f')} dB, PM "
              f"{_fmt(ver.get('phase_margin_deg'), '.1f')} deg, peak S {_fmt(ver.get('peak_sensitivity_db'), '.1f')} "
              f"dB measured; predicted {_fmt(ver.get('predicted_gain_margin_db'), '.1f')} dB / "
              f"{_fmt(ver.get('predicted_phase_margin_deg'), '.1f')}")
    if res["runs"]:
        print(" A (nm)  f (Hz)   e_rms nm   e_%  paper  slew %  u_hf mV  LC    trip")
    for a, f, s in res["runs"]:
        print(f"{a:7g} {f:7g} {s['e_rms_nm']:10.2f} {s['e_percent'] or float('nan'):5.2f} {PAPER_E_PERCENT[f]:6.2f} "
              f"{100 * (s['slew_limited_fraction'] or 0):7.2f} {1e3 * (s['u_hf_rms_v'] or 0):8.2f}  "
              f"{'yes' if s['limit_cycle'] else 'no':4}  {s['trip'] or 'none'}")


def _c(x, spec):
    return "–" if x is None else format(x, spec)


def table(directory):
    """The markdown tables of every ``DIR/*.json`` (:func:`write_report`): the tune and verify per stage,
    then each stage's Table 1 rows."""
    figs = [json.loads(p.read_text()) for p in sorted(Path(directory).glob("*.json"))]
    out = ["| stage | identified | structure | GM / PM (model) | crossover | closed-loop bandwidth | worst objective "
           "e_rms | evaluations (whole family / stopped early / diverged; objective runs; verifications) | ended by "
           "| converged | stopped by | CPU s (parent) | idle estimate | wall (load) | verify: GM / PM / peak S "
           "measured (predicted GM / PM), exit |",
           "|" + "---|" * 15]
    for g in figs:
        i, t, v, e = g["identify"], g["tune"], g["verify"], g["tune"]["evaluations"]
        ident = (f"{_c(i.get('resonance_hz'), '.0f')} Hz, ζ {_c(i.get('damping_ratio'), '.3f')}, "
                 f"{_c(i.get('dc_gain_nm_per_v'), '.0f')} nm/V")
        ver = "–" if v is None else (f"{_c(v.get('gain_margin_db'), '.1f')} dB / {_c(v.get('phase_margin_deg'), '.0f')}° / "
                                     f"{_c(v.get('peak_sensitivity_db'), '.1f')} dB ({_c(v.get('predicted_gain_margin_db'), '.1f')}"
                                     f" / {_c(v.get('predicted_phase_margin_deg'), '.0f')}°), {v.get('exit')}")
        load = t.get("load_average") or g.get("load_average") or [None]
        out.append(f"| {g['stage']} | {ident} | {t.get('structure')} | {_c(t.get('gain_margin_db'), '.1f')} dB / "
                   f"{_c(t.get('phase_margin_deg'), '.1f')}° | {_c(t.get('crossover_hz'), '.0f')} Hz | "
                   f"{_c(t.get('closed_loop_bandwidth_hz'), '.0f')} Hz | {_c(t.get('family_worst_e_rms_nm'), '.1f')} nm | "
                   f"{e['complete']} / {e['partial']} / {e['diverged']}; {e['member_runs']}; {e['verifications']} | "
                   f"{', '.join(t.get('ended_by') or []) or '–'} | {t.get('converged')} | {t.get('stopped_by') or '–'} | "
                   f"{_c(t.get('cpu_s'), '.0f')} ({_c(t.get('parent_cpu_s'), '.0f')}) | "
                   f"{_c(t.get('idle_estimate_s'), '.0f')} s | {_c(t.get('wall_s'), '.0f')} s "
                   f"({_c(load[0], '.1f')}) | {ver} |")
    if any(g["table1"] for g in figs):
        out += ["", "| stage | A (nm) | f (Hz) | e_rms (nm) | e_% | paper e_% | slew-limited % | u_hf (mV rms) "
                "| limit cycle | trip |", "|" + "---|" * 10]
        for g in figs:
            for r in g["table1"]:
                out.append(f"| {g['stage']} | {r['amplitude_nm']:g} | {r['f_hz']:g} | {_c(r['e_rms_nm'], '.2f')} | "
                           f"{_c(r['e_percent'], '.2f')} | {r['paper_e_percent']:g} | "
                           f"{_c(r['slew_limited_percent'], '.2f')} | {_c(r['u_hf_rms_mv'], '.2f')} | "
                           f"{'yes' if r['limit_cycle'] else 'no' if r['limit_cycle'] is False else '–'} | "
                           f"{r['trip'] or 'none'} |")
    return "\n".join(out)


def _main(argv):
    from piezo_rt.fakedaq.build import build, fake_env
    quick, table1, tune_only = "--quick" in argv, "--table1" in argv, "--tune-only" in argv
    opts = {}
    for opt in ("--only", "--budget-s"):
        if opt in argv:
            k = argv.index(opt)
            opts[opt], argv = argv[k + 1], argv[:k] + argv[k + 2:]
    only = opts["--only"].split(",") if "--only" in opts else None
    budget_s = float(opts["--budget-s"]) if "--budget-s" in opts else None
    args = [a for a in argv if not a.startswith("--")]
    if "--table" in argv:
        print(table(args[0]))
        return
    workdir = Path(args[0]).resolve()
    env = fake_env(build(workdir / "fake"), base=dict(os.environ))
    if "--all" in argv:      # one stage at a time; DIR/<stage>.json each, then the table
        os.environ.setdefault(REPORT_ENV, str(workdir))
        for name, plant in STAGES.items():
            if only and name not in only:
                continue
            res = procedure(workdir / name, plant, env, quick, [] if tune_only else TABLE1_SMALL, run_s=2.5,
                            budget_s=budget_s, tune_only=tune_only)
            write_report(name, plant, res, workdir / name)
            print_report(plant, res)
            sys.stdout.flush()
        print(table(os.environ[REPORT_ENV]))
        return
    if len(args) == 2 and "," in args[1] or (len(args) == 2 and not args[1].startswith("stage.")):
        plant = args[1]
    else:
        plant = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args[1:])}
    res = procedure(workdir, plant, env, quick, [] if tune_only else TABLE1 if table1 else [(312.5, 10.0)],
                    budget_s=budget_s, tune_only=tune_only)
    write_report(workdir.name, plant, res, workdir)
    print_report(plant, res)


if __name__ == "__main__":
    _main(sys.argv[1:])
