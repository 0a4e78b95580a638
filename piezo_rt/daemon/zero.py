"""``piezo-rt-zero CONFIG``: put the amplifier input at 0 V (systemd ``ExecStopPost=``).

A small separate program that runs after the daemon stopped, crashed or was
killed. It imports only :mod:`piezo_rt.config` (yaml and dataclasses) and
:mod:`piezo_rt.daemon.latch` (the standard library): nothing of the control
stack, so a broken one cannot keep it from running. It
validates CONFIG as the daemon does. For ``daq.backend: daqmx`` it writes 0 V
to ``daq.ao_channel`` (range ``daq.ao_min_v..ao_max_v``, timeout
``daq.timeout_s``) with an on-demand task. If the device's internal channel
``<device>/_ao<N>_vs_aognd`` can be read, the output is ramped from its present
value to 0 V in :data:`RAMP_STEPS` equal steps over ``safety.ramp_down_s``
(0 s: one write of 0 V); otherwise 0 V is written directly. A trigger line
(``daq.trigger.line``) is then driven low with an on-demand task, if the driver can
reach it (a failure is logged: the AO at 0 V is what counts).

A config that fails validation must not leave a piezo at its last voltage (this
runs after a crash, perhaps one the broken file caused): the AO is then zeroed
from the file's ``daq:`` section if one can be read at all (:func:`rescue_targets`:
the whole file parsed leniently, and each top-level ``daq:`` block alone, read
from a file of any size in a bounded pass: :data:`RESCUE_MAX_BYTES` at most, each
block at most :data:`RESCUE_BLOCK_BYTES`), with backend daqmx and an ``ao_channel``
that validates; range and timeout from the section when they validate, else the
defaults (±10 V, 1 s); the ramp over the default ``safety.ramp_down_s``. And from
the ``daq:`` section the last daemon of this config ran with, which it recorded in
the state directory before it touched the device (:mod:`piezo_rt.daemon.latch`):
that AO is zeroed even when the file is gone, empty or unreadable. Every AO so
named is zeroed.

Exit status: 0 the config is valid and the output is at 0 V (``backend: sim``:
nothing to zero); 2 the config is invalid (or the command line is) and nothing
was written: no ``daq:`` section names a daqmx AO; 3 a driver error, nothing or
not all written; 5 the config is invalid, but 0 V was written to every AO its
``daq:`` section names.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import sys
import time

from .. import config as C
from ..errors import EXIT_DAQ as EXIT_DRIVER
from ..errors import EXIT_OK
from ..errors import EXIT_USAGE as EXIT_CONFIG
from ..errors import ConfigError

#: exit status: the config is invalid, but the AO its ``daq:`` section names was zeroed
EXIT_ZEROED_BAD_CONFIG = 5
#: the ramp to 0 V takes this many equal steps (at most 10 V / 50 = 0.2 V, 2 V at the piezo, per step)
RAMP_STEPS = 50
#: the ``daq:`` keys a rescue reads from a config that failed validation
RESCUE_KEYS = ("backend", "ao_channel", "ao_min_v", "ao_max_v", "timeout_s")
#: a rescue reads at most this much of a config that failed validation, line by line
RESCUE_MAX_BYTES = 256 << 20
#: and keeps at most this much of each top-level ``daq:`` block (and of each line)
RESCUE_BLOCK_BYTES = 64 << 10

_log = logging.getLogger(__name__)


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


def zero_daqmx(daq, ramp_s: float, steps: int = RAMP_STEPS) -> list:
    """Write 0 V to ``daq.ao_channel``, ramping when the present value is known.

    Parameters
    ----------
    daq : piezo_rt.config.DaqConfig
        Its ``ao_channel``, ``ao_min_v``, ``ao_max_v`` and ``timeout_s`` are used.
    ramp_s : float
        Duration of the ramp (``safety.ramp_down_s``); 0 writes 0 V at once.
    steps : int
        Steps of the ramp.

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

    ch, lo, hi, tmo = daq.ao_channel, daq.ao_min_v, daq.ao_max_v, daq.timeout_s
    internal = internal_ao_channel(ch)
    present = _read_present_value(nidaqmx, internal, tmo) if internal and ramp_s > 0 else None
    if present is not None and abs(present) < 1e-4:
        _log.info("%s reads %.6f V: writing 0 V directly", internal, present)
        present = None  # already at 0 V: a single write is enough
    if present is not None:
        present = min(max(present, lo), hi)
        values = [present * (1.0 - k / steps) for k in range(1, steps + 1)]
    else:
        values = [0.0]
    values[-1] = 0.0
    dt = ramp_s / steps
    with nidaqmx.Task() as t:
        t.ao_channels.add_ao_voltage_chan(ch, min_val=lo, max_val=hi)
        w = AnalogSingleChannelWriter(t.out_stream, auto_start=True)
        for i, v in enumerate(values):
            w.write_one_sample(v, timeout=tmo)
            if i + 1 < len(values):
                time.sleep(dt)
        t.stop()
    if present is not None:
        _log.warning("ramped %s from %.4f V to 0 V in %d steps over %.3f s", ch, present, steps, ramp_s)
    else:
        _log.warning("wrote 0 V to %s (present value unknown)", ch)
    _trigger_low(nidaqmx, daq, tmo)
    return values


