"""Simulated rig: E-503 amplifier, piezo with hysteresis and creep, flexure
mechanics, E-509 sensor, and the NI 6346's AO/AI quantisation.

The stage is a parameter vector ``p`` and a state vector ``s`` advanced by numba
kernels, so the same model runs in the offline experiments, behind the
simulated DAQ backend and behind the fake NI-DAQmx driver (as a C callback,
:func:`stage_callback_address`).

Signal chain per sample (period ``T``, ``substeps`` integration steps)::

    AO volts --quantise/clamp--> amplifier (gain, first-order lag, output clamp)
      --> hysteresis (Prandtl-Ishlinskii play operators, or Bouc-Wen)
      --> creep (log-like, sum of first-order lags) --> nm (nm per piezo volt)
      --> mechanics (second order: resonance, damping; none, or a second mode in parallel)
      --> E-509 (first-order lag, nm per volt, noise) --quantise/clamp--> AI volts

Timing of a hardware-timed single-point loop: at each clock edge the AI is
sampled and the AO value written during the previous cycle becomes active, so a
command first acts one sample after it is written (:func:`stage_clock_edge`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import carray

from ..config import HYSTERESIS_MODELS
from ..hysteresis import play
from ..jit import kernel
from ..lti import expm

MAX_PLAY = 16
MAX_CREEP = 4
MAX_DELAY = 8
HYST_MODELS = {name: code for code, name in enumerate(HYSTERESIS_MODELS)}
HYST_NONE, HYST_PI, HYST_BOUC_WEN = HYST_MODELS["none"], HYST_MODELS["prandtl_ishlinskii"], HYST_MODELS["bouc_wen"]

# ---- parameter vector layout ------------------------------------------------
(P_T_S, P_SUBSTEPS, P_AO_LSB_V, P_AO_MIN_V, P_AO_MAX_V, P_AMP_GAIN, P_AMP_MIN_V, P_AMP_MAX_V,
 P_AMP_DECAY, P_NM_PER_V, P_HYST_MODEL, P_RATE_S_PER_V, P_NPLAY, P_BW_A, P_BW_B, P_BW_G, P_BW_DP,
 P_NCREEP, P_PHI00, P_PHI01, P_PHI10, P_PHI11, P_GAM0, P_GAM1, P_SENS_DECAY, P_SENS_NM_PER_V,
 P_SENS_OFFSET_V, P_NOISE_NM, P_AI_LSB_V, P_AI_MIN_V, P_AI_MAX_V, P_OMEGA_N, P_ZETA, P_OMEGA_S,
 P_H_S, P_DELAY) = range(36)
P_PLAY_R = 40
P_PLAY_W = P_PLAY_R + MAX_PLAY
P_PLAY_W0 = P_PLAY_W + MAX_PLAY
P_CREEP_G = P_PLAY_W0 + 1
P_CREEP_DECAY = P_CREEP_G + MAX_CREEP
P_INV_H = P_CREEP_DECAY + MAX_CREEP
P_MODE2 = P_INV_H + 1             # 1.0: a second mode, in parallel with the first
(P_PHI2_00, P_PHI2_01, P_PHI2_10, P_PHI2_11, P_GAM2_0, P_GAM2_1) = range(P_MODE2 + 1, P_MODE2 + 7)
P_NOISE_TABLE = P_INV_H + 8
NOISE_TABLE_BITS = 12
NOISE_TABLE_SIZE = 1 << NOISE_TABLE_BITS
P_SIZE = P_NOISE_TABLE + NOISE_TABLE_SIZE

# ---- state vector layout ------------------------------------------------------
(S_AO_ACTIVE_V, S_AO_PENDING_V, S_AMP_V, S_HYST_IN_V, S_BW_H, S_YH_NM, S_X_NM, S_XDOT_NM_S,
 S_PS_NM, S_AI_V, S_T_S, S_RNG) = range(12)
S_FIFO_POS = 12
S_X2_NM, S_X2DOT_NM_S = 13, 14    # the second mode's state
S_PLAY = 16
S_CREEP = S_PLAY + MAX_PLAY
S_FIFO = S_CREEP + MAX_CREEP      # the AO path's extra delay
S_SIZE = S_FIFO + MAX_DELAY


def quantise_lsb(range_min_v, range_max_v, bits):
    """LSB of a ``bits``-bit converter over ``[range_min_v, range_max_v]``, in V."""
    return (range_max_v - range_min_v) / (2**bits)


def lag_decay(bandwidth_hz, h):
    """A first-order lag's decay per step ``h`` (s), ``exp(-2π f h)``; ``None`` (no lag): 0, the output follows."""
    return 0.0 if bandwidth_hz is None else float(np.exp(-2 * np.pi * bandwidth_hz * h))


