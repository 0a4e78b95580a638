"""Figures of a raster scan's lines (docs/motion.md): the error in the samples flagged ``FLAG_LINE``."""

from __future__ import annotations

import numpy as np

from .layout import FLAG_LINE, FLAG_SLEW


def line_figures(e_nm, flags, span_nm):
    """The error in a raster's usable line parts: ``line_samples``, ``line_e_max_nm`` and ``line_e_rms_nm``
    (|e|, nm), ``line_e_percent`` (the max over the line's span ``span_nm``, %) and ``line_slew_samples``
    (samples the output's slew limit touched there).
    """
    f = np.asarray(flags).astype(np.int64)
    inl = (f & FLAG_LINE) != 0
    out = {"line_samples": int(np.count_nonzero(inl)), "span_nm": float(span_nm)}
    if not out["line_samples"]:
        return out
    e = np.abs(np.asarray(e_nm)[inl])
    return {**out, "line_e_max_nm": float(e.max()), "line_e_rms_nm": float(np.sqrt(np.mean(e * e))),
            "line_e_percent": 100.0 * float(e.max()) / abs(span_nm) if span_nm else None,
            "line_slew_samples": int(np.count_nonzero(f[inl] & FLAG_SLEW))}
