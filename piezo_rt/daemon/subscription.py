"""A subscription's frames: a bounded queue in one memory map of its budget, filled by a producer, sent by the server.

:class:`piezo_rt.daemon.server.ControlServer` sends a subscribed connection's frames
(:class:`piezo_rt.daemon.server.Subscribe`); :class:`piezo_rt.daemon.stream.StreamSubscription`
is the telemetry stream's.
"""

from __future__ import annotations

import collections
import mmap
import threading
from typing import Callable

__all__ = ["Subscription"]


class Subscription:
    """A bounded queue of binary frames the server sends on a subscribed connection (see the module docstring).

    The frames live in one anonymous memory map of ``budget_bytes``, made when the subscription is and
    unmapped when it ends (the memory goes back to the system, also under ``mlockall``); nothing is
    allocated per frame. A frame is placed after the newest one (or at the start of the map), never over
    one queued or being sent; when it does not fit, or ``max_items`` are queued, the oldest queued frames
    are dropped. A subscriber that reads nothing costs this budget and no more (the kernel's socket buffer
    aside, bounded by the connection's ``SO_SNDBUF``).

    Producer side (any thread): :meth:`push`, :meth:`end`. The io thread: :meth:`pop`, :meth:`sent`.
    Subclasses may override :meth:`encode` (complete a frame in place when it is sent: e.g. a header
    carrying the drop count so far) and :meth:`on_drop` (called, under the lock, for each frame dropped).

    Parameters
    ----------
    max_items : int
        Frames queued at most (besides the one being sent); pushing one more drops the oldest.
    budget_bytes : int
        Bytes of the frames' map (a frame larger than half of it may be dropped on arrival).
    """

    def __init__(self, max_items: int, budget_bytes: int):
        self.max_items = max(1, int(max_items))
        self.budget_bytes = max(1, int(budget_bytes))
        self._mem: mmap.mmap | None = mmap.mmap(-1, self.budget_bytes)
        self._q: collections.deque = collections.deque()      # (offset, bytes, meta), oldest first
        self._inflight: tuple | None = None                     # (offset, bytes) the io thread is sending
        self._lock = threading.Lock()
        self._wake: Callable[[], None] | None = None
        self.dropped = 0                  # frames dropped (from a full queue, or too large to place)
        self.closed = False               # the connection is gone (the producer may stop)
        self.ended = False                # no more frames will come: close after the last one

    @property
    def queued_bytes(self) -> int:
        """Bytes of the frames queued and of the one being sent (at most ``budget_bytes``)."""
        with self._lock:
            return sum(n for _, n, _ in self._q) + (self._inflight[1] if self._inflight else 0)

    @property
    def queued_items(self) -> int:
        """Frames queued and being sent (at most ``max_items + 1``)."""
        with self._lock:
            return len(self._q) + (1 if self._inflight else 0)

    def _view(self, off: int, nbytes: int) -> memoryview:
        return memoryview(self._mem)[off:off + nbytes]

    def _place(self, n: int) -> int | None:
        """An offset where ``n`` bytes overlap no frame in use (after the newest, else at 0); None if none."""
        used = list(self._q)
        if self._inflight is not None:
            used.append(self._inflight)
        if not used:
            return 0 if n <= self.budget_bytes else None
        newest = self._q[-1] if self._q else self._inflight
        for off in (newest[0] + newest[1], 0):
            if off + n <= self.budget_bytes and all(off + n <= o or o + m <= off for o, m, *_ in used):
                return off
        return None

    def attach(self, wake: Callable[[], None]) -> None:
        """Called by the server once the reply is out: ``wake()`` makes its io thread look at the queue."""
        self._wake = wake
        wake()

    def push(self, nbytes: int, fill: Callable[[memoryview], None], meta=None) -> bool:
        """Queue a frame of ``nbytes`` that ``fill(buf)`` writes in place, with ``meta`` for :meth:`encode`;
        drops the oldest while it does not fit. False once the connection is gone."""
        with self._lock:
            if self.closed:
                return False
            while len(self._q) >= self.max_items:
                self._drop_oldest()
            off = self._place(nbytes)
            while off is None and self._q:
                self._drop_oldest()
                off = self._place(nbytes)
            if off is None:                      # larger than the room beside the frame being sent
                self.on_drop(meta)
                self.dropped += 1
                return True
            fill(self._view(off, nbytes))
            self._q.append((off, nbytes, meta))
            first = len(self._q) == 1
        if first and self._wake is not None:
            self._wake()
        return True

    def _drop_oldest(self) -> None:
        _, _, meta = self._q.popleft()
        self.on_drop(meta)
        self.dropped += 1

    def end(self) -> None:
        """No more frames: the server closes the connection once the queue is sent."""
        self.ended = True
        if self._wake is not None:
            self._wake()

    def pending(self) -> bool:
        return bool(self._q)

    def pop(self) -> memoryview | None:
        """The next frame (a view into the map), or None (io thread); its bytes are kept until :meth:`sent`."""
        with self._lock:
            if not self._q or self.closed:
                return None
            off, nbytes, meta = self._q.popleft()
            self._inflight = (off, nbytes)
            buf = self._view(off, nbytes)
            self.encode(buf, meta)
            return buf

    def sent(self) -> None:
        """The frame from :meth:`pop` is out of the process (io thread): its bytes are free again."""
        with self._lock:
            self._inflight = None

    def encode(self, buf: memoryview, meta) -> None:
        """Complete a frame in place just before it is sent (nothing by default)."""

    def on_drop(self, meta) -> None:
        pass

    def close(self) -> None:
        """The connection is gone (server side): the queue and its memory map are released."""
        with self._lock:
            self.closed = True
            self._q.clear()
            self._inflight = None
            self._mem = None              # unmapped once the io thread lets go of the frame it was sending