def mode_step(resonance_hz, damping_ratio, h):
    """One step ``h`` (s) of a mode of unit static gain, ``[x, ẋ] ← Φ [x, ẋ] + Γ f`` (ZOH on ``f``).

    ``resonance_hz`` None (no mode): ``Φ = 0``, ``Γ = [1, 0]``: ``x`` follows ``f``.
    """
    if resonance_hz is None:
        return np.zeros((2, 2)), np.array([1.0, 0.0])
    wn = 2 * np.pi * resonance_hz
    A = np.array([[0.0, 1.0], [-wn**2, -2 * damping_ratio * wn]])
    B = np.array([[0.0], [wn**2]])
    M = expm(np.block([[A, B], [np.zeros((1, 3))]]) * h)
    return M[:2, :2], M[:2, 2]


@dataclass(frozen=True)
class StageModel:
    """A simulated stage ready for the kernels: ``params`` and :meth:`new_state`."""

    params: np.ndarray

    def new_state(self, seed=1):
        """A fresh state at rest, 0 V everywhere; ``seed`` starts the noise generator."""
        s = np.zeros(S_SIZE)
        s[S_RNG] = float(seed & 0xFFFFFFFF)
        return s

    @property
    def period_s(self):
        return float(self.params[P_T_S])


def build(cfg, daq, period_s):
    """Build the stage parameter vector.

    Parameters
    ----------
    cfg : StageConfig
        The ``stage:`` section of the config.
    daq : DaqConfig
        The ``daq:`` section (AO/AI ranges and resolutions).
    period_s : float
        Sample period of the loop, s.

    Returns
    -------
    StageModel
    """
    p = np.zeros(P_SIZE)
    sub = int(cfg.substeps)
    h = period_s / sub
    p[P_T_S] = period_s
    p[P_H_S] = h
    p[P_INV_H] = 1.0 / h
    p[P_SUBSTEPS] = sub
    p[P_DELAY] = cfg.extra_delay_samples
    p[P_AO_LSB_V] = quantise_lsb(daq.ao_min_v, daq.ao_max_v, daq.ao_bits) if daq.ao_bits else 0.0
    p[P_AO_MIN_V], p[P_AO_MAX_V] = daq.ao_min_v, daq.ao_max_v
    a = cfg.amplifier
    p[P_AMP_GAIN] = a.gain
    p[P_AMP_MIN_V], p[P_AMP_MAX_V] = a.output_min_v, a.output_max_v
    p[P_AMP_DECAY] = lag_decay(a.bandwidth_hz, h)
    pz = cfg.piezo
    p[P_NM_PER_V] = pz.nm_per_v
    hy = pz.hysteresis
    p[P_HYST_MODEL] = HYST_MODELS[hy.model]
    p[P_RATE_S_PER_V] = hy.rate_s_per_v
    r = np.asarray(hy.thresholds_v, dtype=float)
    w = np.asarray(hy.weights, dtype=float)
    p[P_NPLAY] = len(r)
    p[P_PLAY_R:P_PLAY_R + len(r)] = r
    p[P_PLAY_W:P_PLAY_W + len(w)] = w
    p[P_PLAY_W0] = hy.linear_weight
    p[P_BW_A], p[P_BW_B], p[P_BW_G], p[P_BW_DP] = hy.bw_a, hy.bw_b, hy.bw_gamma, hy.bw_dp
    cr = pz.creep
    if cr.gamma > 0:
        taus = np.asarray(cr.time_constants_s, dtype=float)
        p[P_NCREEP] = len(taus)
        # y(t) ≈ y0 [1 + γ log10(t/0.1 s)]: one lag per decade, each worth γ.
        p[P_CREEP_G:P_CREEP_G + len(taus)] = cr.gamma
        p[P_CREEP_DECAY:P_CREEP_DECAY + len(taus)] = np.exp(-h / taus)
    m = cfg.mechanics
    (phi, gam), modes2 = mode_step(m.resonance_hz, m.damping_ratio, h), m.second_resonance_hz is not None
    g2 = m.second_gain_fraction if modes2 else 0.0
    p[P_PHI00], p[P_PHI01], p[P_PHI10], p[P_PHI11] = phi[0, 0], phi[0, 1], phi[1, 0], phi[1, 1]
    p[P_GAM0], p[P_GAM1] = (1.0 - g2) * gam[0], (1.0 - g2) * gam[1]
    if modes2:
        phi2, gam2 = mode_step(m.second_resonance_hz, m.second_damping_ratio, h)
        p[P_MODE2] = 1.0
        p[P_PHI2_00], p[P_PHI2_01], p[P_PHI2_10], p[P_PHI2_11] = phi2[0, 0], phi2[0, 1], phi2[1, 0], phi2[1, 1]
        p[P_GAM2_0], p[P_GAM2_1] = g2 * gam2[0], g2 * gam2[1]
    p[P_OMEGA_N] = 0.0 if m.resonance_hz is None else 2 * np.pi * m.resonance_hz
    p[P_ZETA] = m.damping_ratio
    s = cfg.sensor
    p[P_OMEGA_S] = 0.0 if s.bandwidth_hz is None else 2 * np.pi * s.bandwidth_hz
    p[P_SENS_DECAY] = lag_decay(s.bandwidth_hz, h)
    p[P_SENS_NM_PER_V] = s.nm_per_v
    p[P_SENS_OFFSET_V] = s.offset_v
    p[P_NOISE_NM] = s.noise_nm_rms
    # White Gaussian noise from a table indexed by an LCG: deterministic, no global RNG state
    # (thread-safe in the hard loop), ~3 ns a sample instead of ~24 ns for standard_normal.
    table = np.random.default_rng(cfg.seed).standard_normal(NOISE_TABLE_SIZE)
    table = (table - table.mean()) / table.std()
    p[P_NOISE_TABLE:P_NOISE_TABLE + NOISE_TABLE_SIZE] = table
    p[P_AI_LSB_V] = quantise_lsb(daq.ai_min_v, daq.ai_max_v, daq.ai_bits) if daq.ai_bits else 0.0
    p[P_AI_MIN_V], p[P_AI_MAX_V] = daq.ai_min_v, daq.ai_max_v
    return StageModel(params=p)


