"""Configuration: YAML in, validated, typed and frozen dataclasses out.

Every parameter has a unit (in its name and in its metadata), a default and an
allowed range. Unknown keys are rejected. Every error is a :class:`ConfigError`
naming the key path, the bad value and what is allowed, e.g.::

    controller.rho2: -1.0 is not allowed: must be >= 0 (V)

``piezo-rt check CONFIG`` validates a file. The presets live in the
repository's ``configs/`` and are installed as the package ``piezo_rt.presets``
(:func:`preset_path`, :func:`default_config`; ``piezo-rt configs`` lists them).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import reprlib
import stat
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import yaml

from .errors import ConfigError  # noqa: F401 (re-exported: config errors are raised from here)

#: names the config accepts, each defined here once (the compiled code's integer codes derive from these)
LAW_NAMES = ("tracking_smc", "boundary_layer", "sgn", "pi", "open_loop")
REFERENCE_KINDS, RASTER_SHAPES = ("sine", "multisine", "step", "triangle", "file", "move", "raster"), ("triangle", "sawtooth")
HYSTERESIS_MODELS = ("none", "prandtl_ishlinskii", "bouc_wen")
OBSERVER_METHODS = ("bilinear", "foh", "zoh", "euler")
MAX_NOTCHES = 2

#: the package the presets are installed as (the repository's ``configs/``, mapped in pyproject.toml)
PRESETS_PACKAGE = "piezo_rt.presets"
#: the preset every command without a config uses
DEFAULT_PRESET = "sim.yaml"
#: a config file larger than this is refused before it is read (the presets are about 8 kB)
MAX_CONFIG_BYTES = 1 << 20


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


def _f(default, unit="", doc="", lo=None, hi=None, lo_open=False, hi_open=False, choices=None, required=False):
    """A config field with its unit, documentation and allowed range; ``required``: a file must state it."""
    meta = dict(unit=unit, doc=doc, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices,
                required=required)
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata=meta)
    if dataclasses.is_dataclass(default):
        return field(default_factory=lambda d=default: d, metadata=meta)
    return field(default=default, metadata=meta)


# ------------------------------------------------------------------ sections
@dataclass(frozen=True)
class DaqConfig:
    """The NI 6346 (or the simulated backend)."""

    # required: a file must state it (a default would silently run the simulator beside real hardware);
    # the default here serves only configs built in code
    backend: str = _f("sim", doc="sim (simulated stage) or daqmx (NI-DAQmx); required, never defaulted",
                      choices=("sim", "daqmx"), required=True)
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
class FeedforwardConfig:
    """Equivalent control from the reference: the command that would put the model stage on y_r (an extension).

    The model is the controller's own (``piezo-rt tune`` copies it from an
    identified ``stage:``): ``y = gain [w0 u + Σ w_i play_{r_i}(u)]`` with the
    command ``u`` in AO volts; the feedforward inverts it. Without operators it
    is ``u = y_r / gain``.
    """

    enabled: bool = _f(False, doc="add the feedforward command (paper: none)")
    gain_nm_per_v: float = _f(10000.0, "nm/V", "static gain of the stage, sensor nm per AO volt (identified: "
                              "piezo-rt identify, dc_gain_nm_per_v)", lo=0.0, lo_open=True, hi=1e7)
    preview_s: float = _f(0.0, "s", "the reference this far ahead drives the feedforward (the stage's and filters' "
                                    "delay; set by piezo-rt tune)", lo=0.0, hi=0.01)
    linear_weight: float = _f(1.0, "", "w0 of the model's hysteresis (Σ of all weights is 1)", lo=0.0, lo_open=True,
                              hi=1.0)
    thresholds_v: tuple = _f((), "V", "its play thresholds at the amplifier input (AO volts)", lo=0.0, hi=100.0)
    weights: tuple = _f((), "", "its play weights", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class ControllerConfig:
    """Sliding surface (eq. 19) and law (eq. 20 / 27), the product's tracking law on it, or the PI baseline."""

    law: str = _f("tracking_smc", doc="tracking_smc (eq. 27 + feedforward + integral action: the product), "
                                      "boundary_layer (eq. 27 exactly), sgn (eq. 20), pi (baseline), "
                                      "open_loop (the reference is the command in V: identification)",
                  choices=LAW_NAMES)
    time_unit_s: float = _f(1e-3, "s", "time unit τ of λ, δ, μ, ξ, ρ, ε (paper: not stated; NOTES §2)",
                            lo=1e-7, hi=10.0)
    r: int = _f(4, "", "relative degree (paper: 4)", lo=1, hi=8)
    lambdas: tuple = _f((12.0, 48.0, 64.0), "1/τ^k", "λ_(r-2) ... λ_0 (paper: 12, 48, 64 = (s+4)^3)")
    rho1: float = _f(0.0, "V/(nm/τ^(r-1))", "linear gain ρ1 (paper: 0)", lo=0.0, hi=1e6)
    rho2: float = _f(0.7, "V", "switching gain ρ2 (paper: 0.7)", lo=0.0, hi=20.0)
    eps: float = _f(10.0, "nm/τ^(r-1)", "boundary layer ε (paper: 10)", lo=0.0, lo_open=True, hi=1e15)
    ki_v_per_nm_s: float = _f(0.0, "V/(nm·s)", "integral action of tracking_smc, outside the saturating law "
                                               "(anti-windup on the output limits)", lo=0.0, hi=1e4)
    feedforward: FeedforwardConfig = _f(FeedforwardConfig(), doc="feedforward (tracking_smc and pi)")
    pi: PIGains = _f(PIGains(), doc="PI baseline gains")
    bump_time_s: float = _f(0.01, "s", "time constant over which an output step from a parameter change fades",
                            lo=0.0, hi=10.0)
    resume_time_s: float = _f(0.003, "s", "after missed samples, the command blends from the held value to the "
                                           "law's over this time constant", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class FiltersConfig:
    """Notch filters on the command (up to two), for the stage's resonance (an extension, as PI's E-727)."""

    notch_hz: tuple = _f((), "Hz", "centre frequencies (empty: no notch; set by piezo-rt tune from the identified "
                                   "resonance)", lo=1.0, hi=1e6)
    notch_depth_db: tuple = _f((), "dB", "attenuation at each centre", lo=0.0, lo_open=True, hi=80.0)
    notch_width_hz: tuple = _f((), "Hz", "width of each notch (between the -3 dB points of a deep one)",
                               lo=0.0, lo_open=True, hi=1e6)


@dataclass(frozen=True)
class ObserverConfig:
    """LTR observer (eqs. 16-17)."""

    delta: float = _f(1.0, "1/τ", "prescribed stability margin δ (paper: 1)", lo=0.0, hi=1e6)
    mu: float = _f(1.0, "", "μ of eq. 17 (paper: 1)", lo=0.0, lo_open=True, hi=1e12)
    xi: float = _f(1e7, "", "ξ of eq. 17 (paper: 1e7)", lo=0.0, lo_open=True, hi=1e20)
    alpha: float = _f(0.0, "(nm/τ^r)/V", "α = C A^(r-1) B of eq. 16; 0 drops the input term", lo=-1e15, hi=1e15)
    method: str = _f("bilinear", doc="discretisation (bilinear chosen by measurement, NOTES §2)",
                     choices=OBSERVER_METHODS)


@dataclass(frozen=True)
class ReferenceConfig:
    """Reference trajectory (eq. 25 by default)."""

    kind: str = _f("sine", doc="sine, multisine, step, triangle, file, move or raster (docs/motion.md)", choices=REFERENCE_KINDS)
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
    step_slewed: bool = _f(False, doc="kind step: move at slew_nm_s instead of jumping")
    raster_shape: str = _f("triangle", doc="kind raster: triangle or sawtooth lines (docs/motion.md)", choices=RASTER_SHAPES)
    raster_lines: int = _f(0, "lines", "kind raster: lines, then a hold (0: continuous)", lo=0, hi=10**9)
    raster_usable: float = _f(0.8, "", "kind raster: fraction of a line at constant speed (flag line)", lo=0.05, hi=0.98)


@dataclass(frozen=True)
class MotionConfig:
    """Moves (reference kind move, ``piezo-rt move``) and on target (docs/motion.md)."""

    max_speed_nm_s: float = _f(2e5, "nm/s", "top speed of a move (at most reference.slew_nm_s)", lo=0.0, lo_open=True, hi=1e9)
    max_accel_nm_s2: float = _f(5e8, "nm/s^2", "acceleration bound of moves and rasters", lo=0.0, lo_open=True, hi=1e13)
    on_target_nm: float = _f(10.0, "nm", "on target: |e| at most this (PI's settle window)", lo=0.0, lo_open=True, hi=1e6)
    settle_s: float = _f(0.01, "s", "on target: |e| within on_target_nm this long", lo=0.0, hi=100.0)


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
    max_error_nm: float = _f(10000.0, "nm", "following-error trip: |e| above this for max_error_s (servo off on "
                                            "motion error; 10 % of a 100 µm stroke)", lo=0.0, lo_open=True, hi=1e7)
    max_error_s: float = _f(0.005, "s", "how long the error may stay above max_error_nm", lo=0.0, hi=10.0)
    max_u_hf_rms_v: float = _f(0.1, "V", "oscillation trip: rms of the command above 1 kHz over u_hf_window_s "
                                         "(10 x the tuning's quiet-command bound)", lo=0.0, lo_open=True, hi=20.0)
    u_hf_window_s: float = _f(0.02, "s", "window of the command's high-frequency rms", lo=0.001, hi=10.0)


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

    model: str = _f("prandtl_ishlinskii", doc="prandtl_ishlinskii, bouc_wen or none", choices=HYSTERESIS_MODELS)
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
    extra_delay_samples: int = _f(0, "samples", "delay of the AO path beyond HWTSP's one sample (computation, "
                                                "filters)", lo=0, hi=8)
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
    ring_seconds: float = _f(4.0, "s", "telemetry ring capacity in seconds of samples (the limit-cycle verdict "
                             "of status needs two periods of the reference: 2 s at 1 Hz)", lo=0.01, hi=600.0)
    # 104 B per sample: 2.08 MB/s, 7.5 GB/h at 20 kHz. Sized for weeks unattended (docs/telemetry.md).
    telemetry_file_mb: float = _f(256.0, "MiB", "rotate telemetry files at this size (about 2 min at 20 kHz)",
                                  lo=1.0, hi=65536.0)
    telemetry_max_total_mb: float = _f(16384.0, "MiB", "most piezo-rt telemetry kept in telemetry_dir, oldest files "
                                       "deleted first (16 GiB: the last 2.3 h at 20 kHz); >= 2 files",
                                       lo=2.0, hi=1e7)
    telemetry_min_free_mb: float = _f(1024.0, "MiB", "stop writing telemetry below this free space on its file "
                                      "system; resume above it plus one file", lo=0.0, hi=1e7)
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
    stream_block_s: float = _f(0.02, "s", "a telemetry stream subscriber gets a block this often (docs/stream.md)",
                               lo=0.001, hi=1.0)
    stream_queue_blocks: int = _f(64, "blocks", "blocks queued per stream subscriber; a slower one loses the oldest "
                                  "and is told how many", lo=1, hi=10000)
    trip_capture_s: float = _f(0.5, "s", "each trip leaves the last this long before it (and the ramp to 0 V) in a "
                               "file of its own in telemetry_dir; at most ring_seconds; 0: no file", lo=0.0, hi=600.0)
    max_trajectory_samples: int = _f(262144, "samples", "longest trajectory loaded at run time (two banks of it "
                                     "are preallocated, 16 bytes per sample)", lo=1, hi=2 ** 24)


@dataclass(frozen=True)
class IdentifyConfig:
    """``piezo-rt identify``: open-loop excitation of the stage around an operating point (safe defaults)."""

    operating_point_v: float = _f(2.0, "V", "amplifier input around which the stage is measured", lo=-2.0, hi=12.0)
    amplitude_v: float = _f(0.05, "V", "rms of the multi-sine at the amplifier input", lo=0.0, lo_open=True, hi=2.0)
    f_min_hz: float = _f(5.0, "Hz", "lowest line (and line spacing) of the multi-sine", lo=0.5, hi=1000.0)
    f_max_fraction: float = _f(0.45, "", "highest line as a fraction of the sample rate", lo=0.01, hi=0.5, hi_open=True)
    lines: int = _f(100, "", "lines of the multi-sine (log-spaced)", lo=10, hi=2000)
    periods: int = _f(8, "", "measured periods of the multi-sine (one more is discarded)", lo=2, hi=1000)
    triangle_hz: float = _f(1.0, "Hz", "rate of the hysteresis triangles (paper: 1 Hz)", lo=0.01, hi=100.0)
    minor_span_nm: float = _f(625.0, "nm", "output span of the minor hysteresis loop (paper: 625 nm)",
                              lo=1.0, hi=1e6)
    large_min_v: float = _f(0.5, "V", "bottom of the large hysteresis loop", lo=-2.0, hi=12.0)
    large_max_v: float = _f(8.0, "V", "top of the large hysteresis loop (80 % of the stroke)", lo=-2.0, hi=12.0)
    creep_s: float = _f(2.0, "s", "hold at the operating point, for the creep", lo=0.2, hi=600.0)


@dataclass(frozen=True)
class IdentifiedConfig:
    """What ``piezo-rt identify`` measured, beside the stage model it fitted (data: the controller ignores it)."""

    freqs_hz: tuple = _f((), "Hz", "lines of the measured frequency response")
    magnitude_nm_per_v: tuple = _f((), "nm/V", "its magnitude, sensor nm per AO volt")
    phase_deg: tuple = _f((), "deg", "its phase", lo=-1e6, hi=1e6)
    coherence: tuple = _f((), "", "its coherence", lo=0.0, hi=1.0)
    operating_point_v: float = _f(0.0, "V", "where it was measured", lo=-20.0, hi=20.0)
    amplitude_v: float = _f(0.0, "V", "rms of the excitation", lo=0.0, hi=20.0)
    small_signal_gain_nm_per_v: float = _f(0.0, "nm/V", "the response's low-frequency gain at that amplitude",
                                           lo=0.0, hi=1e9)
    fit_error_db: float = _f(0.0, "dB", "rms of model against measurement where coherence >= 0.9", lo=0.0, hi=1e3)
    hysteresis_percent: float = _f(0.0, "%", "measured minor-loop width / span", lo=0.0, hi=100.0)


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
    motion: MotionConfig = _f(MotionConfig())
    filters: FiltersConfig = _f(FiltersConfig())
    safety: SafetyConfig = _f(SafetyConfig())
    stage: StageConfig = _f(StageConfig())
    daemon: DaemonConfig = _f(DaemonConfig())
    experiment: ExperimentConfig = _f(ExperimentConfig())
    identify: IdentifyConfig = _f(IdentifyConfig())
    identified: IdentifiedConfig = _f(IdentifiedConfig())

    @property
    def period_s(self):
        """Sample period, s."""
        return 1.0 / self.daq.sample_rate_hz


# ------------------------------------------------------------------ loading
_repr = reprlib.Repr()
_repr.maxlevel, _repr.maxlist, _repr.maxtuple, _repr.maxdict = 3, 8, 8, 4
_repr.maxstring, _repr.maxother, _repr.maxlong = 80, 80, 40


def _short(v):
    """``repr(v)``, cut to a readable length: an error message is one line, whatever the file holds."""
    return _repr.repr(v)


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


def _load_section(cls, data, path):
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: {_short(data)} is not allowed: must be a mapping of keys")
    hints = typing.get_type_hints(cls)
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


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e7`` and ``1.0e-4`` as floats (YAML 1.2), not strings, and refuses a key
    given twice in one mapping (plain YAML keeps the last), naming its key path and lines.

    Merge keys (``<<: *base``) are allowed: the mapping's own keys override the merged ones.
    """

    def __init__(self, stream):
        super().__init__(stream)
        self.key_paths = {}           # id(node) -> key path, filled top-down as mappings are constructed

    def construct_sequence(self, node, deep=False):
        base = self.key_paths.get(id(node), "")
        for i, child in enumerate(getattr(node, "value", ())):
            self.key_paths.setdefault(id(child), f"{base}[{i}]")
        return super().construct_sequence(node, deep=deep)

    def construct_mapping(self, node, deep=False):
        base = self.key_paths.get(id(node), "")
        first_line = {}
        for key_node, value_node in getattr(node, "value", ()):
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                seen = first_line.get(key)
            except TypeError:         # unhashable: SafeLoader names it below
                continue
            path = f"{base}.{key}" if base else str(key)
            line = key_node.start_mark.line + 1
            if seen is not None:
                raise ConfigError(f"line {line}: duplicate key {_short(path) if not path.isprintable() else path} "
                                  f"(first at line {seen}): a key may appear once")
            first_line[key] = line
            self.key_paths.setdefault(id(value_node), path)
        return super().construct_mapping(node, deep=deep)


    def construct_yaml_int(self, node):
        digits = sum(ch.isdigit() for ch in str(node.value))
        if digits > MAX_INT_DIGITS:
            path = self.key_paths.get(id(node), "a value")
            raise ConfigError(f"line {node.start_mark.line + 1}: {path}: an integer of {digits} digits is not "
                              f"allowed: at most {MAX_INT_DIGITS}")
        return super().construct_yaml_int(node)


#: an integer in a config has at most this many digits (Python refuses to convert more than 4300)
MAX_INT_DIGITS = 30
_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)

_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+][0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def _yaml_problem(exc):
    """One line of a YAML error: where (line, column) and what, without PyYAML's source snippet."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        context = exc.context or ""
        if exc.context and exc.context_mark and exc.problem_mark and exc.context_mark.line != exc.problem_mark.line:
            context += f" (from line {exc.context_mark.line + 1})"
        return where + "; ".join(p for p in (context, exc.problem) if p)
    if isinstance(exc, yaml.reader.ReaderError) and isinstance(exc.character, int):
        return f"character {exc.position + 1}: unacceptable character #x{exc.character:04x}: {exc.reason}"
    return " ".join(str(exc).split())


def parse_value(text):
    """A value given on the command line (``KEY=VALUE``), read as YAML like the config file; else the text."""
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError:
        return text


def _check_required(cls, data, path):
    """Keys marked ``required`` must be stated: a missing one is an error, never a default."""
    data = data if isinstance(data, dict) else {}
    hints = typing.get_type_hints(cls)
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
    hints = typing.get_type_hints(Config)
    if name not in hints or not dataclasses.is_dataclass(hints[name]):
        raise ConfigError(f"{name}: unknown section; sections: {', '.join(hints)}")
    sec = _load_section(hints[name], data, name)
    _check_required(hints[name], data, name)
    return sec


def read_text(path, errors="strict"):
    """The text of a config file, refused before reading if it is not a regular file of at most
    :data:`MAX_CONFIG_BYTES`; ``errors`` as for ``bytes.decode`` (``"strict"``: invalid UTF-8 is an error).

    Raises
    ------
    ConfigError
        Naming the file and what is wrong, in one line.
    """
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{path}: cannot read config: not a regular file")
        if st.st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: {st.st_size} bytes is too large for a config: at most "
                              f"{MAX_CONFIG_BYTES} bytes (1 MiB)")
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from None
    if len(raw) > MAX_CONFIG_BYTES:               # it grew after the stat
        raise ConfigError(f"{path}: too large for a config: at most {MAX_CONFIG_BYTES} bytes (1 MiB)")
    try:
        return raw.decode("utf-8", errors=errors)
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ConfigError(f"{path}: not UTF-8 text: byte 0x{raw[exc.start]:02x} at line {line} "
                          f"(offset {exc.start}): save the file as UTF-8") from None


