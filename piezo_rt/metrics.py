"""How a run is judged: e_rms over a window, e_percent of the span (one home for each figure).

Pure NumPy on recorded signals; the experiments, the tuning, the benchmarks and
the daemon's ``status`` all use these functions.
"""

from __future__ import annotations

import numpy as np

#: the paper's span: e_percent = e_rms / 625 nm (eq. 25: 312.5 ± 312.5 nm)
SPAN_NM = 625.0


def e_rms(e):
    """Root mean square of the error samples ``e`` (nm); NaN for no samples."""
    e = np.asarray(e, dtype=float)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def e_percent(e_rms_nm, span_nm=SPAN_NM):
    """e_rms as a percentage of the span (the paper's e_percent)."""
    return 100.0 * e_rms_nm / span_nm


def window(t_s, t0_s, t1_s=np.inf):
    """Boolean mask of the samples with ``t0_s <= t_s < t1_s``."""
    t_s = np.asarray(t_s)
    return (t_s >= t0_s) & (t_s < t1_s)
