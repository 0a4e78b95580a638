"""Configuration: YAML in, validated, typed and frozen dataclasses out.

Every parameter has a unit (in its name and in its metadata), a default and an
allowed range. Unknown keys are rejected. Every error is a :class:`ConfigError`
naming the key path, the bad value and what is allowed, e.g.::

    controller.rho2: -1.0 is not allowed: must be >= 0 (V)

``piezo-rt check CONFIG`` validates a file (``--show`` prints it merged). The presets live in the
repository's ``configs/`` and are installed as the package ``piezo_rt.presets``
(:func:`preset_path`, :func:`default_config`; ``piezo-rt configs`` lists them); wherever a config
file is expected, a preset's name will do (:func:`resolve`: a path that exists wins).

A config may be an overlay: ``base: sim`` (a preset's name, or a path relative to the file) and
only the keys that differ; mappings merge key by key, any other value replaces the base's
(:func:`load_data`, :func:`~piezo_rt.yamlio.overlay`). The YAML itself is read by :mod:`piezo_rt.yamlio`;
the sections' dataclasses (the schema) are :mod:`piezo_rt.config_sections`, re-exported here.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
import typing
from importlib import resources
from pathlib import Path

from .config_sections import (  # noqa: F401 (re-exported: the sections are the config's public surface)
    AmplifierConfig, bouc_wen_peak_slope, Config, ControllerConfig, CreepConfig, DaemonConfig, DaqConfig,
    ExperimentConfig,
    FeedforwardConfig, FiltersConfig, HYSTERESIS_MODELS, HysteresisConfig, IdentifiedConfig, IdentifyConfig,
    LAW_NAMES, LearningConfig, MAX_NOTCHES, MechanicsConfig, MotionConfig, OBSERVER_METHODS, ObserverConfig,
    PIGains, PiezoConfig, RASTER_SHAPES, REFERENCE_KINDS, ReferenceConfig, SafetyConfig, SensorCalibration, StageConfig,
    StageSensorConfig, TRIGGER_EVENTS, TriggerConfig, TunedOnConfig, VerifyConfig)
from .errors import ConfigError  # noqa: F401 (re-exported: config errors are raised from here)
from .yamlio import (MAX_CONFIG_BYTES, MAX_INT_DIGITS, flatten, overlay, parse, parse_value,  # noqa: F401
                     read_text)  # (re-exported: the config's file format)
from .yamlio import short as _short

#: the package the presets are installed as (the repository's ``configs/``, mapped in pyproject.toml)
PRESETS_PACKAGE = "piezo_rt.presets"
#: the preset every command without a config uses
DEFAULT_PRESET = "sim.yaml"


def presets():
    """File names of the packaged presets, sorted (``["paper.yaml", "sim.yaml", ...]``)."""
    try:
        root = resources.files(PRESETS_PACKAGE)
    except ModuleNotFoundError:
        raise ConfigError(f"the presets package {PRESETS_PACKAGE} is not installed: reinstall piezo_rt") from None
    return sorted(r.name for r in root.iterdir() if r.name.endswith(".yaml") and r.is_file())

def preset_path(name):
    """Path of the packaged preset ``name`` (``"sim"`` or ``"sim.yaml"``).

    Raises
    ------
    ConfigError
        If there is no such preset; the message lists the presets.
    """
    fname = name if str(name).endswith(".yaml") else f"{name}.yaml"
    names = presets()
    if fname not in names:
        raise ConfigError(f"{name}: no such preset; presets: {', '.join(n[:-5] for n in names)}")
    res = resources.files(PRESETS_PACKAGE) / fname
    if not isinstance(res, Path):           # installed as files, never zipped: numba caches by source path
        raise ConfigError(f"{name}: the presets are not installed as files ({res!r}): reinstall piezo_rt")
    return res

def default_config():
    """Path of the default config: the packaged preset :data:`DEFAULT_PRESET`."""
    return preset_path(DEFAULT_PRESET)


# ------------------------------------------------------------------ validation
def _describe_rule(meta):
    parts = []
    if meta.get("choices"):
        return "one of " + ", ".join(map(str, meta["choices"]))
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        parts.append(f"in {'(' if meta['lo_open'] else '['}{lo:g}, {hi:g}{')' if meta['hi_open'] else ']'}")
    elif lo is not None:
        parts.append(f"{'>' if meta['lo_open'] else '>='} {lo:g}")
    elif hi is not None:
        parts.append(f"{'<' if meta['hi_open'] else '<='} {hi:g}")
    return " ".join(parts)

def _check_number(path, v, meta, typ):
    unit = f" ({meta['unit']})" if meta.get("unit") else ""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        kind = "an integer" if typ is int else "a float"
        raise ConfigError(f"{path}: {_short(v)} is not allowed: must be {kind}{unit}")
    rule = _describe_rule(meta)
    if isinstance(v, int) and v.bit_length() > 1023:
        # beyond every float (float(v) overflows) and every range; repr(v) may exceed int_max_str_digits
        digits = int((v.bit_length() - 1) * math.log10(2)) + 1
        raise ConfigError(f"{path}: an integer of about {digits} digits is not allowed: "
                          f"must be {rule or 'below 1e308'}{unit}")
    if typ is int and not (isinstance(v, int) or float(v).is_integer()):
        raise ConfigError(f"{path}: {v!r} is not allowed: must be an integer{unit}")
    v = typ(v)
    if not math.isfinite(v):
        raise ConfigError(f"{path}: {v!r} is not allowed: must be finite{', ' + rule if rule else ''}{unit}")
    lo, hi = meta.get("lo"), meta.get("hi")
    bad = (lo is not None and (v < lo or (meta["lo_open"] and v == lo))) or \
          (hi is not None and (v > hi or (meta["hi_open"] and v == hi)))
    if bad:
        raise ConfigError(f"{path}: {v!r} is not allowed: must be {rule}{unit}")
    return v

def _convert(path, v, typ, meta):
    if meta.get("nullable"):                      # Optional[X]: null, or a value of X
        if v is None:
            return None
        typ = next(a for a in typing.get_args(typ) if a is not type(None))
    if dataclasses.is_dataclass(typ):
        return _load_section(typ, v, path)
    if typ is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{path}: {_short(v)} is not allowed: must be true or false")
        return v
    if typ is str:
        if not isinstance(v, str):
            raise ConfigError(f"{path}: {_short(v)} is not allowed: must be a string")
        if meta.get("choices") and v not in meta["choices"]:
            raise ConfigError(f"{path}: {_short(v)} is not allowed: must be {_describe_rule(meta)}")
        return v
    if typ in (int, float):
        return _check_number(path, v, meta, typ)
    if typing.get_origin(typ) is tuple and typing.get_args(typ)[:1] == (str,):     # names: tuple[str, ...]
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) and x for x in v):
            raise ConfigError(f"{path}: {v!r} is not allowed: must be a list of names")
        return tuple(v)
    if typ is tuple:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{path}: {_short(v)} is not allowed: must be a list of numbers")
        return tuple(_check_number(f"{path}[{i}]", x, meta, float) for i, x in enumerate(v))
    raise TypeError(typ)  # pragma: no cover


@functools.lru_cache(maxsize=None)
def _hints(cls):
    """The resolved field types of a section's dataclass (the schema is fixed: resolved once per class)."""
    return typing.get_type_hints(cls)