def _trigger_low(nidaqmx, daq, timeout: float) -> bool:
    """Drive the trigger line ``daq.trigger.line`` low (on demand), when one is configured; False if it failed."""
    line = daq.trigger.line.strip().lstrip("/")
    if not line:
        return True
    from nidaqmx.constants import LineGrouping
    from nidaqmx.errors import DaqError
    from nidaqmx.stream_writers import DigitalSingleChannelWriter

    try:
        with nidaqmx.Task() as t:
            t.do_channels.add_do_chan(line, line_grouping=LineGrouping.CHAN_PER_LINE)
            DigitalSingleChannelWriter(t.out_stream, auto_start=True).write_one_sample_one_line(False, timeout=timeout)
            t.stop()
    except DaqError as exc:
        _log.error("the trigger line %s could not be driven low (DAQmx %d): %s", line, exc.error_code,
                   " ".join(str(exc).split()))
        return False
    _log.warning("drove the trigger line %s low", line)
    return True


def _top_level_blocks(lines, key: str) -> list:
    """Each top-level ``key:`` block of YAML lines (its line and the indented lines after it), alone."""
    blocks, cur = [], None
    for line in lines:
        if cur is not None and (not line.strip() or line[0] in " \t#"):
            cur.append(line)
            continue
        if cur is not None:
            blocks.append("\n".join(cur))
            cur = None
        if re.match(rf"{re.escape(key)}\s*:", line):
            cur = [line]
    if cur is not None:
        blocks.append("\n".join(cur))
    return blocks


def _bounded_lines(path):
    """The lines of ``path`` (text, undecodable bytes replaced), read line by line within the rescue's bounds:
    :data:`RESCUE_MAX_BYTES` in all, each line cut at :data:`RESCUE_BLOCK_BYTES`; only the lines that begin
    a top-level ``daq:`` block or continue one are kept beyond :data:`piezo_rt.config.MAX_CONFIG_BYTES`."""
    import os
    import stat
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{path}: not a regular file")
        total, lines, in_daq, kept = 0, [], False, 0
        while total < RESCUE_MAX_BYTES:
            raw = fh.readline(RESCUE_BLOCK_BYTES)
            if not raw:
                break
            total += len(raw)
            line = raw.decode("utf-8", "replace").rstrip("\r\n")
            top = bool(line) and line[0] not in " \t#"
            in_daq = re.match(r"daq\s*:", line) is not None if top else in_daq
            kept = 0 if top else kept
            if total <= C.MAX_CONFIG_BYTES or (in_daq and kept < RESCUE_BLOCK_BYTES):
                lines.append(line)
                kept += len(raw)
        return lines, total <= C.MAX_CONFIG_BYTES


def _daq_sections(path) -> list:
    """Every ``daq:`` mapping that can be read from a config file, leniently (YAML's last-key-wins)."""
    import yaml

    lines, whole = _bounded_lines(path)
    docs = []
    for block in _top_level_blocks(lines, "daq"):         # in file order, each alone: robust to errors elsewhere
        try:
            docs.append(yaml.safe_load(block))
        except (yaml.YAMLError, RecursionError, ValueError):   # ValueError: a >4300-digit int
            pass
    if whole:                                             # and what a whole-file parse sees (flow style, aliases)
        try:
            docs += list(yaml.safe_load_all("\n".join(lines)))
        except (yaml.YAMLError, RecursionError, ValueError):   # ValueError: a >4300-digit int
            pass
    return [d["daq"] for d in docs if isinstance(d, dict) and isinstance(d.get("daq"), dict)]


def rescue_targets(path) -> list:
    """The daqmx AOs a config that failed validation names, for zeroing anyway.

    Returns
    -------
    list of piezo_rt.config.DaqConfig
        One per distinct ``ao_channel`` of a readable ``daq:`` section with ``backend: daqmx``; range
        and timeout from the section if they validate, else the defaults. Empty if there is none.

    Raises
    ------
    ConfigError
        If the file is not a regular file; OSError if it cannot be opened.
    """
    out = {}
    for sec in _daq_sections(path):
        given = {k: sec[k] for k in RESCUE_KEYS if k in sec}
        for keys in (RESCUE_KEYS, ("backend", "ao_channel")):      # the section's range, else ±10 V
            try:
                daq = C.section_from_dict("daq", {k: v for k, v in given.items() if k in keys})
            except ConfigError:
                continue
            if daq.backend == "daqmx" and daq.ao_channel.strip() and daq.ao_min_v <= 0.0 <= daq.ao_max_v:
                out.setdefault(daq.ao_channel, daq)
                break
    return list(out.values())


