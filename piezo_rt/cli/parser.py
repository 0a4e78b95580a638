"""``piezo-rt``: the command line.

Exit codes: see :data:`piezo_rt.errors.EXIT_CODES`.
"""

from __future__ import annotations

import argparse

from ..errors import EXIT_CODES
from . import daemon as daemon_commands
from .common import guarded, setup_logging


def _tool(name):
    """The tool command ``name`` of :mod:`piezo_rt.cli.tools`, imported when it runs (the daemon never needs it)."""
    def run(args):
        from . import tools
        return getattr(tools, name)(args)
    run.__name__ = name
    return run


cmd_bench, cmd_check, cmd_configs, cmd_design, cmd_experiment, cmd_identify, cmd_report, cmd_tune, cmd_verify = (
    _tool(n) for n in ("cmd_bench", "cmd_check", "cmd_configs", "cmd_design", "cmd_experiment", "cmd_identify",
                       "cmd_report", "cmd_tune", "cmd_verify"))

EPILOG = EXIT_CODES + """
presets, installed with piezo_rt (`piezo-rt configs` lists them, `piezo-rt configs NAME --out PATH` copies one):
sim (the simulated rig with the product's controller, identified and tuned; the default config),
paper (the paper's settings, eq. 27 exactly). A preset's name will do wherever a config is expected
(`piezo-rt run sim`); a file of that name, if there is one, wins. A config may name `base: sim` (or a path
relative to it) and state only what differs; `piezo-rt check CONFIG --show` prints it merged."""
#: what every config argument accepts (piezo_rt.config.resolve)
CONFIG_HELP = "YAML config, or a preset's name (sim, paper); a file of that name wins over the preset"
DEFAULT_HELP = CONFIG_HELP + " (default: the packaged preset sim.yaml)"


# ------------------------------------------------------------------ parser
def _rig_command(sub, name, fn, needs, help, description):
    """A command that runs on the stage through a config (``needs``: the sections it reads), with ``--json``."""
    s = sub.add_parser(name, help=help, epilog=EPILOG, description=description)
    s.add_argument("config", help=f"{CONFIG_HELP} ({needs})")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=fn)
    return s


