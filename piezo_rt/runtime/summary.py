"""Summaries of telemetry records: the metrics of a window, and the judge of recorded samples.

Both take ring rows (``float64[n, N_FIELDS]``, columns :mod:`piezo_rt.runtime.layout`'s ``F_*``)
or a telemetry file's records, and count the loop's flags (:mod:`piezo_rt.control.layout`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import metrics
from ..control.layout import FLAG_CLAMPED, FLAG_LATE, FLAG_RESUME, FLAG_SLEW, FLAG_TRIP
from .layout import F_E_NM, F_FLAGS, F_LATENCY_US, N_FIELDS


@dataclass(frozen=True)
class WindowMetrics:
    """Summary of a window of telemetry records.

    Attributes
    ----------
    n : int
        Records in the window.
    e_rms_nm : float
        RMS tracking error.
    e_max_nm : float
        Peak absolute tracking error.
    e_percent : float
        ``100 * e_rms_nm / span_nm``.
    late : int
        Records with :data:`FLAG_LATE`.
    clamped, slew, trip : int
        Records with :data:`FLAG_CLAMPED`, :data:`FLAG_SLEW`, :data:`FLAG_TRIP`.
    latency_p50_us, latency_p99_us, latency_max_us : float
        Loop latency statistics.
    """

    n: int
    e_rms_nm: float
    e_max_nm: float
    e_percent: float
    late: int
    clamped: int
    slew: int
    trip: int
    latency_p50_us: float
    latency_p99_us: float
    latency_max_us: float

    def as_dict(self) -> dict:
        """Plain dict (JSON-serialisable, e.g. for a control-socket reply)."""
        return dict(self.__dict__)


def judge_records(e_nm, u_v, yr_nm, flags, t_s, period_s, reference_period_s, disturbed=None):
    """:func:`piezo_rt.metrics.judge` of recorded samples (the daemon's status, the offline runs).

    Slew-limited from their ``flags``; ``disturbed`` (default: within
    :func:`~piezo_rt.metrics.after` a late or resumed sample) left out of the verdict; the span of
    ``yr_nm`` (nm); the reference's periods folded on ``t_s`` (s).
    """
    flags = np.asarray(flags).astype(np.int64)
    if disturbed is None:
        disturbed = metrics.after((flags & (FLAG_LATE | FLAG_RESUME)) != 0, period_s)
    return metrics.judge(e_nm, u_v, (flags & FLAG_SLEW) != 0, period_s, reference_period_s, disturbed=disturbed,
                         span_nm=float(np.ptp(yr_nm)) if len(yr_nm) else 0.0, t_s=t_s)


def window_metrics(rows, span_nm: float = metrics.SPAN_NM) -> WindowMetrics:
    """Compute tracking and timing metrics over a window of records.

    Parameters
    ----------
    rows : ndarray
        Either ``float64[n, N_FIELDS]`` rows (e.g. ``ring.tail(n)``) or a
        structured array of :data:`~piezo_rt.runtime.recfile.RECORD_DTYPE` (e.g. ``reader.read(path)[-n:]``).
    span_nm : float, optional
        Span used to normalise the error (default the paper's, :data:`piezo_rt.metrics.SPAN_NM`).

    Returns
    -------
    WindowMetrics
        All float statistics are NaN for an empty window.
    """
    rows = np.asarray(rows)
    if rows.dtype.names is not None:
        e = np.asarray(rows["e_nm"], dtype=np.float64)
        flags = np.asarray(rows["flags"])
        lat = np.asarray(rows["latency_us"], dtype=np.float64)
    else:
        if rows.ndim != 2 or rows.shape[1] != N_FIELDS:
            raise ValueError(f"expected shape (n, {N_FIELDS}), got {rows.shape}")
        e = rows[:, F_E_NM]
        flags = rows[:, F_FLAGS]
        lat = rows[:, F_LATENCY_US]
    n = int(e.shape[0])
    if n == 0:
        nan = float("nan")
        return WindowMetrics(0, nan, nan, nan, 0, 0, 0, 0, nan, nan, nan)
    bits = flags.astype(np.int64)
    e_rms = metrics.e_rms(e)
    p50, p99 = np.percentile(lat, [50.0, 99.0])
    return WindowMetrics(
        n=n,
        e_rms_nm=e_rms,
        e_max_nm=float(np.max(np.abs(e))),
        e_percent=metrics.e_percent(e_rms, span_nm),
        late=int(np.count_nonzero(bits & FLAG_LATE)),
        clamped=int(np.count_nonzero(bits & FLAG_CLAMPED)),
        slew=int(np.count_nonzero(bits & FLAG_SLEW)),
        trip=int(np.count_nonzero(bits & FLAG_TRIP)),
        latency_p50_us=float(p50),
        latency_p99_us=float(p99),
        latency_max_us=float(np.max(lat)),
    )
