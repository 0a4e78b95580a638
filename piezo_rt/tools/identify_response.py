"""The frequency response of ``piezo-rt identify`` (docs/identify.md): the multi-sine's lines, averaged over its
periods, and the measured phase along a model's."""

from __future__ import annotations

import numpy as np


def frequency_response(u_v, y_nm, ms, first, periods):
    """The response from the command to the reading at the multi-sine's lines, averaged over ``periods``.

    The slow creep is removed first: a cubic in time (up to ``periods - 1``), fitted to the means of the
    periods (the periodic response has the same mean in each), is subtracted. Then per period ``U_p``, ``Y_p`` (DFT at the lines),
    ``H = Σ Y_p U_p* / Σ |U_p|²`` and the magnitude-squared coherence
    ``|Σ Y_p U_p*|² / (Σ |U_p|² Σ |Y_p|²)`` (the H1 estimate, Pintelon & Schoukens 2012, ch. 2).

    Returns
    -------
    H : ndarray of complex
        nm/V at ``ms.freqs_hz``.
    coherence : ndarray
    """
    N = len(ms.u_v)
    u = np.asarray(u_v[first:first + periods * N], dtype=float)
    y = np.asarray(y_nm[first:first + periods * N], dtype=float)
    # the periodic response has the same mean in every period: the period means follow the creep alone
    centre = (np.arange(periods) + 0.5) * N
    means = y.reshape(periods, N).mean(axis=1)
    trend = np.polyval(np.polyfit(centre, means, min(3, periods - 1)), np.arange(len(y)))
    y = y - trend
    U = np.fft.rfft(u.reshape(periods, N), axis=1)[:, ms.harmonics]
    Y = np.fft.rfft(y.reshape(periods, N), axis=1)[:, ms.harmonics]
    syu = np.sum(Y * U.conj(), axis=0)
    suu = np.sum(np.abs(U) ** 2, axis=0)
    syy = np.sum(np.abs(Y) ** 2, axis=0)
    return syu / suu, np.abs(syu) ** 2 / (suu * syy)


def phase_on_model_deg(H, H_model):
    """The measured phase unwrapped along the model's: ``∠H_model + wrap(∠(H / H_model))`` (degrees)."""
    ref_ph = np.unwrap(np.angle(H_model))
    return np.degrees(ref_ph + np.angle(H / H_model))
