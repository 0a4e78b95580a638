"""``piezo-rt``: the command line.

Exit codes: see :data:`piezo_rt.errors.EXIT_CODES`.
"""

from __future__ import annotations

import argparse
import logging
import sys

from ..errors import EXIT_CODES, PiezoRtError
from . import daemon as daemon_commands
from .tools import cmd_bench, cmd_check, cmd_design, cmd_experiment, cmd_identify, cmd_tune

EPILOG = EXIT_CODES + """
configs: configs/sim.yaml (simulated rig, tuned), configs/paper.yaml (the paper's settings),
configs/sim_integral.yaml (with an integral sliding surface, not in the paper)."""


# ------------------------------------------------------------------ parser
def build_parser():
    p = argparse.ArgumentParser(prog="piezo-rt", description="Real-time control of a piezo nanopositioning stage: "
                                "LTR observer + sliding-mode control (Yeh, Pan & Shen, Machines 2023) on an NI 6346, "
                                "with a simulated stage for CI.",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("design", help="observer gain, discrete matrices, observer and surface poles", epilog=EPILOG)
    s.add_argument("config", nargs="?", help="YAML config (default configs/sim.yaml)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_design)

    s = sub.add_parser("experiment", help="the paper's experiments on the simulated stage", epilog=EPILOG)
    s.add_argument("name", choices=("table1", "table2", "derivatives"))
    s.add_argument("--config", help="YAML config (default configs/sim.yaml)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--plot", metavar="DIR", help="write PNG figures (needs matplotlib)")
    s.add_argument("--amplitude-nm", type=float, metavar="A",
                   help="table1: eq. (25) scaled to A (offset = amplitude = A; default 312.5)")
    s.set_defaults(fn=cmd_experiment)

    s = sub.add_parser("check", help="validate a config (exit 0 or 2)", epilog=EPILOG)
    s.add_argument("config")
    s.add_argument("--hardware", action="store_true", help="also check the NI-DAQmx driver and device (exit 3)")
    s.set_defaults(fn=cmd_check)

    s = sub.add_parser("tune", help="tune gains for least multi-sine e_rms on the simulated stage", epilog=EPILOG)
    s.add_argument("law", choices=("pi", "smc", "smc-integral"))
    s.add_argument("config", nargs="?")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_tune)

    s = sub.add_parser("identify", help="measure the stage in open loop and fit a stage: model (MODEL.yaml)",
                       epilog=EPILOG, description="Open-loop identification through the hard loop on the configured "
                       "backend, the safety chain active (docs/identify.md): creep hold, multi-sine, hysteresis "
                       "triangles. Writes a config fragment with the fitted stage: and the measured identified: "
                       "section.")
    s.add_argument("config", help="YAML config (backend, safety, identify:, sensor: calibration)")
    s.add_argument("--out", required=True, metavar="MODEL.yaml", help="where the fitted model goes")
    s.add_argument("--json", action="store_true")
    s.add_argument("--plot", metavar="DIR", help="write the Bode plot and the hysteresis loops as PNG (matplotlib)")
    s.set_defaults(fn=cmd_identify)

    s = sub.add_parser("bench", help="benchmarks, each against its baseline", epilog=EPILOG)
    s.add_argument("--json", action="store_true")
    s.add_argument("--quick", action="store_true", help="short runs (to check the benchmark works)")
    s.add_argument("--soak", type=float, default=5.0, metavar="S", help="memory soak duration (s)")
    s.set_defaults(fn=cmd_bench)

    daemon_commands.add_commands(sub, EPILOG)
    return p


def main(argv=None):
    """Run ``piezo-rt`` with ``argv``; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.fn(args)
    except PiezoRtError as exc:
        print(f"piezo-rt: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