def _zero_all(targets, ramp_s: float) -> int:
    """Zero each AO; EXIT_OK if all were written, else EXIT_DRIVER."""
    try:
        import nidaqmx.errors
    except ImportError as exc:
        _log.error("no NI-DAQmx driver on this machine (nidaqmx package missing: %s)", exc)
        return EXIT_DRIVER
    code = EXIT_OK
    for daq in targets:
        try:
            zero_daqmx(daq, ramp_s)
        except (nidaqmx.errors.DaqNotFoundError, nidaqmx.errors.DaqNotSupportedError) as exc:
            _log.error("no NI-DAQmx driver on this machine: %s", " ".join(str(exc).split()))
            return EXIT_DRIVER
        except nidaqmx.errors.DaqError as exc:
            msg = " ".join(str(exc).split())
            _log.error("DAQmx error %d while zeroing %s: %s", exc.error_code, daq.ao_channel, msg)
            code = EXIT_DRIVER
        except OSError as exc:
            _log.error("driver could not be loaded: %s", exc)
            return EXIT_DRIVER
    return code


def recorded_target(path):
    """The daqmx AO the last daemon of config ``path`` recorded in the state dir (a DaqConfig), or None."""
    try:
        from . import latch
        rec = latch.read_daemon_record(path)
        sec = (rec or {}).get("daq")
        if not isinstance(sec, dict):
            return None
        daq = C.section_from_dict("daq", {k: sec[k] for k in RESCUE_KEYS if k in sec})
    except Exception:               # noqa: BLE001 (a broken record: nothing to rescue from it)
        return None
    return daq if daq.backend == "daqmx" and daq.ao_channel.strip() else None


def _with_recorded(path, targets):
    """``targets`` and the recorded AO of the config's last daemon (:func:`recorded_target`), each AO once."""
    rec = recorded_target(path)
    if rec is not None and rec.ao_channel not in {d.ao_channel for d in targets}:
        targets = list(targets) + [rec]
    return targets


def _rescue(path, exc) -> int:
    """Zero the AOs an invalid config names (:func:`rescue_targets`) and the one its last daemon recorded;
    the error and the outcome in one line."""
    msg = str(exc) if str(exc).startswith(str(path)) else f"{path}: {exc}"
    try:
        targets = rescue_targets(path)
    except Exception:               # noqa: BLE001 (unreadable: nothing to rescue from the file; said below)
        targets = []
    named = len(targets)
    targets = _with_recorded(path, targets)
    if not targets:
        _log.error("%s; the AO was NOT zeroed: no daq: section with backend daqmx and a valid ao_channel can be "
                   "read, and no daemon of this config recorded one in the state directory", msg)
        return EXIT_CONFIG
    _log.error("%s; zeroing %s %s anyway", msg, ", ".join(d.ao_channel for d in targets),
               "from its daq: section" if len(targets) == named else
               "from the daq: section its last daemon recorded" if not named else
               "from its daq: section and the one its last daemon recorded")
    code = _zero_all(targets, C.SafetyConfig().ramp_down_s)
    return EXIT_ZEROED_BAD_CONFIG if code == EXIT_OK else code


def main(argv=None) -> int:
    """Entry point of ``piezo-rt-zero CONFIG``.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status: 0 zeroed (or sim), 2 invalid config and nothing written, 3 driver error,
        5 invalid config but zeroed from its ``daq:`` section.
    """
    ap = argparse.ArgumentParser(prog="piezo-rt-zero", description="Write 0 V to the piezo amplifier input.",
                                 epilog="exit status: 0 zeroed (or backend sim: nothing to zero), 2 invalid config "
                                 "and nothing written, 3 driver error, 5 invalid config but the AO its daq: "
                                 "section names was zeroed")
    ap.add_argument("config", help="piezo_rt YAML config (validated; its daq: and safety.ramp_down_s are used)")
    args = ap.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="piezo-rt-zero: %(levelname)s %(message)s")
    try:
        cfg = C.load(args.config)
    except ConfigError as exc:
        return _rescue(args.config, exc)
    except Exception as exc:        # noqa: BLE001 (a bug or a broken install must not keep the AO from 0 V)
        return _rescue(args.config, f"cannot validate: {type(exc).__name__}: {' '.join(str(exc).split())}")
    targets = _with_recorded(args.config, [cfg.daq] if cfg.daq.backend == "daqmx" else [])
    if not targets:
        _log.warning("backend is sim: nothing to zero")
        return EXIT_OK
    return _zero_all(targets, cfg.safety.ramp_down_s)


if __name__ == "__main__":
    sys.exit(main())
