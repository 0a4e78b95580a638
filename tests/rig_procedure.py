"""The rig procedure on a simulated stage that is not in the repository, through the NI-DAQmx backend on the fake
driver: ``piezo-rt identify`` -> ``piezo-rt tune --stage MODEL.yaml --keep-stage`` -> ``piezo-rt run`` per
reference. Used by tests/test_rig_procedure.py, and to make the README's figures on unseen stages:

    python tests/rig_procedure.py WORKDIR 'stage.mechanics.resonance_hz=1300' 'stage.piezo.nm_per_v=1500' ...
        [--quick] [--table1]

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
    """``piezo-rt ARGS --json`` -> the parsed JSON; raises with the stderr on an exit code not in ``ok``."""
    p = subprocess.run(PIEZO_RT + [str(a) for a in args], capture_output=True, text=True, env=env, cwd=str(REPO),
                       timeout=1800)
    if p.returncode not in ok:
        raise RuntimeError(f"piezo-rt {' '.join(map(str, args))}: exit {p.returncode}\n{p.stderr[-4000:]}")
    return json.loads(p.stdout)


def procedure(workdir, stage, env, quick=False, references=()):
    """Identify, tune and track on the stage of configs/sim.yaml with ``stage`` (dotted ``stage.*`` keys) changed.

    Returns ``(identify JSON, tune JSON, [(amplitude_nm, f_hz, run summary), ...])``.
    """
    w = Path(workdir)
    w.mkdir(parents=True, exist_ok=True)
    cfg = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    set_dotted(cfg, {"daq.backend": "daqmx", "daq.clock": "virtual", "daq.wait_mode": "wait_for_interrupt",
                     "daemon.lock_dir": str(w / "lock"), "daemon.telemetry_dir": str(w / "tel"),
                     "daemon.socket_path": str(w / "s.sock"), **stage})
    rig = w / "rig.yaml"
    rig.write_text(yaml.safe_dump(cfg, sort_keys=False))
    ident = cli(env, "identify", rig, "--out", w / "model.yaml", "--json")
    tune = cli(env, "tune", rig, "--stage", w / "model.yaml", "--keep-stage", "--out", w / "tuned.yaml", "--json",
               *(["--quick"] if quick else []))
    tuned = yaml.safe_load((w / "tuned.yaml").read_text())
    runs = []
    for amplitude_nm, f_hz in references:
        set_dotted(tuned, {"reference.kind": "sine", "reference.offset_nm": amplitude_nm,
                           "reference.amplitude_nm": amplitude_nm, "reference.freqs_hz": [f_hz]})
        track = w / "track.yaml"
        track.write_text(yaml.safe_dump(tuned, sort_keys=False))
        runs.append((amplitude_nm, f_hz, cli(env, "run", track, "--duration", 3, "--json", ok=(0, 4))))  # 4: a trip
    return ident, tune, runs


def _main(argv):
    from piezo_rt.fakedaq.build import build, fake_env
    quick, table1 = "--quick" in argv, "--table1" in argv
    args = [a for a in argv if not a.startswith("--")]
    workdir, stage = Path(args[0]), {}
    for kv in args[1:]:
        k, v = kv.split("=", 1)
        stage[k] = yaml.safe_load(v)
    env = fake_env(build(workdir / "fake"), base=dict(os.environ))
    ident, tune, runs = procedure(workdir, stage, env, quick, TABLE1 if table1 else [(312.5, 10.0)])
    print(f"stage: {stage}")
    print(f"identify: resonance {ident['resonance_hz']:.1f} Hz, damping {ident['damping_ratio']:.4f}, static gain "
          f"{ident['dc_gain_nm_per_v']:.0f} nm/V, fit {ident['fit_error_db']:.2f} dB, coherence >= "
          f"{ident['coherence_min']:.3f}, trip {ident['trip']}")
    print(f"tune: GM {tune['gain_margin_db']:.1f} dB, PM {tune['phase_margin_deg']:.1f} deg, crossover "
          f"{tune['crossover_hz'] or 0:.0f} Hz, family worst {tune['family_worst_e_rms_nm']:.1f} nm, "
          f"{tune['wall_s']:g} s")
    print(" A (nm)  f (Hz)   e_rms nm   e_%  paper  slew %  u_hf mV  LC    trip")
    for a, f, s in runs:
        print(f"{a:7g} {f:7g} {s['e_rms_nm']:10.2f} {s['e_percent'] or float('nan'):5.2f} {PAPER_E_PERCENT[f]:6.2f} "
              f"{100 * (s['slew_limited_fraction'] or 0):7.2f} {1e3 * (s['u_hf_rms_v'] or 0):8.2f}  "
              f"{'yes' if s['limit_cycle'] else 'no':4}  {s['trip'] or 'none'}")


if __name__ == "__main__":
    _main(sys.argv[1:])
