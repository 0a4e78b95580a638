"""Configuration: YAML in, validated, typed and frozen dataclasses out.

Every parameter has a unit (in its name and in its metadata), a default and an
allowed range. Unknown keys are rejected. Every error is a :class:`ConfigError`
naming the key path, the bad value and what is allowed, e.g.::

    controller.rho2: -1.0 is not allowed: must be >= 0 (V)

``piezo-rt check CONFIG`` validates a file; ``configs/`` holds the presets.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .errors import ConfigError  # noqa: F401 (re-exported: config errors are raised from here)

#: the presets (``configs/``) and the default one
PRESETS_DIR = Path(__file__).resolve().parent.parent / "configs"
DEFAULT_CONFIG = PRESETS_DIR / "sim.yaml"


def _f(default, unit="", doc="", lo=None, hi=None, lo_open=False, hi_open=False, choices=None):
    """A config field with its unit, documentation and allowed range."""
    meta = dict(unit=unit, doc=doc, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices)
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata=meta)
    if dataclasses.is_dataclass(default):
        return field(default_factory=lambda d=default: d, metadata=meta)
    return field(default=default, metadata=meta)


# ------------------------------------------------------------------ sections
@dataclass(frozen=True)
class DaqConfig:
    """The NI 6346 (or the simulated backend)."""

    backend: str = _f("sim", doc="sim (simulated stage) or daqmx (NI-DAQmx)", choices=("sim", "daqmx"))
    clock: str = _f("virtual", doc="sim backend pacing: virtual (as fast as possible) or realtime",
                    choices=("virtual", "realtime"))
    sample_rate_hz: float = _f(20000.0, "Hz", "loop rate, the AI sample clock (assumed: PI E-727 servo rate)",
                               lo=100.0, hi=500000.0)
    device: str = _f("Dev1", doc="NI-DAQmx device name")
    product_type: str = _f("PCIe-6346", doc="expected product type (paper: PCI-6346)")
    ai_channel: str = _f("Dev1/ai0", doc="E-509 sensor monitor input")
    ai_terminal: str = _f("DIFF", doc="AI terminal configuration", choices=("DIFF", "RSE", "NRSE", "PSEUDO_DIFF"))
    ai_min_v: float = _f(-10.0, "V", "AI range low (NI 6346: ±10 V)", lo=-10.0, hi=10.0)
    ai_max_v: float = _f(10.0, "V", "AI range high", lo=-10.0, hi=10.0)
    ai_bits: int = _f(16, "bit", "AI resolution (NI 6346: 16 bit)", lo=0, hi=24)
    ao_channel: str = _f("Dev1/ao0", doc="E-503 amplifier input")
    ao_min_v: float = _f(-10.0, "V", "AO range low", lo=-10.0, hi=10.0)
    ao_max_v: float = _f(10.0, "V", "AO range high", lo=-10.0, hi=10.0)
    ao_bits: int = _f(16, "bit", "AO resolution (assumed 16 bit)", lo=0, hi=24)
    convert_late_errors_to_warnings: bool = _f(True, doc="DAQmx RealTime ConvLateErrorsToWarnings")
    wait_mode: str = _f("wait_for_interrupt", doc="DAQmx WaitForNextSampClkWaitMode (value set WaitMode3)",
                        choices=("wait_for_interrupt", "poll"))
    warmup_iterations: int = _f(100, "samples", "DAQmx NumOfWarmupIters", lo=0, hi=100000)
    timeout_s: float = _f(1.0, "s", "wait-for-clock timeout", lo=0.0, lo_open=True, hi=60.0)


@dataclass(frozen=True)
class SensorCalibration:
    """Controller-side E-509 calibration: the one place volts become nanometres."""

    nm_per_v: float = _f(10000.0, "nm/V", "E-509 output scale (assumed: 0-10 V over 100 µm)",
                         lo=0.0, lo_open=True, hi=1e7)
    offset_nm: float = _f(0.0, "nm", "position at 0 V", lo=-1e6, hi=1e6)


@dataclass(frozen=True)
class PIGains:
    """PI baseline ``u = -(K_P e + K_I ∫e dt)``."""

    kp_v_per_nm: float = _f(0.0, "V/nm", "proportional gain", lo=0.0, hi=1.0)
    ki_v_per_nm_s: float = _f(0.0, "V/(nm·s)", "integral gain", lo=0.0, hi=1e4)


@dataclass(frozen=True)
class ControllerConfig:
    """Sliding surface (eq. 19) and law (eq. 20 / 27), or the PI baseline."""

    law: str = _f("boundary_layer", doc="boundary_layer (eq. 27), sgn (eq. 20) or pi",
                  choices=("boundary_layer", "sgn", "pi"))
    time_unit_s: float = _f(1e-3, "s", "time unit τ of λ, δ, μ, ξ, ρ, ε (paper: not stated; NOTES §2)",
                            lo=1e-7, hi=10.0)
    r: int = _f(4, "", "relative degree (paper: 4)", lo=1, hi=8)
    lambdas: tuple = _f((12.0, 48.0, 64.0), "1/τ^k", "λ_(r-2) ... λ_0 (paper: 12, 48, 64 = (s+4)^3)")
    lambda_i: float = _f(0.0, "1/τ^r", "integral sliding surface σ̂ + λ_I ∫e dt (an extension; paper: 0, none)",
                         lo=0.0, hi=1e12)
    rho1: float = _f(0.0, "V/(nm/τ^(r-1))", "linear gain ρ1 (paper: 0)", lo=0.0, hi=1e6)
    rho2: float = _f(0.7, "V", "switching gain ρ2 (paper: 0.7)", lo=0.0, hi=20.0)
    eps: float = _f(10.0, "nm/τ^(r-1)", "boundary layer ε (paper: 10)", lo=0.0, lo_open=True, hi=1e15)
    pi: PIGains = _f(PIGains(), doc="PI baseline gains")
    bump_time_s: float = _f(0.01, "s", "time constant over which an output step from a parameter change fades",
                            lo=0.0, hi=10.0)


@dataclass(frozen=True)
class ObserverConfig:
    """LTR observer (eqs. 16-17)."""

    delta: float = _f(1.0, "1/τ", "prescribed stability margin δ (paper: 1)", lo=0.0, hi=1e6)
    mu: float = _f(1.0, "", "μ of eq. 17 (paper: 1)", lo=0.0, lo_open=True, hi=1e12)
    xi: float = _f(1e7, "", "ξ of eq. 17 (paper: 1e7)", lo=0.0, lo_open=True, hi=1e20)
    alpha: float = _f(0.0, "(nm/τ^r)/V", "α = C A^(r-1) B of eq. 16; 0 drops the input term", lo=-1e15, hi=1e15)
    method: str = _f("bilinear", doc="discretisation (bilinear chosen by measurement, NOTES §2)",
                     choices=("bilinear", "foh", "zoh", "euler"))


@dataclass(frozen=True)
class ReferenceConfig:
    """Reference trajectory (eq. 25 by default)."""

    kind: str = _f("sine", doc="sine, multisine, step, triangle or file",
                   choices=("sine", "multisine", "step", "triangle", "file"))
    offset_nm: float = _f(312.5, "nm", "offset (eq. 25: 312.5)", lo=-1e6, hi=1e6)
    amplitude_nm: float = _f(312.5, "nm", "amplitude of each component (eq. 25: 312.5)", lo=-1e6, hi=1e6)
    freqs_hz: tuple = _f((1.0,), "Hz", "frequency; several for a multi-sine (paper: 1, 10, 50, 100)",
                         lo=0.0, hi=250000.0, hi_open=True)
    phase_rad: float = _f(1.5 * math.pi, "rad", "phase at t = 0 (eq. 25: 1.5π)", lo=-1e3, hi=1e3)
    step_time_s: float = _f(0.0, "s", "time of the step (kind step)", lo=0.0, hi=1e6)
    file: str = _f("", doc="samples file (kind file): one value per line, scaled by amplitude_nm")
    file_rate_hz: float = _f(0.0, "Hz", "rate of the file's samples", lo=0.0, hi=1e7)
    slew_nm_s: float = _f(1e6, "nm/s", "rate at which amplitude/offset changes are applied (bumpless)",
                          lo=0.0, lo_open=True, hi=1e12)


@dataclass(frozen=True)
class SafetyConfig:
    """Safety chain between the law and the amplifier."""

    u_min_v: float = _f(-1.0, "V", "lowest amplifier input (E-503 accepts -2 V)", lo=-2.0, hi=12.0)
    u_max_v: float = _f(10.0, "V", "highest amplifier input (E-503 accepts 12 V; AO ±10 V)", lo=-2.0, hi=12.0)
    slew_v_per_s: float = _f(2000.0, "V/s", "slew-rate limit of the amplifier input", lo=0.0, lo_open=True, hi=1e8)
    sensor_min_v: float = _f(-1.0, "V", "trip below this sensor voltage", lo=-10.0, hi=10.0)
    sensor_max_v: float = _f(9.99, "V", "trip above this sensor voltage (AI clips at 10 V)", lo=-10.0, hi=10.0)
    max_late_in_row: int = _f(10, "samples", "trip after this many late/missed samples in a row", lo=1, hi=10**9)
    max_late_per_s: int = _f(2000, "samples", "trip after this many late/missed samples in one second",
                             lo=1, hi=10**9)
    ramp_down_s: float = _f(0.05, "s", "time to ramp the output to 0 V on every exit", lo=0.0, hi=10.0)


@dataclass(frozen=True)
class AmplifierConfig:
    """E-503 piezo amplifier (simulated)."""

    gain: float = _f(10.0, "V/V", "voltage gain (PI: 10)", lo=0.0, lo_open=True, hi=1000.0)
    output_min_v: float = _f(-20.0, "V", "output clamp low (PI: -20 V)", lo=-1000.0, hi=1000.0)
    output_max_v: float = _f(120.0, "V", "output clamp high (PI: 120 V)", lo=-1000.0, hi=1000.0)
    bandwidth_hz: float = _f(3000.0, "Hz", "small-signal bandwidth into the piezo (assumed)",
                             lo=0.0, lo_open=True, hi=1e6)


@dataclass(frozen=True)
class HysteresisConfig:
    """Piezo hysteresis: Prandtl-Ishlinskii play operators or Bouc-Wen."""

    model: str = _f("prandtl_ishlinskii", doc="prandtl_ishlinskii, bouc_wen or none",
                    choices=("prandtl_ishlinskii", "bouc_wen", "none"))
    linear_weight: float = _f(0.5, "", "weight of the threshold-0 (linear) operator", lo=0.0, hi=10.0)
    thresholds_v: tuple = _f((0.1, 0.5, 2.0, 6.0, 15.0, 30.0), "V", "play thresholds at the piezo (assumed)")
    weights: tuple = _f((0.06, 0.06, 0.08, 0.1, 0.1, 0.1), "", "play weights (assumed)")
    rate_s_per_v: float = _f(0.0, "s/V", "thresholds grow as r(1 + β|dv/dt|) (rate dependence)", lo=0.0, hi=1.0)
    bw_a: float = _f(0.40648, "", "Bouc-Wen A (Flores & Rakotondrabe 2023)", lo=0.0, hi=100.0)
    bw_b: float = _f(0.00833, "1/V", "Bouc-Wen B", lo=0.0, hi=100.0)
    bw_gamma: float = _f(0.00833, "1/V", "Bouc-Wen Γ", lo=-100.0, hi=100.0)
    bw_dp: float = _f(1.0773, "", "Bouc-Wen d_p", lo=0.0, lo_open=True, hi=100.0)


@dataclass(frozen=True)
class CreepConfig:
    """Piezo creep ΔL(t) ≈ ΔL(0.1 s)[1 + γ log10(t / 0.1 s)] (PI tutorial)."""

    gamma: float = _f(0.01, "per decade", "creep factor γ (PI: 0.01-0.02)", lo=0.0, hi=0.1)
    time_constants_s: tuple = _f((0.1, 1.0, 10.0, 100.0), "s", "one lag per decade")


@dataclass(frozen=True)
class PiezoConfig:
    nm_per_v: float = _f(1000.0, "nm/V", "stroke per piezo volt (estimate: 100 µm at 100 V)",
                         lo=0.0, lo_open=True, hi=1e6)
    hysteresis: HysteresisConfig = _f(HysteresisConfig())
    creep: CreepConfig = _f(CreepConfig())


@dataclass(frozen=True)
class MechanicsConfig:
    resonance_hz: float = _f(700.0, "Hz", "first resonance (assumed, NOTES §3: 0.5-1 kHz)",
                             lo=0.0, lo_open=True, hi=1e6)
    damping_ratio: float = _f(0.05, "", "damping ratio of the flexure (assumed)", lo=0.0, lo_open=True, hi=10.0)


@dataclass(frozen=True)
class StageSensorConfig:
    """E-509 sensor module as simulated (the truth, not the calibration)."""

    nm_per_v: float = _f(10000.0, "nm/V", "E-509 output scale (assumed: 0-10 V over 100 µm)",
                         lo=0.0, lo_open=True, hi=1e7)
    offset_v: float = _f(0.0, "V", "output at 0 nm", lo=-10.0, hi=10.0)
    bandwidth_hz: float = _f(5000.0, "Hz", "sensor bandwidth (assumed)", lo=0.0, lo_open=True, hi=1e6)
    noise_nm_rms: float = _f(2.0, "nm", "white noise at the sample rate (issue: >= 2 nm)", lo=0.0, hi=1e5)


@dataclass(frozen=True)
class StageConfig:
    """The simulated rig (used by the sim backend and the fake driver)."""

    substeps: int = _f(2, "", "integration steps per sample", lo=1, hi=64)
    seed: int = _f(1, "", "noise seed", lo=0, hi=2**31 - 1)
    amplifier: AmplifierConfig = _f(AmplifierConfig())
    piezo: PiezoConfig = _f(PiezoConfig())
    mechanics: MechanicsConfig = _f(MechanicsConfig())
    sensor: StageSensorConfig = _f(StageSensorConfig())


@dataclass(frozen=True)
class DaemonConfig:
    """The daemon process: socket, lock, telemetry, real-time setup."""

    socket_path: str = _f("", doc="control socket; empty: <runtime dir>/control.sock ($XDG_RUNTIME_DIR/piezo-rt, "
                          "root: /run/piezo-rt; piezo_rt.paths)")
    lock_dir: str = _f("", doc="directory of the per-device lock file; empty: the runtime dir")
    telemetry_dir: str = _f("", doc="where telemetry files go; empty: <state dir>/telemetry ($XDG_STATE_HOME/piezo-rt, "
                            "root: /var/lib/piezo-rt)")
    telemetry: bool = _f(True, doc="record every sample")
    flush_interval_s: float = _f(0.2, "s", "telemetry flush interval (a SIGKILL loses at most this)",
                                 lo=0.001, hi=60.0)
    ring_seconds: float = _f(2.0, "s", "telemetry ring capacity in seconds of samples", lo=0.01, hi=600.0)
    metrics_window_s: float = _f(1.0, "s", "window of e_rms and latency statistics", lo=0.001, hi=600.0)
    rt_priority: int = _f(0, "", "SCHED_FIFO priority of the loop thread (0: leave it; 1-49)", lo=0, hi=49)
    cpu: int = _f(-1, "", "CPU to pin the loop thread to (-1: leave it)", lo=-1, hi=4095)
    lock_memory: bool = _f(True, doc="mlockall(MCL_CURRENT|MCL_FUTURE)")
    allowed_uids: tuple = _f((), doc="uids allowed on the control socket besides root and our own; the CLI also "
                             "believes a daemon running as one of them")
    allowed_users: tuple[str, ...] = _f((), doc="user names, as allowed_uids (resolved when the daemon starts), e.g. "
                                        "the service account piezo-rt")
    allowed_gids: tuple = _f((), doc="gids allowed on the control socket")
    allowed_groups: tuple[str, ...] = _f((), doc="group names allowed on the control socket (resolved when the daemon "
                                         "starts); the first one (else the first allowed_gids) is the socket's group")
    max_clients: int = _f(16, "connections", "control connections at once; one more is refused with a one-line error",
                          lo=1, hi=1024)
    client_idle_timeout_s: float = _f(10.0, "s", "a control connection with no request in progress for this long is "
                                      "closed", lo=0.01, hi=3600.0)
    request_timeout_s: float = _f(10.0, "s", "a request still waiting for the handler after this long is answered "
                                  "busy (above the slowest call: set waits up to 5 s for the loop)", lo=0.01, hi=600.0)
    max_requests_per_s: float = _f(50.0, "1/s", "requests per control connection per second (token bucket, burst "
                                   "as many); more are answered with an error", lo=1.0, hi=100000.0)


@dataclass(frozen=True)
class ExperimentConfig:
    """Offline experiments (``piezo-rt experiment``)."""

    settle_s: float = _f(1.0, "s", "discarded transient before the e_rms window", lo=0.0, hi=100.0)
    window_s: float = _f(2.0, "s", "steady-state e_rms window after settle_s (whole periods of 1-100 Hz)",
                         lo=0.01, hi=1000.0)
    derivatives_band_hz: float = _f(10.0, "Hz", "band of the true derivatives in the derivatives experiment "
                                    "(the paper's low-pass differentiator band, q/2π = 10 Hz)", lo=1.0, hi=10000.0)
    derivatives_xi: float = _f(1e7, "", "ξ of the observer of the derivatives experiment (paper: 1e7)",
                               lo=0.0, lo_open=True, hi=1e20)
    derivatives_time_unit_s: float = _f(0.3, "s", "observer time unit of the derivatives experiment (NOTES §2)",
                                        lo=1e-6, hi=100.0)


@dataclass(frozen=True)
class Config:
    """The whole configuration."""

    daq: DaqConfig = _f(DaqConfig())
    sensor: SensorCalibration = _f(SensorCalibration())
    controller: ControllerConfig = _f(ControllerConfig())
    observer: ObserverConfig = _f(ObserverConfig())
    reference: ReferenceConfig = _f(ReferenceConfig())
    safety: SafetyConfig = _f(SafetyConfig())
    stage: StageConfig = _f(StageConfig())
    daemon: DaemonConfig = _f(DaemonConfig())
    experiment: ExperimentConfig = _f(ExperimentConfig())

    @property
    def period_s(self):
        """Sample period, s."""
        return 1.0 / self.daq.sample_rate_hz


# ------------------------------------------------------------------ loading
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
        raise ConfigError(f"{path}: {v!r} is not allowed: must be {kind}{unit}")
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
    if dataclasses.is_dataclass(typ):
        return _load_section(typ, v, path)
    if typ is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{path}: {v!r} is not allowed: must be true or false")
        return v
    if typ is str:
        if not isinstance(v, str):
            raise ConfigError(f"{path}: {v!r} is not allowed: must be a string")
        if meta.get("choices") and v not in meta["choices"]:
            raise ConfigError(f"{path}: {v!r} is not allowed: must be {_describe_rule(meta)}")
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
            raise ConfigError(f"{path}: {v!r} is not allowed: must be a list of numbers")
        return tuple(_check_number(f"{path}[{i}]", x, meta, float) for i, x in enumerate(v))
    raise TypeError(typ)  # pragma: no cover


def _load_section(cls, data, path):
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: {data!r} is not allowed: must be a mapping of keys")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(map(str, data)) - set(fields))
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(f"{where}{unknown[0]}: unknown key; allowed keys: {', '.join(fields)}")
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
    if len(c.lambdas) != c.r - 1:
        raise ConfigError(f"controller.lambdas: {list(c.lambdas)} is not allowed: must have r - 1 = {c.r - 1} "
                          "entries (λ_(r-2) ... λ_0)")
    if c.r > 1:
        import numpy as np
        roots = np.roots([1.0, *c.lambdas])
        if np.any(roots.real >= 0):
            raise ConfigError(f"controller.lambdas: {list(c.lambdas)} is not allowed: the surface polynomial "
                              f"must be Hurwitz (roots {np.round(roots, 4).tolist()})")
    r = cfg.reference
    if r.kind in ("sine", "multisine", "triangle") and not r.freqs_hz:
        raise ConfigError("reference.freqs_hz: [] is not allowed: needs at least one frequency")
    if len(r.freqs_hz) > 8:
        raise ConfigError(f"reference.freqs_hz: {list(r.freqs_hz)} is not allowed: at most 8 frequencies")
    for i, f in enumerate(r.freqs_hz):
        if not (0 <= f < d.sample_rate_hz / 2):
            raise ConfigError(f"reference.freqs_hz[{i}]: {f} is not allowed: must be in [0, "
                              f"{d.sample_rate_hz / 2:g}) Hz (below Nyquist of daq.sample_rate_hz)")
    if r.kind == "file":
        if not r.file:
            raise ConfigError("reference.file: '' is not allowed: kind file needs a samples file")
        if r.file_rate_hz <= 0:
            raise ConfigError(f"reference.file_rate_hz: {r.file_rate_hz} is not allowed: must be > 0 Hz for kind file")
    h = cfg.stage.piezo.hysteresis
    if len(h.thresholds_v) != len(h.weights):
        raise ConfigError(f"stage.piezo.hysteresis.weights: {len(h.weights)} entries is not allowed: must match "
                          f"thresholds_v ({len(h.thresholds_v)} entries)")
    if len(h.thresholds_v) > 16:
        raise ConfigError("stage.piezo.hysteresis.thresholds_v: at most 16 operators")
    if any(t < 0 for t in h.thresholds_v):
        raise ConfigError(f"stage.piezo.hysteresis.thresholds_v: {list(h.thresholds_v)} is not allowed: must be >= 0 V")
    if any(w < 0 for w in h.weights):
        raise ConfigError(f"stage.piezo.hysteresis.weights: {list(h.weights)} is not allowed: must be >= 0")
    cr = cfg.stage.piezo.creep
    if len(cr.time_constants_s) > 4 or any(t <= 0 for t in cr.time_constants_s):
        raise ConfigError(f"stage.piezo.creep.time_constants_s: {list(cr.time_constants_s)} is not allowed: "
                          "at most 4 values, each > 0 s")
    a = cfg.stage.amplifier
    if a.output_min_v >= a.output_max_v:
        raise ConfigError(f"stage.amplifier.output_min_v: {a.output_min_v} is not allowed: must be < output_max_v")
    for i, uid in enumerate(cfg.daemon.allowed_uids):
        if uid < 0 or not float(uid).is_integer():
            raise ConfigError(f"daemon.allowed_uids[{i}]: {uid} is not allowed: must be an integer >= 0")
    for i, gid in enumerate(cfg.daemon.allowed_gids):
        if gid < 0 or not float(gid).is_integer():
            raise ConfigError(f"daemon.allowed_gids[{i}]: {gid} is not allowed: must be an integer >= 0")


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e7`` and ``1.0e-4`` as floats (YAML 1.2), not strings."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+][0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def parse_value(text):
    """A value given on the command line (``KEY=VALUE``), read as YAML like the config file; else the text."""
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError:
        return text


def from_dict(data):
    """Validate a mapping (as parsed from YAML) into a frozen :class:`Config`."""
    cfg = _load_section(Config, data, "")
    _cross_checks(cfg)
    return cfg


def load(path):
    """Load and validate a YAML config file.

    Raises
    ------
    ConfigError
        On a missing file, invalid YAML, or any invalid value.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from None
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from None
    return from_dict(data)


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