def build_parser():
    p = argparse.ArgumentParser(prog="piezo-rt", description="Real-time control of a piezo nanopositioning stage: "
                                "LTR observer + sliding-mode control (Yeh, Pan & Shen, Machines 2023) on an NI 6346, "
                                "with a simulated stage for CI.",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("design", help="observer gain, discrete matrices, observer and surface poles", epilog=EPILOG)
    s.add_argument("config", nargs="?", help=DEFAULT_HELP)
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_design)

    s = sub.add_parser("experiment", help="the paper's experiments on the simulated stage", epilog=EPILOG)
    s.add_argument("name", choices=("table1", "table2", "derivatives", "robustness"))
    s.add_argument("--config", help=DEFAULT_HELP)
    s.add_argument("--json", action="store_true")
    s.add_argument("--plot", metavar="DIR", help="write PNG figures (needs matplotlib)")
    s.add_argument("--amplitude-nm", type=float, metavar="A",
                   help="table1: eq. (25) scaled to A (offset = amplitude = A; default 312.5)")
    s.add_argument("--learning", action="store_true",
                   help="table1/table2: the error with controller.learning beside without, and the periods it took")
    s.set_defaults(fn=cmd_experiment)

    s = sub.add_parser("check", help="validate a config (exit 0 or 2)", epilog=EPILOG)
    s.add_argument("config", help=CONFIG_HELP)
    s.add_argument("--hardware", action="store_true", help="also check the NI-DAQmx driver and device (exit 3)")
    s.add_argument("--show", action="store_true", help="print the config as it runs, as YAML: its base: chain "
                   "merged, every key, defaults included")
    s.set_defaults(fn=cmd_check)

    s = sub.add_parser("tune", help="robust tuning of the config's law for its stage: (margins, a family of stages)",
                       epilog=EPILOG)
    s.add_argument("target", nargs="+", metavar="[LAW] CONFIG",
                   help="the config (its controller.law, or LAW: tracking_smc, boundary_layer, pi); a preset's name "
                   "will do (a file of that name wins)")
    s.add_argument("--stage", metavar="MODEL.yaml", help="take stage: and identified: from piezo-rt identify's output")
    s.add_argument("--out", metavar="TUNED.yaml", help="write the config with the tuned values replaced (an overlay "
                   "stays an overlay over the same base:, with the values that differ from it)")
    s.add_argument("--keep-stage", action="store_true",
                   help="with --stage: tune on the model but keep the config's own stage: in --out (a simulated rig)")
    s.add_argument("--fixed-filters", action="store_true",
                   help="keep the config's notch filters (tune a second law on the first one's)")
    s.add_argument("--workers", type=int, help="processes (default: every core)")
    s.add_argument("--quick", action="store_true", help="a small search budget (for checks, not for presets)")
    s.add_argument("--budget-s", type=float, default=600.0, metavar="S",
                   help="stop the search after S seconds with the best verified candidate (default 600)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_tune)

    s = sub.add_parser("configs", help="list the packaged presets, or copy one to edit", epilog=EPILOG)
    s.add_argument("name", nargs="?", help="preset to copy (e.g. sim)")
    s.add_argument("--out", metavar="PATH", help="where to copy it (a file or a directory; default ./NAME.yaml; "
                   "- for stdout)")
    s.add_argument("--force", action="store_true", help="overwrite PATH if it exists")
    s.set_defaults(fn=cmd_configs)

    s = _rig_command(sub, "identify", cmd_identify, "backend, safety, identify:, sensor: calibration",
                     "measure the stage in open loop and fit a stage: model (MODEL.yaml)",
                     "Open-loop identification through the hard loop on the configured backend, the safety chain "
                     "active (docs/identify.md): creep hold, multi-sine, hysteresis triangles. Writes a config "
                     "fragment with the fitted stage: and the measured identified: section.")
    s.add_argument("--out", required=True, metavar="MODEL.yaml", help="where the fitted model goes")
    s.add_argument("--plot", metavar="DIR", help="write the Bode plot and the hysteresis loops as PNG (matplotlib)")

    _rig_command(sub, "verify", cmd_verify, "controller, safety, verify:, backend",
                 "measure the loop's margins in closed loop (between tune and run)",
                 "Runs the controller as configured around verify.offset_nm on the configured backend, adds a small "
                 "multi-sine to the reference through the hard loop, and computes the loop gain L and the "
                 "sensitivity S from the telemetry (docs/verify.md): the measured gain and phase margins and peak "
                 "sensitivity beside the model's prediction. Exit 0 when they meet the tuning's bars, 6 when not; "
                 "the output ramps to 0 V either way.")

    s = sub.add_parser("bench", help="benchmarks, each against its baseline", epilog=EPILOG)
    s.add_argument("--json", action="store_true")
    s.add_argument("--quick", action="store_true", help="short runs (to check the benchmark works)")
    s.add_argument("--soak", type=float, default=5.0, metavar="S", help="memory soak duration (s)")
    s.add_argument("--tune", action="store_true", help="also time a whole tune of the config (minutes)")
    s.set_defaults(fn=cmd_bench)

    s = sub.add_parser("report", help="run the experiments and benchmarks, write the results page (docs/results.md)",
                       epilog=EPILOG)
    s.add_argument("--config", help=DEFAULT_HELP)
    s.add_argument("--quick", action="store_true", help="only the fast tables: Table 1 at 312.5 nm and Table 2")
    s.add_argument("--out", metavar="PATH", help="where the page goes (default: stdout), e.g. docs/results.md")
    s.add_argument("--soak", type=float, default=5.0, metavar="S", help="the benchmark's memory soak (s)")
    s.add_argument("--json", metavar="PATH", help="also write the raw results there (JSON)")
    s.set_defaults(fn=cmd_report)

    daemon_commands.add_commands(sub, EPILOG, CONFIG_HELP)
    return p


def main(argv=None, spawned=None):
    """Run ``piezo-rt`` with ``argv``; returns the exit code. ``spawned``: the daemon ``start`` spawned before
    it parsed (:class:`piezo_rt.cli.gate.Spawned`; the ``start`` command takes it)."""
    args = build_parser().parse_args(argv)
    args.spawned = spawned
    setup_logging(args.verbose)
    return guarded(args.fn, args)