@kernel
def noise_sample(p, s):
    """Next standard-normal noise sample (table lookup, 32-bit LCG index)."""
    x = np.int64(s[S_RNG])
    x = (1664525 * x + 1013904223) & 0xFFFFFFFF
    s[S_RNG] = x
    return p[P_NOISE_TABLE + (x >> (32 - NOISE_TABLE_BITS))]


@kernel
def quantise(v, lsb, vmin, vmax):
    """Clamp to ``[vmin, vmax]`` and round to the converter's LSB (0: no rounding)."""
    if v < vmin:
        v = vmin
    elif v > vmax:
        v = vmax
    if lsb > 0.0:
        # 2^bits codes from vmin: the top code is vmax - lsb (a 16-bit ±10 V DAC ends at 9.999695 V)
        v = np.floor(v / lsb + 0.5) * lsb
        if v > vmax - 0.5 * lsb:
            v = np.floor(vmax / lsb + 0.5) * lsb - lsb
    return v


@kernel
def hysteresis(p, s, v, dv):
    """Hysteresis of the piezo on the amplifier output ``v`` (V), output in V-equivalent.

    Prandtl-Ishlinskii: ``w0 v + Σ w_i play_{r_i}(v)``, thresholds optionally
    growing with the rate, ``r_i (1 + β |dv/dt|)``. Bouc-Wen:
    ``dh = A dv - B |dv| h - Γ dv |h|`` (n = 1), output ``d_p v - h``.
    """
    model = int(p[P_HYST_MODEL])
    if model == HYST_PI:
        scale = 1.0 + p[P_RATE_S_PER_V] * abs(dv) * p[P_INV_H]
        acc = p[P_PLAY_W0] * v
        for i in range(int(p[P_NPLAY])):
            y = play(v, s[S_PLAY + i], p[P_PLAY_R + i] * scale)
            s[S_PLAY + i] = y
            acc += p[P_PLAY_W + i] * y
        return acc
    if model == HYST_BOUC_WEN:
        h = s[S_BW_H]
        h += p[P_BW_A] * dv - p[P_BW_B] * abs(dv) * h - p[P_BW_G] * dv * abs(h)
        s[S_BW_H] = h
        return (p[P_BW_DP] * v - h) / p[P_BW_DP]
    return v


