"""The rig procedure on a stage that is not in the repository: ``piezo-rt identify`` -> ``piezo-rt tune --stage
MODEL.yaml`` -> ``piezo-rt verify`` -> ``piezo-rt run`` per reference.

Two kinds of unseen stage:

* ``plant="key=value,..."``: the fake NI-DAQmx driver's own plant (``FAKE_DAQMX_PLANT``,
  piezo_rt/fakedaq/fake_plant.c: a class of its own), through the NI-DAQmx backend; the config's ``stage:``
  stays the preset's, a prior the procedure must not rely on, and no config holds the truth.
* ``plant={"stage.KEY": value, ...}``: the simulator's class with other values, on the sim backend (there the
  config's ``stage:`` is the plant: identify reads it, so ``tune --keep-stage`` keeps it for the runs).

Used by tests/test_rig_procedure.py, and by hand::

    python tests/rig_procedure.py WORKDIR 'resonance_hz=1100,zeta=0.03,asym=0.4' [--quick] [--table1]
    python tests/rig_procedure.py WORKDIR stage.mechanics.resonance_hz=420 stage.piezo.hysteresis.model=bouc_wen

(needs gcc for the fake driver). ``--table1`` tracks eq. (25) at 312.5 nm, 5 um and 40 um at 1, 10, 50, 100 Hz.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
_EXE = Path(sys.executable).with_name("piezo-rt")
PIEZO_RT = [str(_EXE)] if _EXE.exists() else [sys.executable, "-m", "piezo_rt.cli"]
TABLE1 = [(a, f) for a in (312.5, 5000.0, 40000.0) for f in (1.0, 10.0, 50.0, 100.0)]
PAPER_E_PERCENT = {1.0: 2.35, 10.0: 4.11, 50.0: 9.09, 100.0: 14.85}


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


def cli(env, *args, ok=(0,)):
    """``piezo-rt ARGS --json`` -> ``(exit code, parsed JSON)``; raises with the stderr on a code not in ``ok``."""
    p = subprocess.run(PIEZO_RT + [str(a) for a in args], capture_output=True, text=True, env=env, cwd=str(REPO),
                       timeout=1800)
    if p.returncode not in ok:
        raise RuntimeError(f"piezo-rt {' '.join(map(str, args))}: exit {p.returncode}\n{p.stderr[-4000:]}")
    return p.returncode, json.loads(p.stdout)


def procedure(workdir, plant, env, quick=False, references=(), run_s=3.0):
    """Identify, tune, verify and track an unseen stage (see the module docstring for ``plant``).

    Returns ``{"identify": JSON, "tune": JSON, "verify": JSON (with "exit"), "runs": [(amplitude_nm, f_hz,
    run summary), ...]}``.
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
                  *(["--quick"] if quick else []))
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
          f"crossover {_fmt(tune.get('crossover_hz'), '.0f')} Hz, {_fmt(tune.get('wall_s'), 'g')} s")
    print(f"verify (exit {ver['exit']}): GM {_fmt(ver.get('gain_margin_db'), '.1f')} dB, PM "
          f"{_fmt(ver.get('phase_margin_deg'), '.1f')} deg measured; predicted "
          f"{_fmt(ver.get('predicted_gain_margin_db'), '.1f')} dB / {_fmt(ver.get('predicted_phase_margin_deg'), '.1f')}")
    print(" A (nm)  f (Hz)   e_rms nm   e_%  paper  slew %  u_hf mV  LC    trip")
    for a, f, s in res["runs"]:
        print(f"{a:7g} {f:7g} {s['e_rms_nm']:10.2f} {s['e_percent'] or float('nan'):5.2f} {PAPER_E_PERCENT[f]:6.2f} "
              f"{100 * (s['slew_limited_fraction'] or 0):7.2f} {1e3 * (s['u_hf_rms_v'] or 0):8.2f}  "
              f"{'yes' if s['limit_cycle'] else 'no':4}  {s['trip'] or 'none'}")


def _main(argv):
    from piezo_rt.fakedaq.build import build, fake_env
    quick, table1 = "--quick" in argv, "--table1" in argv
    args = [a for a in argv if not a.startswith("--")]
    workdir = Path(args[0])
    if len(args) == 2 and "," in args[1] or (len(args) == 2 and not args[1].startswith("stage.")):
        plant = args[1]
    else:
        plant = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args[1:])}
    env = fake_env(build(workdir / "fake"), base=dict(os.environ))
    res = procedure(workdir, plant, env, quick, TABLE1 if table1 else [(312.5, 10.0)])
    print_report(plant, res)


if __name__ == "__main__":
    _main(sys.argv[1:])
