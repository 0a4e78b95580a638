"""The telemetry ring: a lock-free single-producer single-consumer buffer between the hard loop and Python.

The loop pushes every sample with :func:`ring_push` (never blocks, never allocates; a full ring drops
the new record and counts an overrun); the telemetry writer (:mod:`piezo_rt.runtime.writer`) is the
single consumer (:func:`ring_copy`, :func:`ring_release`); monitors read the newest records without
consuming them (:func:`ring_tail`, :func:`ring_read`, one seqlock-checked copy :func:`copy_checked`).
The columns are :mod:`piezo_rt.runtime.layout`'s ``F_*``, the counters its ``I_*``; the memory
ordering is specified in ``docs/telemetry.md``.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel
from .atomic import fence_acquire, load_acquire, store_release
from .layout import I_CONSUMED, I_OVERRUNS, I_WRITTEN, N_FIELDS



@kernel
def ring_push(data, idx, k, t_s, y_nm, yr_nm, e_nm, u_v, sigma_hat,
              e0, e1, e2, e3, flags, latency_us):
    """Append one record to the ring (producer side; never blocks, never allocates).

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
        :attr:`Ring.data`.
    idx : ndarray of int64, shape (4,)
        :attr:`Ring.idx`.
    k, t_s, y_nm, yr_nm, e_nm, u_v, sigma_hat, e0, e1, e2, e3, flags, latency_us : float
        Field values, in :data:`~piezo_rt.runtime.layout.FIELDS` order.

    Returns
    -------
    bool
        ``True`` if stored, ``False`` if the ring was full: the record is
        dropped and ``idx[2]`` (overruns) is incremented.

    Notes
    -----
    Must be called from a single producer thread only. The record is written
    first, then ``idx[0]`` is published with a release store.
    """
    w = idx[0]                       # only this thread writes idx[0]
    r = load_acquire(idx, 1)        # consumer's release point
    cap = data.shape[0]
    if w - r >= cap:
        idx[2] += 1
        return False
    row = w % cap
    data[row, 0] = k
    data[row, 1] = t_s
    data[row, 2] = y_nm
    data[row, 3] = yr_nm
    data[row, 4] = e_nm
    data[row, 5] = u_v
    data[row, 6] = sigma_hat
    data[row, 7] = e0
    data[row, 8] = e1
    data[row, 9] = e2
    data[row, 10] = e3
    data[row, 11] = flags
    data[row, 12] = latency_us
    fill = w + 1 - r
    if fill > idx[3]:
        idx[3] = fill
    store_release(idx, 0, w + 1)    # publish after the record stores
    return True


@kernel
def _copy_rows(data, first, n, out):
    """``out[:n] = `` records ``first .. first + n - 1`` of the ring (wrap-around handled)."""
    cap = data.shape[0]
    for j in range(n):
        row = (first + j) % cap
        for c in range(data.shape[1]):
            out[j, c] = data[row, c]


@kernel
def copy_checked(data, idx, first, m, out):
    """Copy records ``first .. first + m - 1`` into ``out``, then drop the rows the producer may have
    overwritten meanwhile (seqlock re-check of ``idx[0]``). Returns ``(first, n)``: ``out[:n]`` holds
    records from number ``first`` on, oldest first."""
    cap = data.shape[0]
    _copy_rows(data, first, m, out)
    fence_acquire()
    w2 = load_acquire(idx, 0)
    # The producer may be writing record w2 (row w2 % cap), which overwrites
    # record w2 - cap: records <= w2 - cap are unreliable.
    skip = (w2 - cap + 1) - first
    if skip <= 0:
        return first, m
    if skip >= m:
        return first + m, 0
    for j in range(m - skip):
        for c in range(data.shape[1]):
            out[j, c] = out[j + skip, c]
    return first + skip, m - skip


@kernel
def ring_copy(data, idx, out):
    """Copy pending records, oldest first, into ``out`` without releasing them.

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
    idx : ndarray of int64, shape (4,)
    out : ndarray of float64, shape (m, N_FIELDS)
        Destination; at most ``m`` records are copied (wrap-around handled).

    Returns
    -------
    int
        Number of records copied into ``out[:n]``. They stay owned by the
        consumer until :func:`ring_release` is called with ``n``.
    """
    w = load_acquire(idx, 0)        # records up to w are fully written
    r = idx[1]                       # only the consumer writes idx[1]
    n = w - r
    if n > out.shape[0]:
        n = out.shape[0]
    _copy_rows(data, r, n, out)
    return n


@kernel
def ring_release(idx, n):
    """Hand ``n`` copied records back to the producer (consumer side).

    Parameters
    ----------
    idx : ndarray of int64, shape (4,)
    n : int
        Number of records returned by the matching :func:`ring_copy`.
    """
    store_release(idx, 1, idx[1] + n)   # after all loads of those rows


@kernel
def ring_tail(data, idx, out):
    """Copy the most recent records (monitoring; does not consume).

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
    idx : ndarray of int64, shape (4,)
    out : ndarray of float64, shape (m, N_FIELDS)
        Destination. The newest ``min(m, capacity - 1, published)`` records
        are requested.

    Returns
    -------
    int
        ``n``: ``out[:n]`` holds valid records, oldest first. Rows that the
        producer may have overwritten during the copy (seqlock re-check of
        ``idx[0]``) are discarded, so ``n`` can be smaller than requested.
    """
    cap = data.shape[0]
    w = load_acquire(idx, 0)
    m = out.shape[0]
    if m > cap - 1:
        m = cap - 1
    if m > w:
        m = w
    _, n = copy_checked(data, idx, w - m, m, out)
    return n


@kernel
def ring_read(data, idx, start, out):
    """Copy records from number ``start`` on (a reader's cursor: another monitor, it consumes nothing).

    Parameters
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
    idx : ndarray of int64, shape (4,)
    start : int
        Number of the first record wanted (records are numbered from 0 as ``idx[0]`` counts them).
    out : ndarray of float64, shape (m, N_FIELDS)
        Destination: at most ``m`` records.

    Returns
    -------
    first : int
        Number of the record in ``out[0]``: larger than ``start`` when the records from ``start`` on were
        overwritten already (the reader fell more than a ring behind); the next call's ``start`` is
        ``first + n``.
    n : int
        Records copied, oldest first. As :func:`ring_tail`: rows the producer may have overwritten during
        the copy are discarded (seqlock re-check of ``idx[0]``).
    """
    cap = data.shape[0]
    w = load_acquire(idx, 0)
    first = start
    if first < w - (cap - 1):
        first = w - (cap - 1)
    if first < 0:
        first = 0
    m = w - first
    if m > out.shape[0]:
        m = out.shape[0]
    if m <= 0:
        return first, 0
    return copy_checked(data, idx, first, m, out)


class Ring:
    """Single-producer single-consumer telemetry ring buffer.

    Parameters
    ----------
    capacity : int
        Number of records the ring holds (at least 2). At 10 kHz a capacity
        of 65536 absorbs about 6.5 s of writer stall.

    Attributes
    ----------
    data : ndarray of float64, shape (capacity, N_FIELDS)
        Record storage, column ``F_xxx`` = field ``xxx``.
    idx : ndarray of int64, shape (4,)
        Counters, :mod:`piezo_rt.runtime.layout`'s ``I_*`` (``I_WRITTEN``, ``I_CONSUMED``,
        ``I_OVERRUNS``, ``I_HIGH_WATER``).

    Notes
    -----
    Pass ``ring.data`` and ``ring.idx`` to the numba kernel, which calls
    :func:`ring_push`. The :class:`~piezo_rt.runtime.writer.TelemetryWriter` is the single consumer.
    """

    def __init__(self, capacity: int):
        capacity = int(capacity)
        if capacity < 2:
            raise ValueError(f"ring capacity must be >= 2, got {capacity}")
        self.capacity = capacity
        self.data = np.zeros((capacity, N_FIELDS), dtype=np.float64)
        self.idx = np.zeros(4, dtype=np.int64)

    @property
    def overruns(self) -> int:
        """Records dropped because the ring was full (``idx[I_OVERRUNS]``)."""
        return int(self.idx[I_OVERRUNS])

    def tail(self, n: int) -> np.ndarray:
        """Copy of the newest (up to) ``n`` records, oldest first.

        Parameters
        ----------
        n : int
            Requested number of records (at most ``capacity - 1`` returned).

        Returns
        -------
        ndarray of float64, shape (m, N_FIELDS)
        """
        out = np.empty((max(int(n), 0), N_FIELDS), dtype=np.float64)
        m = ring_tail(self.data, self.idx, out)
        return out[:m]

    def __repr__(self) -> str:
        return (f"Ring(capacity={self.capacity}, written={int(self.idx[I_WRITTEN])}, "
                f"consumed={int(self.idx[I_CONSUMED])}, overruns={self.overruns})")


# --------------------------------------------------------------------------