def parse(text, name="config"):
    """The one YAML document of a config's text, parsed with the strict loader (no validation).

    Raises
    ------
    ConfigError
        Naming ``name`` and the line: invalid YAML, a duplicate key, more than one document, an
        empty document (nothing but comments), or a document that is not a mapping of sections.
    """
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        data = None if node is None else loader.construct_document(node)
    except yaml.composer.ComposerError as exc:
        if exc.problem == "but found another document":
            raise ConfigError(f"{name}: line {exc.problem_mark.line + 1}: a second YAML document ('---'): "
                              "a config is one document") from None
        raise ConfigError(f"{name}: invalid YAML: {_yaml_problem(exc)}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{name}: invalid YAML: {_yaml_problem(exc)}") from None
    except ConfigError as exc:
        raise ConfigError(f"{name}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{name}: invalid config: nested too deeply to read") from None
    finally:
        loader.dispose()
    if data is None:
        raise ConfigError(f"{name}: empty config (no settings, only comments or nothing): "
                          "it must state at least daq.backend (sim or daqmx)")
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: the document is a {type(data).__name__} ({_short(data)}), "
                          "not a mapping of sections (daq:, controller:, ...)")
    return data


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


def flatten(data, prefix=""):
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``: the dotted keys of a nested mapping."""
    out = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def load(path):
    """Load and validate a YAML config file.

    Raises
    ------
    ConfigError
        One line naming the file (or the key path) and what is wrong: a missing, unreadable, non-regular
        or oversized (> :data:`MAX_CONFIG_BYTES`, refused before reading) file, invalid UTF-8, invalid
        YAML, a duplicate key, several documents, an empty or non-mapping document, or any invalid value.
    """
    return from_dict(parse(read_text(path), str(path)))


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
