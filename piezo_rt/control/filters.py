"""Digital filters on the command: notch filters for the stage's resonance, and the oscillation trip's high-pass.

Biquads in direct form II transposed, coefficients ``(b0, b1, b2, a1, a2)``
(``a0 = 1``) designed here once, by the bilinear transform prewarped at the
filter's frequency; :func:`biquad` runs one sample.
"""

from __future__ import annotations

import math

import numpy as np

from ..jit import kernel
from ..metrics import U_HF_HZ  # noqa: F401 (the oscillation trip's band)


def _bilinear(num, den, f_hz, period_s):
    """Discretise ``(n2 s² + n1 s + n0) / (d2 s² + d1 s + d0)`` with ``s = K (z - 1)/(z + 1)``, prewarped at f_hz."""
    w = 2 * math.pi * f_hz
    k = w / math.tan(w * period_s / 2)
    (n2, n1, n0), (d2, d1, d0) = num, den
    b = np.array([n2 * k * k + n1 * k + n0, 2 * (n0 - n2 * k * k), n2 * k * k - n1 * k + n0])
    a = np.array([d2 * k * k + d1 * k + d0, 2 * (d0 - d2 * k * k), d2 * k * k - d1 * k + d0])
    return np.array([b[0] / a[0], b[1] / a[0], b[2] / a[0], a[1] / a[0], a[2] / a[0]])


def notch(f_hz, depth_db, width_hz, period_s):
    """A notch at ``f_hz``: ``(s² + 2ζ_z ω s + ω²)/(s² + 2ζ_p ω s + ω²)``, ``ζ_p = width/(2 f)``, ``ζ_z = ζ_p 10^(-depth/20)``.

    Returns
    -------
    ndarray, shape (5,)
        ``b0, b1, b2, a1, a2``; unity gain far from the notch, ``-depth_db`` at its centre.
    """
    w = 2 * math.pi * f_hz
    zp = width_hz / (2 * f_hz)
    zz = zp * 10 ** (-depth_db / 20)
    return _bilinear((1.0, 2 * zz * w, w * w), (1.0, 2 * zp * w, w * w), f_hz, period_s)


def highpass(f_hz, period_s):
    """A second-order Butterworth high-pass at ``f_hz``: ``s² / (s² + √2 ω s + ω²)``."""
    w = 2 * math.pi * f_hz
    return _bilinear((1.0, 0.0, 0.0), (1.0, math.sqrt(2) * w, w * w), f_hz, period_s)


def response(coeffs, f_hz, period_s):
    """Frequency response of a biquad at ``f_hz`` (complex)."""
    b0, b1, b2, a1, a2 = coeffs
    z1 = np.exp(-2j * np.pi * np.asarray(f_hz, dtype=float) * period_s)
    return (b0 + b1 * z1 + b2 * z1 * z1) / (1 + a1 * z1 + a2 * z1 * z1)


@kernel
def biquad(c, base, st, sbase, x):
    """One sample of the biquad with coefficients ``c[base:base+5]`` and state ``st[sbase:sbase+2]``."""
    y = c[base] * x + st[sbase]
    st[sbase] = c[base + 1] * x - c[base + 3] * y + st[sbase + 1]
    st[sbase + 1] = c[base + 2] * x - c[base + 4] * y
    return y