def _load_section(cls, data, path):
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: {_short(data)} is not allowed: must be a mapping of keys")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(map(str, data)) - set(fields))
    if unknown:
        where = f"{path}." if path else ""
        key = unknown[0] if len(unknown[0]) <= 80 and unknown[0].isprintable() else _short(unknown[0])
        raise ConfigError(f"{where}{key}: unknown key; allowed keys: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(f"{path}.{name}" if path else name, data[name], hints[name], f.metadata)
    return cls(**kwargs)

def _cross_checks(cfg):
    """Rules that involve several keys; each names the keys."""
    d, s, c = cfg.daq, cfg.safety, cfg.controller
    if d.ai_min_v >= d.ai_max_v:
        raise ConfigError(f"daq.ai_min_v: {d.ai_min_v} is not allowed: must be < daq.ai_max_v ({d.ai_max_v})")
    if d.ao_min_v >= d.ao_max_v:
        raise ConfigError(f"daq.ao_min_v: {d.ao_min_v} is not allowed: must be < daq.ao_max_v ({d.ao_max_v})")
    if s.u_min_v >= s.u_max_v:
        raise ConfigError(f"safety.u_min_v: {s.u_min_v} is not allowed: must be < safety.u_max_v ({s.u_max_v})")
    if not (d.ao_min_v <= s.u_min_v and s.u_max_v <= d.ao_max_v):
        raise ConfigError(f"safety.u_min_v/u_max_v: [{s.u_min_v}, {s.u_max_v}] is not allowed: must lie within "
                          f"the AO range daq.ao_min_v..ao_max_v [{d.ao_min_v}, {d.ao_max_v}] V")
    if not (s.u_min_v <= 0.0 <= s.u_max_v):
        raise ConfigError(f"safety.u_min_v/u_max_v: [{s.u_min_v}, {s.u_max_v}] is not allowed: must contain 0 V, "
                          "where every exit ramps the output")
    if s.sensor_min_v >= s.sensor_max_v:
        raise ConfigError(f"safety.sensor_min_v: {s.sensor_min_v} is not allowed: "
                          f"must be < safety.sensor_max_v ({s.sensor_max_v})")
    if cfg.stage.mechanics.second_resonance_hz is not None and cfg.stage.mechanics.resonance_hz is None:
        raise ConfigError(f"stage.mechanics.second_resonance_hz: {cfg.stage.mechanics.second_resonance_hz} is not "
                          "allowed: stage.mechanics.resonance_hz is null (a second mode needs a first)")
    if len(c.lambdas) != c.r - 1:
        raise ConfigError(f"controller.lambdas: {_short(list(c.lambdas))} is not allowed: must have "
                          f"r - 1 = {c.r - 1} entries (λ_(r-2) ... λ_0)")
    if c.r > 1:
        import numpy as np
        roots = np.roots([1.0, *c.lambdas])
        if np.any(roots.real >= 0):
            raise ConfigError(f"controller.lambdas: {_short(list(c.lambdas))} is not allowed: the surface polynomial "
                              f"must be Hurwitz (roots {np.round(roots, 4).tolist()})")
    r = cfg.reference
    if r.kind in ("sine", "multisine", "triangle") and not r.freqs_hz:
        raise ConfigError("reference.freqs_hz: [] is not allowed: needs at least one frequency")
    if len(r.freqs_hz) > 8:
        raise ConfigError(f"reference.freqs_hz: {_short(list(r.freqs_hz))} is not allowed: at most 8 frequencies")
    for i, f in enumerate(r.freqs_hz):
        if not (0 <= f < d.sample_rate_hz / 2):
            raise ConfigError(f"reference.freqs_hz[{i}]: {f} is not allowed: must be in [0, "
                              f"{d.sample_rate_hz / 2:g}) Hz (below Nyquist of daq.sample_rate_hz)")
    if r.kind == "file":
        if not r.file:
            raise ConfigError("reference.file: '' is not allowed: kind file needs a samples file")
        if r.file_rate_hz <= 0:
            raise ConfigError(f"reference.file_rate_hz: {r.file_rate_hz} is not allowed: must be > 0 Hz for kind file")
    ff = c.feedforward
    if len(ff.thresholds_v) != len(ff.weights) or len(ff.thresholds_v) > 16:
        raise ConfigError(f"controller.feedforward.weights: {len(ff.weights)} entries is not allowed: must match "
                          f"thresholds_v ({len(ff.thresholds_v)} entries), at most 16")
    if ff.model == "bouc_wen" and not bouc_wen_peak_slope(ff.bw_a, ff.bw_b, ff.bw_gamma) < 1.0:
        raise ConfigError(f"controller.feedforward.bw_gamma: {ff.bw_gamma:g} is not allowed with bw_a {ff.bw_a:g} and "
                          f"bw_b {ff.bw_b:g}: the model's hysteretic slope reaches "
                          f"{bouc_wen_peak_slope(ff.bw_a, ff.bw_b, ff.bw_gamma):.4g}; must have bw_b + bw_gamma > 0 "
                          "(or both 0) and bw_a max(1, 2 bw_b / (bw_b + bw_gamma)) < 1 for the inverse to exist")
    fl = cfg.filters
    if not (len(fl.notch_hz) == len(fl.notch_depth_db) == len(fl.notch_width_hz)) or len(fl.notch_hz) > MAX_NOTCHES:
        raise ConfigError(f"filters.notch_hz/notch_depth_db/notch_width_hz: {len(fl.notch_hz)}, {len(fl.notch_depth_db)}, "
                          f"{len(fl.notch_width_hz)} entries is not allowed: must have the same length, at most "
                          f"{MAX_NOTCHES}")
    for i, f in enumerate(fl.notch_hz):
        if not f < 0.5 * d.sample_rate_hz:
            raise ConfigError(f"filters.notch_hz[{i}]: {f} is not allowed: must be below Nyquist "
                              f"({0.5 * d.sample_rate_hz:g} Hz)")
    idf = cfg.identified
    n = len(idf.freqs_hz)
    if not (len(idf.magnitude_nm_per_v) == len(idf.phase_deg) == len(idf.coherence) == n):
        raise ConfigError("identified.freqs_hz/magnitude_nm_per_v/phase_deg/coherence: must have the same length")
    if cfg.identify.large_min_v >= cfg.identify.large_max_v:
        raise ConfigError(f"identify.large_min_v: {cfg.identify.large_min_v} is not allowed: must be < "
                          f"identify.large_max_v ({cfg.identify.large_max_v})")
    h = cfg.stage.piezo.hysteresis
    if len(h.thresholds_v) != len(h.weights):
        raise ConfigError(f"stage.piezo.hysteresis.weights: {len(h.weights)} entries is not allowed: must match "
                          f"thresholds_v ({len(h.thresholds_v)} entries)")
    if len(h.thresholds_v) > 16:
        raise ConfigError("stage.piezo.hysteresis.thresholds_v: at most 16 operators")
    if any(t < 0 for t in h.thresholds_v):
        raise ConfigError(f"stage.piezo.hysteresis.thresholds_v: {_short(list(h.thresholds_v))} is not allowed: "
                          "must be >= 0 V")
    if any(w < 0 for w in h.weights):
        raise ConfigError(f"stage.piezo.hysteresis.weights: {_short(list(h.weights))} is not allowed: must be >= 0")
    cr = cfg.stage.piezo.creep
    if len(cr.time_constants_s) > 4 or any(t <= 0 for t in cr.time_constants_s):
        raise ConfigError(f"stage.piezo.creep.time_constants_s: {_short(list(cr.time_constants_s))} is not allowed: "
                          "at most 4 values, each > 0 s")
    a = cfg.stage.amplifier
    if a.output_min_v >= a.output_max_v:
        raise ConfigError(f"stage.amplifier.output_min_v: {a.output_min_v} is not allowed: must be < output_max_v")
    dm = cfg.daemon
    if dm.telemetry_max_total_mb < 2 * dm.telemetry_file_mb:
        raise ConfigError(f"daemon.telemetry_max_total_mb: {dm.telemetry_max_total_mb} is not allowed: must be >= "
                          f"2 * daemon.telemetry_file_mb ({2 * dm.telemetry_file_mb:g}) MiB")
    if dm.trip_capture_s > dm.ring_seconds:
        raise ConfigError(f"daemon.trip_capture_s: {dm.trip_capture_s} is not allowed: must be <= daemon.ring_seconds "
                          f"({dm.ring_seconds:g} s): the capture comes from the telemetry ring")
    for i, uid in enumerate(cfg.daemon.allowed_uids):
        if uid < 0 or not float(uid).is_integer():
            raise ConfigError(f"daemon.allowed_uids[{i}]: {uid} is not allowed: must be an integer >= 0")
    for i, gid in enumerate(cfg.daemon.allowed_gids):
        if gid < 0 or not float(gid).is_integer():
            raise ConfigError(f"daemon.allowed_gids[{i}]: {gid} is not allowed: must be an integer >= 0")
    _check_trigger(d)
    _check_preallocation(cfg)


#: a digital output line: ``Dev1/port0/line3`` (a leading ``/`` allowed)
TRIGGER_LINE_RE = re.compile(r"/?([^/\s]+)/port(\d+)/line(\d+)")


def parse_trigger_line(line, key="daq.trigger.line"):
    """``(device, port, line)`` of a DO line's name; a ConfigError naming ``key`` when it is not one."""
    m = TRIGGER_LINE_RE.fullmatch(str(line).strip())
    if not m:
        raise ConfigError(f"{key}: {_short(line)} is not allowed: must be a digital output line "
                          "<device>/port<N>/line<M> (e.g. Dev1/port0/line0; on X Series port0 is the hardware-timed "
                          "port: a PFI terminal is not a DO line), or '' for none")
    return m.group(1), int(m.group(2)), int(m.group(3))


def _check_trigger(d):
    """``daq.trigger``: known events, a line on ``daq.device``, pixels wider than a pulse (the device's DO lines
    are checked when the backend opens)."""
    t = d.trigger
    for i, name in enumerate(t.events):
        if name not in TRIGGER_EVENTS:
            raise ConfigError(f"daq.trigger.events[{i}]: {_short(name)} is not allowed: must be one of "
                              f"{', '.join(TRIGGER_EVENTS)}")
    if not t.line:
        return
    device = parse_trigger_line(t.line)[0]
    if not t.events:
        raise ConfigError("daq.trigger.events: [] is not allowed: a trigger line needs at least one of "
                          f"{', '.join(TRIGGER_EVENTS)}")
    if d.backend == "daqmx" and device != d.device:
        raise ConfigError(f"daq.trigger.line: {t.line!r} is not allowed: must be a line of daq.device ({d.device!r})")
    if "pixel" in t.events and t.pixel_samples < 2:
        raise ConfigError(f"daq.trigger.pixel_samples: {t.pixel_samples} is not allowed: must be >= 2 samples with "
                          "daq.trigger.events: pixel")
    if "pixel" in t.events and t.pulse_samples >= t.pixel_samples:
        raise ConfigError(f"daq.trigger.pulse_samples: {t.pulse_samples} is not allowed: must be < "
                          f"daq.trigger.pixel_samples ({t.pixel_samples}): each pixel's pulse needs its own edge")

#: bytes of one telemetry record, at most (an upper bound: the ring's row is runtime.layout.N_FIELDS float64s)
RECORD_BYTES_MAX = 128
#: the daemon's preallocated buffers (:func:`preallocated_bytes`) may take at most this much (2 GiB), and at
#: most half of the machine's memory, so that what ``piezo-rt check`` accepts ``run`` can allocate (and lock)
MAX_PREALLOCATED_BYTES = 2 << 30

def preallocated_bytes(cfg):
    """Upper bounds of what the daemon allocates for ``cfg`` before the first sample, in bytes, by the key
    that sizes each buffer.

    ``daemon.ring_seconds``: the telemetry ring of ring_seconds × daq.sample_rate_hz records, three times
    (the ring, the writer's copy of it, a trip capture's copy); ``daemon.stream_queue_blocks``: the queues of
    daemon.max_clients stream subscribers, each of stream_queue_blocks blocks of stream_block_s × the rate;
    ``daemon.max_trajectory_samples``: the two trajectory banks of 8-byte samples. Records at
    :data:`RECORD_BYTES_MAX`.
    """
    rate, dm = cfg.daq.sample_rate_hz, cfg.daemon
    block = max(1.0, dm.stream_block_s * rate) * RECORD_BYTES_MAX
    return {"daemon.ring_seconds": 3 * int(dm.ring_seconds * rate) * RECORD_BYTES_MAX,
            "daemon.stream_queue_blocks": int(dm.max_clients * dm.stream_queue_blocks * block),
            "daemon.max_trajectory_samples": 2 * 8 * dm.max_trajectory_samples}

def preallocation_limit():
    """:data:`MAX_PREALLOCATED_BYTES`, or half of this machine's memory if that is less."""
    try:
        half = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError):
        half = MAX_PREALLOCATED_BYTES
    return min(MAX_PREALLOCATED_BYTES, half) if half > 0 else MAX_PREALLOCATED_BYTES

