"""The simulated stage's linear part as a discrete state-space model: what the margins are computed on.

From the command ``u_k`` written in cycle ``k`` to the reading ``y_k`` of cycle
``k`` (nm, through the controller's calibration), with the HWTSP timing of the
simulator (:mod:`piezo_rt.plant.stage`): amplifier lag, the hysteresis as a
gain, the mechanics (no mode, one, or two in parallel), the sensor lag, integrated ``substeps`` times per sample
exactly as the kernel does, one sample of AO delay plus
``stage.extra_delay_samples``. Creep (0.1-100 s) is left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from .. import lti
from . import stage as stg


def hysteresis_gain(h, small_signal=False):
    """The slope of the piezo's hysteresis: large-signal (every operator moving) or small-signal (none moving).

    Prandtl-Ishlinskii: ``w0 + Σ w_i``, or ``w0``; Bouc-Wen: 1, or ``1 - A/d_p``; none: 1.
    """
    if h.model == "prandtl_ishlinskii":
        return float(h.linear_weight + (0.0 if small_signal else sum(h.weights)))
    if h.model == "bouc_wen":
        return float(1.0 - h.bw_a / h.bw_dp) if small_signal else 1.0
    return 1.0


def static_gain_nm_per_v(cfg):
    """The stage's static gain, sensor nm (through the calibration) per AO volt, large-signal."""
    st = cfg.stage
    return (st.amplifier.gain * st.piezo.nm_per_v * hysteresis_gain(st.piezo.hysteresis)
            * cfg.sensor.nm_per_v / st.sensor.nm_per_v)


@dataclass(frozen=True)
class DiscreteModel:
    """``z_{k+1} = A z_k + B u_k``, ``y_k = C z_k`` (no direct term), at ``period_s``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    period_s: float

    def frequency_response(self, f_hz):
        """``Y/U`` at ``f_hz`` (complex, nm/V)."""
        return lti.frequency_response(self.A, self.B, self.C, 0.0, self.period_s, f_hz)


def linear_model(cfg, gain_scale=1.0, small_signal=False):
    """The stage of ``cfg`` (``stage:``, ``daq:``, ``sensor:``) as a :class:`DiscreteModel` from AO volts to nm.

    Parameters
    ----------
    cfg : Config
    gain_scale : float
        Multiplies the static gain.
    small_signal : bool
        The hysteresis at its small-signal slope instead of its large-signal one.
    """
    st, T = cfg.stage, cfg.period_s
    sub = int(st.substeps)
    h = T / sub
    a = stg.lag_decay(st.amplifier.bandwidth_hz, h)
    sd = stg.lag_decay(st.sensor.bandwidth_hz, h)
    m = st.mechanics
    modes = [stg.mode_step(m.resonance_hz, m.damping_ratio, h)]
    g2 = 0.0
    if m.second_resonance_hz is not None:
        g2 = m.second_gain_fraction
        modes.append(stg.mode_step(m.second_resonance_hz, m.second_damping_ratio, h))
    shares = (1.0 - g2, g2)
    k_h = st.piezo.nm_per_v * hysteresis_gain(st.piezo.hysteresis, small_signal) * gain_scale
    G = st.amplifier.gain
    # one substep on z = [va, x, xd, (x2, xd2,) ps], the kernel's order: amplifier, then the modes on the new va,
    # then the sensor on their sum
    ns = 2 + 2 * len(modes)
    ips = ns - 1
    Ms = np.zeros((ns, ns))
    Ns = np.zeros(ns)
    Ms[0, 0], Ns[0] = a, (1 - a) * G
    for i, (phi, gam) in enumerate(modes):
        j = 1 + 2 * i
        g = gam * shares[i]
        Ms[j:j + 2, 0] = g * k_h * a
        Ms[j:j + 2, j:j + 2] = phi
        Ns[j:j + 2] = g * k_h * (1 - a) * G
        Ms[ips, :] += (1 - sd) * Ms[j, :]
        Ns[ips] += (1 - sd) * Ns[j]
    Ms[ips, ips] += sd
    A1, B1 = np.eye(ns), np.zeros(ns)
    for _ in range(sub):
        A1, B1 = Ms @ A1, Ms @ B1 + Ns
    # the command written in cycle k acts over [k+1+d, k+2+d]: d + 1 delay states in front
    nd = 1 + int(st.extra_delay_samples)
    n = ns + nd
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    A[:ns, :ns] = A1
    A[:ns, ns] = B1               # the oldest delayed command drives the stage
    for i in range(ns, n - 1):
        A[i, i + 1] = 1.0         # the delay line shifts toward the stage
    B[n - 1, 0] = 1.0
    C = np.zeros((1, n))
    C[0, ips] = cfg.sensor.nm_per_v / st.sensor.nm_per_v
    return DiscreteModel(A=A, B=B, C=C, period_s=T)
