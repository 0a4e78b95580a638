"""``piezo-rt-zero CONFIG``: put the amplifier input at 0 V (systemd ``ExecStopPost=``).

A small separate program that runs after the daemon stopped, crashed or was
killed. It reads only the ``daq:`` section of the YAML config (with
``yaml.safe_load``; nothing of the control stack is imported, so a broken one
cannot keep it from running) and, for ``backend: daqmx``, writes 0 V to
``daq.ao_channel`` with an on-demand task. If the device's internal channel
``<device>/_ao<N>_vs_aognd`` can be read, the output is ramped from its present
value to 0 V (``zero_ramp_s``, default 0.1 s, in ``zero_ramp_steps``, default
50, steps); otherwise 0 V is written directly.

Exit status: 0 on success (also for ``backend: sim``: nothing to zero), 2 for a
config error, 3 for a driver error (including "no NI-DAQmx driver on this
machine").
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import sys
import time

from ..errors import EXIT_DAQ as EXIT_DRIVER
from ..errors import EXIT_OK
from ..errors import EXIT_USAGE as EXIT_CONFIG
from ..errors import ConfigError

_log = logging.getLogger(__name__)

_DEFAULTS = {
    "backend": "sim",
    "device": "Dev1",
    "ao_channel": "Dev1/ao0",
    "ao_min_v": -10.0,
    "ao_max_v": 10.0,
    "timeout_s": 1.0,
    "zero_ramp_s": 0.1,
    "zero_ramp_steps": 50,
}


def load_daq_section(path: str) -> dict:
    """Load the ``daq:`` mapping of a YAML config, with defaults filled in.

    Parameters
    ----------
    path : str
        Config file.

    Returns
    -------
    dict

    Raises
    ------
    ConfigError
    """
    import yaml

    try:
        with open(path, "r", encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path} is not valid YAML: {exc}") from exc
    daq = (doc or {}).get("daq") if isinstance(doc, dict) else None
    if daq is None:
        daq = {}
    if not isinstance(daq, dict):
        raise ConfigError(f"{path}: 'daq' must be a mapping")
    out = dict(_DEFAULTS)
    out.update(daq)
    if out["backend"] not in ("sim", "daqmx"):
        raise ConfigError(f"{path}: daq.backend must be 'sim' or 'daqmx', not {out['backend']!r}")
    return out


def internal_ao_channel(ao_channel: str) -> str | None:
    """``"Dev1/ao0"`` -> ``"Dev1/_ao0_vs_aognd"`` (X Series internal channel), else None."""
    m = re.fullmatch(r"/?([^/\s]+)/ao(\d+)", ao_channel.strip())
    return f"{m.group(1)}/_ao{m.group(2)}_vs_aognd" if m else None


def _read_present_value(nidaqmx, channel: str, timeout: float):
    """On-demand read of an internal AO monitor channel; None if unavailable."""
    from nidaqmx.errors import DaqError
    from nidaqmx.stream_readers import AnalogSingleChannelReader

    try:
        with nidaqmx.Task() as t:
            t.ai_channels.add_ai_voltage_chan(channel, min_val=-10.0, max_val=10.0)
            v = AnalogSingleChannelReader(t.in_stream).read_one_sample(timeout=timeout)
            t.stop()
        return float(v) if math.isfinite(v) else None
    except DaqError as exc:
        _log.info("cannot read %s (DAQmx %d); writing 0 V directly", channel, exc.error_code)
        return None


def zero_daqmx(daq: dict) -> list:
    """Write 0 V to ``daq['ao_channel']``, ramping when the present value is known.

    Parameters
    ----------
    daq : dict
        The ``daq:`` section (see :func:`load_daq_section`).

    Returns
    -------
    list of float
        The values written, last one 0.0.

    Raises
    ------
    nidaqmx.errors.DaqError, nidaqmx.errors.DaqNotFoundError
    """
    import nidaqmx
    from nidaqmx.stream_writers import AnalogSingleChannelWriter

    ch = str(daq["ao_channel"])
    lo, hi = float(daq["ao_min_v"]), float(daq["ao_max_v"])
    tmo = float(daq["timeout_s"])
    internal = internal_ao_channel(ch)
    present = _read_present_value(nidaqmx, internal, tmo) if internal else None
    steps = max(1, int(daq["zero_ramp_steps"]))
    dt = max(0.0, float(daq["zero_ramp_s"])) / steps
    if present is not None and abs(present) < 1e-4:
        _log.info("%s reads %.6f V: writing 0 V directly", internal, present)
        present = None  # already at 0 V: a single write is enough
    if present is not None:
        present = min(max(present, lo), hi)
        values = [present * (1.0 - k / steps) for k in range(1, steps + 1)]
    else:
        values = [0.0]
    values[-1] = 0.0
    with nidaqmx.Task() as t:
        t.ao_channels.add_ao_voltage_chan(ch, min_val=lo, max_val=hi)
        w = AnalogSingleChannelWriter(t.out_stream, auto_start=True)
        for i, v in enumerate(values):
            w.write_one_sample(v, timeout=tmo)
            if dt and i + 1 < len(values):
                time.sleep(dt)
        t.stop()
    if present is not None:
        _log.warning("piezo-rt-zero: ramped %s from %.4f V to 0 V in %d steps over %.3f s",
                     ch, present, steps, dt * (steps - 1))
    else:
        _log.warning("piezo-rt-zero: wrote 0 V to %s (present value unknown)", ch)
    return values


def main(argv=None) -> int:
    """Entry point of ``piezo-rt-zero CONFIG``.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status (0 ok, 2 config error, 3 driver error).
    """
    ap = argparse.ArgumentParser(prog="piezo-rt-zero",
                                 description="Write 0 V to the piezo amplifier input.")
    ap.add_argument("config", help="piezo_rt YAML config (only its daq: section is read)")
    args = ap.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(stream=sys.stderr, level=logging.INFO,
                            format="piezo-rt-zero: %(levelname)s %(message)s")
    try:
        daq = load_daq_section(args.config)
    except ConfigError as exc:
        _log.error("%s", exc)
        return EXIT_CONFIG
    if daq["backend"] == "sim":
        _log.warning("piezo-rt-zero: backend is sim: nothing to zero")
        return EXIT_OK
    try:
        import nidaqmx.errors
    except ImportError as exc:
        _log.error("no NI-DAQmx driver on this machine (nidaqmx package missing: %s)", exc)
        return EXIT_DRIVER
    try:
        zero_daqmx(daq)
    except (nidaqmx.errors.DaqNotFoundError, nidaqmx.errors.DaqNotSupportedError) as exc:
        _log.error("no NI-DAQmx driver on this machine: %s", exc)
        return EXIT_DRIVER
    except nidaqmx.errors.DaqError as exc:
        msg = " ".join(str(exc).split())
        _log.error("DAQmx error %d while zeroing %s: %s", exc.error_code, daq["ao_channel"], msg)
        return EXIT_DRIVER
    except OSError as exc:
        _log.error("driver could not be loaded: %s", exc)
        return EXIT_DRIVER
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