def _check_preallocation(cfg):
    sizes = preallocated_bytes(cfg)
    total, limit = sum(sizes.values()), preallocation_limit()
    if total > limit:
        key = max(sizes, key=sizes.get)
        section, name = key.split(".")
        parts = ", ".join(f"{k.split('.')[1]} {v / 2**20:.0f}" for k, v in sizes.items())
        raise ConfigError(f"{key}: {getattr(getattr(cfg, section), name)!r} is not allowed: the daemon's "
                          f"preallocated buffers would take {total / 2**20:.0f} MiB ({parts} MiB at "
                          f"daq.sample_rate_hz {cfg.daq.sample_rate_hz:g}), more than the {limit / 2**20:.0f} MiB "
                          "allowed (2 GiB, at most half of this machine's memory)")


def _check_required(cls, data, path):
    """Keys marked ``required`` must be stated: a missing one is an error, never a default."""
    data = data if isinstance(data, dict) else {}
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{path}.{f.name}" if path else f.name
        if f.metadata.get("required") and f.name not in data:
            raise ConfigError(f"{key}: not given: the config must state it ({_describe_rule(f.metadata)}); "
                              "it has no default")
        if dataclasses.is_dataclass(hints[f.name]):
            _check_required(hints[f.name], data.get(f.name), key)

