"""The configuration's sections: one frozen dataclass per YAML section, every field with its unit, default,
documentation and allowed range (:func:`_f`), and the names the config accepts.

:mod:`piezo_rt.config` loads, validates and re-exports them; this module holds only the schema.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field

#: names the config accepts, each defined here once (the compiled code's integer codes derive from these)
LAW_NAMES = ("tracking_smc", "boundary_layer", "sgn", "pi", "open_loop")
REFERENCE_KINDS = ("sine", "multisine", "step", "triangle", "file", "move", "raster")
RASTER_SHAPES = ("triangle", "sawtooth")
TRIGGER_EVENTS = ("line_start", "pixel", "on_target")     #: daq.trigger.events: when a trigger pulse starts
HYSTERESIS_MODELS = ("none", "prandtl_ishlinskii", "bouc_wen")
OBSERVER_METHODS = ("bilinear", "foh", "zoh", "euler")
MAX_NOTCHES = 2


def _f(default, unit="", doc="", lo=None, hi=None, lo_open=False, hi_open=False, choices=None, required=False,
       nullable=False):
    """A config field with its unit, documentation and allowed range; ``required``: a file must state it."""
    meta = dict(unit=unit, doc=doc, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices,
                required=required, nullable=nullable)
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata=meta)
    if dataclasses.is_dataclass(default):
        return field(default_factory=lambda d=default: d, metadata=meta)
    return field(default=default, metadata=meta)


def bouc_wen_peak_slope(a, b, g):
    """The largest slope ``dh/du`` a Bouc-Wen ``dh = a du - b |du| h - g du |h|`` reaches from rest (inf: unbounded).

    ``|h|`` stays below ``a / (b + g)`` when ``b + g > 0``; the slope is ``a - b h sgn(du) - g |h|``, at most
    ``a max(1, 2b / (b + g))`` (just after a reversal). ``y = u - h`` is monotone, so invertible, when it is < 1.
    """
    if b == 0.0 and g == 0.0:
        return a
    if b + g <= 0.0:
        return math.inf
    return a * max(1.0, 2.0 * b / (b + g))


# ------------------------------------------------------------------ sections
_HZ_OR_NULL = dict(lo=0.0, lo_open=True, hi=1e6, nullable=True)     #: a frequency, or null: the thing is absent
@dataclass(frozen=True)
class TriggerConfig:
    """A digital output pulsed on the sample clock for a detector (docs/motion.md#trigger-lines)."""

    line: str = _f("", doc="DO line pulsed in the hardware-timed loop, <device>/port<N>/line<M> (X Series: port0 is "
                   "the hardware-timed port), e.g. Dev1/port0/line0; checked against the device's DO lines at start; "
                   "'' for none")
    events: tuple[str, ...] = _f(("line_start",), doc="events that start a pulse: line_start (a raster line's usable "
                             "part begins), pixel (every pixel_samples inside it), on_target (the stage comes on "
                             "target, motion.on_target_nm for motion.settle_s)")
    pixel_samples: int = _f(0, "samples", "with events: pixel, a pulse every this many samples inside a line, "
                            "the first at its start (0: none)", lo=0, hi=10**9)
    pulse_samples: int = _f(1, "samples", "width of a pulse; with pixel, less than pixel_samples", lo=1, hi=10**6)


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
    trigger: TriggerConfig = _f(TriggerConfig())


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
    identified ``stage:``), with the command ``u`` in AO volts; the feedforward
    inverts it (docs/tuning.md#the-feedforwards-inverse). ``model``:
    ``prandtl_ishlinskii``: ``y = gain [w0 u + Σ w_i play_{r_i}(u)]`` (without
    operators ``u = y_r / gain``); ``bouc_wen``: ``y = gain (u - h)``,
    ``dh = a du - b |du| h - γ du |h|``, compensated online; ``none``: ``u = y_r / gain``.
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
    model: str = _f("prandtl_ishlinskii", doc="the model's hysteresis the feedforward inverts: prandtl_ishlinskii "
                                              "(thresholds_v, weights), bouc_wen (bw_a, bw_b, bw_gamma) or none",
                    choices=HYSTERESIS_MODELS)
    bw_a: float = _f(0.0, "", "Bouc-Wen a = A/d_p of the model (model bouc_wen): the hysteretic share of the slope",
                     lo=0.0, hi=1.0, hi_open=True)
    bw_b: float = _f(0.0, "1/V", "Bouc-Wen B at the amplifier input (the piezo's B x amplifier gain)", lo=0.0,
                     hi=1e4)
    bw_gamma: float = _f(0.0, "1/V", "Bouc-Wen Γ at the amplifier input (the piezo's Γ x amplifier gain)",
                         lo=-1e4, hi=1e4)


@dataclass(frozen=True)
class LearningConfig:
    """Learned feedforward for periodic references (docs/learning.md): a period's command correction, learned."""
    enabled: bool = _f(False, doc="learn the periodic error (piezo_rt.runtime.learning_design)")
    gain: float = _f(0.5, "", "learning gain α of L = α G⁻¹", lo=0.0, lo_open=True, hi=2.0)
    cutoff_hz: float = _f(1500.0, "Hz", "-3 dB frequency of the zero-phase Q filter", lo=1.0, hi=1e5)
    periods: int = _f(1, "", "periods of error averaged into one update", lo=1, hi=100)
    bound_fraction: float = _f(0.1, "", "table bound: fraction of u_max_v - u_min_v", lo=0.0, lo_open=True, hi=1.0)


@dataclass(frozen=True)
class ControllerConfig:
    """Sliding surface (eq. 19) and law (eq. 20 / 27), the product's tracking law on it, or the PI baseline."""

    law: str = _f("tracking_smc", doc="tracking_smc (eq. 27 + feedforward + integral action: the product), "
                                      "boundary_layer (eq. 27 exactly), sgn (eq. 20), pi (baseline), "
                                      "open_loop (the reference is the command in V: identification)",
                  choices=LAW_NAMES)
    time_unit_s: float = _f(1e-3, "s",
                            "time unit τ of λ, δ, μ, ξ, ρ, ε (paper: not stated; docs/background.md#time-unit)",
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
    learning: LearningConfig = _f(LearningConfig(), doc="learned feedforward for periodic references")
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
    method: str = _f("bilinear",
                     doc="discretisation (bilinear chosen by measurement, docs/background.md#discretisation)",
                     choices=OBSERVER_METHODS)


@dataclass(frozen=True)
class ReferenceConfig:
    """Reference trajectory (eq. 25 by default)."""

    kind: str = _f("sine", doc="sine, multisine, step, triangle, file, move or raster (docs/motion.md)",
                   choices=REFERENCE_KINDS)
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
    raster_shape: str = _f("triangle", doc="kind raster: triangle or sawtooth lines (docs/motion.md)",
                           choices=RASTER_SHAPES)
    raster_lines: int = _f(0, "lines", "kind raster: lines, then a hold (0: continuous)", lo=0, hi=10**9)
    raster_usable: float = _f(0.8, "", "kind raster: fraction of a line at constant speed (flag line)", lo=0.05,
                              hi=0.98)


@dataclass(frozen=True)
class MotionConfig:
    """Moves (reference kind move, ``piezo-rt move``) and on target (docs/motion.md)."""

    max_speed_nm_s: float = _f(2e5, "nm/s", "top speed of a move (at most reference.slew_nm_s)", lo=0.0,
                               lo_open=True, hi=1e9)
    max_accel_nm_s2: float = _f(5e8, "nm/s^2", "acceleration bound of moves and rasters", lo=0.0, lo_open=True,
                                hi=1e13)
    on_target_nm: float = _f(10.0, "nm", "on target: |e| at most this (PI's settle window)", lo=0.0, lo_open=True,
                             hi=1e6)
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
    max_error_s: float = _f(0.005, "s", "how long the envelope of |e| (its peaks held 5 ms) may stay above "
                                        "max_error_nm", lo=0.0, hi=10.0)
    max_u_hf_rms_v: float = _f(0.1, "V", "oscillation trip: rms of the command above 1 kHz over u_hf_window_s "
                                         "(10 x the tuning's quiet-command bound)", lo=0.0, lo_open=True, hi=20.0)
    u_hf_window_s: float = _f(0.02, "s", "window of the command's and the error's high-frequency rms", lo=0.001,
                              hi=10.0)
    max_e_hf_rms_nm: float = _f(500.0, "nm", "oscillation trip: rms over u_hf_window_s of the error above 100 Hz "
                                "beyond what 4 x the reference's content there explains", lo=0.0, lo_open=True, hi=1e7)
    max_chatter_s: float = _f(0.0, "s", "chatter trip: the command's rms above 1 kHz over half max_u_hf_rms_v for "
                              "this long (0: off, only reported)", lo=0.0, hi=1e6)


@dataclass(frozen=True)
class AmplifierConfig:
    """E-503 piezo amplifier (simulated)."""

    gain: float = _f(10.0, "V/V", "voltage gain (PI: 10)", lo=0.0, lo_open=True, hi=1000.0)
    output_min_v: float = _f(-20.0, "V", "output clamp low (PI: -20 V)", lo=-1000.0, hi=1000.0)
    output_max_v: float = _f(120.0, "V", "output clamp high (PI: 120 V)", lo=-1000.0, hi=1000.0)
    bandwidth_hz: typing.Optional[float] = _f(3000.0, "Hz", "into the piezo (assumed); null: no lag", **_HZ_OR_NULL)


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
    resonance_hz: typing.Optional[float] = _f(700.0, "Hz", "first resonance (assumed, docs/background.md#the-rig: 0.5-1 kHz); "
                                              "null: none (a unit gain: no notch)", **_HZ_OR_NULL)
    damping_ratio: float = _f(0.05, "", "damping ratio of the flexure (assumed)", lo=0.0, lo_open=True, hi=10.0)
    second_resonance_hz: typing.Optional[float] = _f(None, "Hz", "second mode; null: none", **_HZ_OR_NULL)
    second_damping_ratio: float = _f(0.05, "", "damping ratio of the second mode", lo=0.0, lo_open=True, hi=10.0)
    second_gain_fraction: float = _f(0.0, "", "its share g: (1 - g) M_1 + g M_2", lo=-1.0, hi=1.0, hi_open=True)


@dataclass(frozen=True)
class StageSensorConfig:
    """E-509 sensor module as simulated (the truth, not the calibration)."""

    nm_per_v: float = _f(10000.0, "nm/V", "E-509 output scale (assumed: 0-10 V over 100 µm)",
                         lo=0.0, lo_open=True, hi=1e7)
    offset_v: float = _f(0.0, "V", "output at 0 nm", lo=-10.0, hi=10.0)
    bandwidth_hz: typing.Optional[float] = _f(5000.0, "Hz", "sensor bandwidth (assumed); null: no lag", **_HZ_OR_NULL)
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
    lock_dir: str = _f("", doc="unused, kept so older configs load: the device lock and the trip latch are "
                       "machine-wide, in /run/lock/piezo-rt ($PIEZO_RT_SYSTEM_DIR; piezo_rt.paths.system_dir)")
    telemetry_dir: str = _f("", doc="where telemetry files go; empty: <state dir>/telemetry ($XDG_STATE_HOME/piezo-rt, "
                            "root: /var/lib/piezo-rt)")
    telemetry: bool = _f(True, doc="record every sample")
    flush_interval_s: float = _f(0.2, "s", "telemetry flush interval (a SIGKILL loses at most this)",
                                 lo=0.001, hi=60.0)
    ring_seconds: float = _f(4.0, "s", "telemetry ring capacity in seconds of samples (the limit-cycle verdict "
                             "of status needs two periods of the reference: 2 s at 1 Hz); with the other "
                             "preallocated buffers at most 2 GiB (preallocated_bytes)", lo=0.01, hi=600.0)
    # 58 B per sample: 1.16 MB/s, 4.2 GB/h at 20 kHz. Sized for weeks unattended (docs/telemetry.md).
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
    start_settle_s: float = _f(1.0, "s", "piezo-rt start returns once the daemon has run this long; a trip in it "
                               "is reported (exit 4)", lo=0.0, hi=600.0)
    allowed_uids: tuple = _f((), doc="uids allowed on the control socket besides root and our own; the CLI also "
                             "believes a daemon running as one of them")
    allowed_users: tuple[str, ...] = _f((), doc="user names, as allowed_uids (resolved when the daemon starts), e.g. "
                                        "the service account piezo-rt")
    allowed_gids: tuple = _f((), doc="gids allowed on the control socket")
    allowed_groups: tuple[str, ...] = _f((), doc="group names allowed on the control socket (resolved when the daemon "
                                         "starts); the first one (else the first allowed_gids) is the socket's group")
    max_clients: int = _f(16, "connections", "control connections at once (streams not counted); when all are open "
                          "a new one closes the one idle longest, when none is idle 2 more get in, then one more is "
                          "refused with a one-line error", lo=1, hi=1024)
    max_streams: int = _f(8, "streams", "telemetry stream subscribers at once (each holds at most "
                          "stream_queue_blocks blocks); one more is refused with a one-line error", lo=1, hi=1024)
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
class VerifyConfig:
    """``piezo-rt verify``: a small multi-sine on the reference of the running loop, around an operating point."""

    offset_nm: float = _f(5000.0, "nm", "operating point the loop holds during the measurement", lo=-1e6, hi=1e6)
    amplitude_nm: float = _f(20.0, "nm", "rms of the multi-sine added to the reference", lo=0.0, lo_open=True,
                             hi=10000.0)
    f_min_hz: float = _f(10.0, "Hz", "lowest line (and line spacing) of the multi-sine", lo=0.5, hi=1000.0)
    f_max_fraction: float = _f(0.45, "", "highest line as a fraction of the sample rate", lo=0.01, hi=0.5,
                               hi_open=True)
    lines: int = _f(120, "", "lines of the multi-sine (log-spaced)", lo=8, hi=4000)
    periods: int = _f(12, "", "measured periods (one more, faded in, is discarded)", lo=2, hi=1000)
    ramp_s: float = _f(0.2, "s", "raised-cosine ramp from 0 nm to the operating point", lo=0.001, hi=60.0)
    settle_s: float = _f(0.5, "s", "hold at the operating point before the multi-sine", lo=0.0, hi=60.0)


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
    #: the fit's 1-σ (from the data: identify's JSON ``sigma``); 0: not estimated. The tuner's family spans 3σ
    #: (a σ as large as the value itself says the data do not determine it: the family's floor applies)
    static_gain_sigma_nm_per_v: float = _f(0.0, "nm/V", "1-σ of the static gain (0: not estimated)", lo=0.0,
                                           hi=1e12)
    resonance_sigma_hz: float = _f(0.0, "Hz", "1-σ of stage.mechanics.resonance_hz (0: not estimated)", lo=0.0,
                                   hi=1e12)
    damping_sigma: float = _f(0.0, "", "1-σ of stage.mechanics.damping_ratio (0: not estimated)", lo=0.0, hi=1e6)
    amplifier_bandwidth_sigma_hz: float = _f(0.0, "Hz", "1-σ of stage.amplifier.bandwidth_hz (0: not estimated)",
                                             lo=0.0, hi=1e12)
    sensor_bandwidth_sigma_hz: float = _f(0.0, "Hz", "1-σ of stage.sensor.bandwidth_hz (0: not estimated)", lo=0.0,
                                          hi=1e12)


@dataclass(frozen=True)
class TunedOnConfig:
    """The stage model ``piezo-rt tune`` tuned the controller on: ``set`` checks a new controller on it."""

    recorded: bool = _f(False, doc="true: tune recorded its model in stage: below (false: set checks on stage:)")
    stage: StageConfig = _f(StageConfig())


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
    derivatives_time_unit_s: float = _f(0.3, "s",
                                        "observer time unit of the derivatives experiment (docs/background.md#time-unit)",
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
    verify: VerifyConfig = _f(VerifyConfig())
    identified: IdentifiedConfig = _f(IdentifiedConfig())
    tuned_on: TunedOnConfig = _f(TunedOnConfig())

    @property
    def period_s(self):
        """Sample period, s."""
        return 1.0 / self.daq.sample_rate_hz