@kernel
def stage_advance(p, s):
    """Advance the stage by one sample period with the active AO value held."""
    u = s[S_AO_ACTIVE_V]
    target = p[P_AMP_GAIN] * u
    a = p[P_AMP_DECAY]
    sd = p[P_SENS_DECAY]
    for _ in range(int(p[P_SUBSTEPS])):
        va = a * s[S_AMP_V] + (1.0 - a) * target
        if va < p[P_AMP_MIN_V]:
            va = p[P_AMP_MIN_V]
        elif va > p[P_AMP_MAX_V]:
            va = p[P_AMP_MAX_V]
        s[S_AMP_V] = va
        dv = va - s[S_HYST_IN_V]
        s[S_HYST_IN_V] = va
        yh = hysteresis(p, s, va, dv)
        creep = 0.0
        for j in range(int(p[P_NCREEP])):
            c = p[P_CREEP_DECAY + j] * s[S_CREEP + j] + (1.0 - p[P_CREEP_DECAY + j]) * yh
            s[S_CREEP + j] = c
            creep += p[P_CREEP_G + j] * c
        yh_nm = (yh + creep) * p[P_NM_PER_V]
        s[S_YH_NM] = yh_nm
        x = s[S_X_NM]
        xd = s[S_XDOT_NM_S]
        s[S_X_NM] = p[P_PHI00] * x + p[P_PHI01] * xd + p[P_GAM0] * yh_nm
        s[S_XDOT_NM_S] = p[P_PHI10] * x + p[P_PHI11] * xd + p[P_GAM1] * yh_nm
        pos = s[S_X_NM]
        if p[P_MODE2] != 0.0:
            x = s[S_X2_NM]
            xd = s[S_X2DOT_NM_S]
            s[S_X2_NM] = p[P_PHI2_00] * x + p[P_PHI2_01] * xd + p[P_GAM2_0] * yh_nm
            s[S_X2DOT_NM_S] = p[P_PHI2_10] * x + p[P_PHI2_11] * xd + p[P_GAM2_1] * yh_nm
            pos += s[S_X2_NM]
        s[S_PS_NM] = sd * s[S_PS_NM] + (1.0 - sd) * pos
    s[S_T_S] += p[P_T_S]


@kernel
def _delayed(p, s, v):
    """The AO value that becomes active now, when ``v`` is the one written last cycle (extra delay FIFO)."""
    d = int(p[P_DELAY])
    if d == 0:
        return v
    pos = int(s[S_FIFO_POS])
    out = s[S_FIFO + pos]
    s[S_FIFO + pos] = v
    s[S_FIFO_POS] = (pos + 1) % d
    return out


@kernel
def sample_ai(p, s):
    """The AI sample of the sensor now (V): E-509 output, noise, quantisation."""
    v = s[S_PS_NM] / p[P_SENS_NM_PER_V] + p[P_SENS_OFFSET_V]
    if p[P_NOISE_NM] > 0.0:
        v += noise_sample(p, s) * p[P_NOISE_NM] / p[P_SENS_NM_PER_V]
    v = quantise(v, p[P_AI_LSB_V], p[P_AI_MIN_V], p[P_AI_MAX_V])
    s[S_AI_V] = v
    return v


@kernel
def stage_clock_edge(p, s):
    """Clock edge: sample the AI (returned, V) and make the pending AO active (after the extra delay)."""
    v = sample_ai(p, s)
    s[S_AO_ACTIVE_V] = _delayed(p, s, s[S_AO_PENDING_V])
    return v


@kernel
def stage_write(p, s, ao_v):
    """Write an AO value (V): clamped to the AO range, quantised, active at the next edge."""
    s[S_AO_PENDING_V] = quantise(ao_v, p[P_AO_LSB_V], p[P_AO_MIN_V], p[P_AO_MAX_V])


@kernel
def stage_tick(p, s):
    """One full sample period: advance with the held AO, then the clock edge. Returns AI volts."""
    stage_advance(p, s)
    return stage_clock_edge(p, s)


# ---- the stage as a C callback, for the fake NI-DAQmx driver of CI --------------
def _stage_callback(p_ptr, s_ptr, ao_v):
    """``double cb(double *p, double *s, double ao_v)``: one sample period with the AO held at ``ao_v``,
    then the AI volts at the next edge (the fake driver handles the one-sample AO delay itself)."""
    p = carray(p_ptr, (P_SIZE,))
    s = carray(s_ptr, (S_SIZE,))
    q = quantise(ao_v, p[P_AO_LSB_V], p[P_AO_MIN_V], p[P_AO_MAX_V])
    s[S_AO_ACTIVE_V] = _delayed(p, s, q)
    s[S_AO_PENDING_V] = q
    stage_advance(p, s)
    return sample_ai(p, s)


_callback = None


def stage_callback_address():
    """Address of :func:`_stage_callback` compiled as a C function (compiled on first use, cached)."""
    global _callback
    if _callback is None:
        from numba import cfunc, types as nbt
        sig = nbt.float64(nbt.CPointer(nbt.float64), nbt.CPointer(nbt.float64), nbt.float64)
        _callback = cfunc(sig, nopython=True, cache=True)(_stage_callback)
    return _callback.address