def from_dict(data):
    """Validate a mapping (as parsed from YAML) into a frozen :class:`Config`.

    Raises
    ------
    ConfigError
        On a value that is not a mapping, an unknown key, a bad value, a missing required key
        (``daq.backend``) or a broken rule across keys.
    """
    cfg = _load_section(Config, data, "")
    _check_required(Config, data, "")
    _cross_checks(cfg)
    return cfg

def section_from_dict(name, data):
    """Validate one section of a config alone (``section_from_dict("daq", {...})``): its keys and values,
    with defaults for the keys it does not give, and none of the rules across sections."""
    hints = _hints(Config)
    if name not in hints or not dataclasses.is_dataclass(hints[name]):
        raise ConfigError(f"{name}: unknown section; sections: {', '.join(hints)}")
    sec = _load_section(hints[name], data, name)
    _check_required(hints[name], data, name)
    return sec

def merge_fragment(cfg, path, sections=("stage", "identified")):
    """``cfg`` with the named sections taken from the config fragment at ``path`` (e.g. ``piezo-rt identify``'s).

    Sections the fragment lacks stay as they are; the result is validated as a whole.
    """
    data = parse(read_text(path), str(path))
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"{path}: {unknown[0]}: not taken from a fragment; it may hold {', '.join(sections)}")
    whole = to_dict(cfg)
    for name in sections:
        if name in data:
            whole[name] = data[name]
    return from_dict(whole)

