"""The simulated stage's linear part as a discrete state-space model: what the margins are computed on.

From the command ``u_k`` written in cycle ``k`` to the reading ``y_k`` of cycle
``k`` (nm, through the controller's calibration), with the HWTSP timing of the
simulator (:mod:`piezo_rt.plant.stage`): amplifier lag, the hysteresis as a
gain, the mechanics, the sensor lag, integrated ``substeps`` times per sample
exactly as the kernel does, one sample of AO delay plus
``stage.extra_delay_samples``. Creep (0.1-100 s) is left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from .. import lti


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
    a = np.exp(-2 * np.pi * st.amplifier.bandwidth_hz * h)
    sd = np.exp(-2 * np.pi * st.sensor.bandwidth_hz * h)
    wn = 2 * np.pi * st.mechanics.resonance_hz
    zeta = st.mechanics.damping_ratio
    Am = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    M = linalg.expm(np.block([[Am, np.array([[0.0], [wn**2]])], [np.zeros((1, 3))]]) * h)
    phi, gam = M[:2, :2], M[:2, 2]
    k_h = st.piezo.nm_per_v * hysteresis_gain(st.piezo.hysteresis, small_signal) * gain_scale
    G = st.amplifier.gain
    # one substep on z = [va, x, xd, ps], the kernel's order: amplifier, then mechanics on the new va, then sensor
    Ms = np.zeros((4, 4))
    Ns = np.zeros(4)
    Ms[0, 0], Ns[0] = a, (1 - a) * G
    Ms[1:3, 0] = gam * k_h * a
    Ms[1:3, 1:3] = phi
    Ns[1:3] = gam * k_h * (1 - a) * G
    Ms[3, :] = (1 - sd) * Ms[1, :]
    Ms[3, 3] += sd
    Ns[3] = (1 - sd) * Ns[1]
    A1, B1 = np.eye(4), np.zeros(4)
    for _ in range(sub):
        A1, B1 = Ms @ A1, Ms @ B1 + Ns
    # the command written in cycle k acts over [k+1+d, k+2+d]: d + 1 delay states in front
    nd = 1 + int(st.extra_delay_samples)
    n = 4 + nd
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    A[:4, :4] = A1
    A[:4, 4] = B1                 # the oldest delayed command drives the stage
    for i in range(4, n - 1):
        A[i, i + 1] = 1.0         # the delay line shifts toward the stage
    B[n - 1, 0] = 1.0
    C = np.zeros((1, n))
    C[0, 3] = cfg.sensor.nm_per_v / st.sensor.nm_per_v
    return DiscreteModel(A=A, B=B, C=C, period_s=T)