# ------------------------------------------------------------------ files, presets, overlays
#: the top-level key by which a config names the config it overlays
BASE_KEY = "base"
#: at most this many files in a chain of bases, the config itself included
MAX_BASE_CHAIN = 8

def _preset_name(name):
    """``name`` as a preset's file name if it is one (``sim`` or ``sim.yaml``), else None."""
    n = str(name)
    fname = n if n.endswith(".yaml") else f"{n}.yaml"
    return fname if os.sep not in n and "/" not in n and fname in presets() else None

def resolve(name, relative_to=None):
    """The file a config argument (or a ``base:``) names: a path that exists wins over a preset's name.

    Parameters
    ----------
    name : str or Path
        A path, or the name of a preset (``sim``, ``sim.yaml``: :func:`presets`).
    relative_to : str or Path, optional
        The config whose ``base:`` this is: a relative path is taken from that file's directory.

    Raises
    ------
    ConfigError
        If ``name`` is a bare word (no directory, no ``.yaml``) that is neither a file nor a preset.
    """
    p = Path(name)
    if relative_to is not None and not p.is_absolute():
        p = Path(relative_to).parent / p
    if os.path.lexists(p):
        return p
    if _preset_name(name):
        return preset_path(name)
    n = str(name)
    if "/" not in n and not n.endswith((".yaml", ".yml")):
        where = f"{relative_to}: base: " if relative_to is not None else ""
        raise ConfigError(f"{where}{n}: no such file ({p}) and no such preset; presets: "
                          f"{', '.join(x[:-5] for x in presets())}")
    return p                                   # read_text names what is wrong with it

def load_data(path, sources=None):
    """The mapping the config file at ``path`` stands for: its keys over its ``base:``'s, recursively
    (:func:`~piezo_rt.yamlio.overlay`), without ``base:``. ``path`` may name a preset (:func:`resolve`).

    Parameters
    ----------
    sources : list, optional
        Gets the files read, in order: the config, its base, the base's base, ...

    Raises
    ------
    ConfigError
        One line naming the file (and ``base:``): any error of :func:`~piezo_rt.yamlio.read_text` or
        :func:`~piezo_rt.yamlio.parse`, a ``base:`` that is not a non-empty string or names nothing, a
        cycle of bases, or a chain of more than :data:`MAX_BASE_CHAIN` files.
    """
    chain = [resolve(path)]
    layers = [parse(read_text(chain[0]), str(chain[0]))]
    while BASE_KEY in layers[-1]:
        where, base = chain[-1], layers[-1].pop(BASE_KEY)
        if not isinstance(base, str) or not base.strip():
            raise ConfigError(f"{where}: base: {_short(base)} is not allowed: must be a preset's name "
                              f"({', '.join(x[:-5] for x in presets())}) or a path relative to {where}")
        p = resolve(base, relative_to=where)
        if os.path.realpath(p) in [os.path.realpath(c) for c in chain]:
            raise ConfigError(f"{where}: base: {base}: a cycle of bases: {' -> '.join(map(str, chain + [p]))}")
        if len(chain) >= MAX_BASE_CHAIN:
            raise ConfigError(f"{where}: base: {base}: a chain of more than {MAX_BASE_CHAIN} configs is not "
                              "allowed")
        try:
            layers.append(parse(read_text(p), str(p)))
        except ConfigError as exc:
            raise ConfigError(f"{where}: base: {exc}") from None
        chain.append(p)
    merged = {}
    for layer in reversed(layers):
        merged = overlay(merged, layer)
    if sources is not None:
        sources.extend(chain)
    return merged

def load(path):
    """Load and validate a YAML config file (or a preset by name), its ``base:`` chain merged (:func:`load_data`).

    Raises
    ------
    ConfigError
        One line naming the file (or the key path) and what is wrong: a missing, unreadable, non-regular
        or oversized (> :data:`MAX_CONFIG_BYTES`, refused before reading) file, invalid UTF-8, NUL or
        control characters, invalid YAML, a duplicate key, several documents, an empty or non-mapping
        document, a bad ``base:``, or any invalid value.
    """
    return from_dict(load_data(path))

def replace(cfg, **dotted):
    """A copy of ``cfg`` with dotted keys replaced, validated: ``replace(cfg, **{"controller.rho2": 0.5})``."""
    data = to_dict(cfg)
    for key, value in dotted.items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"{key}: unknown key")
            node = node[part]
        if parts[-1] not in node:
            raise ConfigError(f"{key}: unknown key")
        node[parts[-1]] = value
    return from_dict(data)

def to_dict(cfg):
    """Plain nested dict of a config (lists for tuples), YAML/JSON serialisable."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out
