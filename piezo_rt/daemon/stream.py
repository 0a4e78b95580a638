"""Telemetry over the control socket: a ``stream`` request turns its connection into a subscription.

One daemon thread (``telemetry-stream``) wakes every ``daemon.stream_block_s``, reads
each subscriber's new records straight from the telemetry ring with a cursor of its
own (:func:`piezo_rt.runtime.ring.ring_read`: acquire loads and copies, like
``ring_tail``; it never writes the ring, never touches the loop, never reads a file),
keeps every ``decimate``-th sample (``k % decimate == 0``) of the channels asked for,
and queues one binary block per subscriber. The queue is bounded
(``daemon.stream_queue_blocks``): a subscriber that does not keep up loses the oldest
blocks, and every block it does get carries how many it lost so far. The control
socket's io thread sends the blocks (:class:`piezo_rt.daemon.subscription.Subscription`).

The wire format is specified in ``docs/stream.md``; :data:`HEADER` is the block header.
"""

from __future__ import annotations

import logging
import math
import struct
import threading

import numpy as np

from ..errors import RequestError
from ..runtime import layout as rl
from ..runtime.ring import ring_read
from .subscription import Subscription

log = logging.getLogger(__name__)

#: the first bytes of every block
MAGIC = b"PZST"
#: version of the wire format (docs/stream.md)
VERSION = 1
#: block header, little-endian: magic, version, header bytes, flags, fields, count, decimate, payload bytes,
#: sequence, first k, lost blocks, lost samples, skipped records
HEADER = struct.Struct("<4sHHHHIIIQqQQQ")
HEADER_FIELDS = ("magic", "version", "header_bytes", "flags", "n_fields", "count", "decimate", "payload_bytes",
                 "seq", "first_k", "lost_blocks", "lost_samples", "skipped")
#: flag bits of a block: the last block of the stream (count 0; the connection closes after it)
FLAG_END = 1
#: most samples in one block (a backlog or a slow tick is cut into blocks of at most this many)
MAX_BLOCK_SAMPLES = 4096
#: most decimation a subscriber may ask for
MAX_DECIMATE = 10 ** 6

assert HEADER.size == 64


class StreamSubscription(Subscription):
    """One subscriber: its channels, decimation, ring cursor and counters; the queue is the base class's.

    Its budget is ``max_blocks`` blocks of one ``block_s`` tick each (the bytes
    :meth:`StreamHub.budget_bytes` gives), so a backlog larger than that loses its oldest blocks. The
    header is packed into the frame when the io thread sends the block, so it carries the losses up to
    that moment.
    """

    def __init__(self, fields, cols, decimate, cursor, max_blocks, budget_bytes):
        self.fields, self.cols, self.decimate, self.cursor = tuple(fields), np.asarray(cols), int(decimate), cursor
        super().__init__(max_blocks, budget_bytes)
        self.seq = 0
        self.lost_samples = 0        # samples in the blocks dropped from the queue
        self.skipped = 0             # ring records overwritten before this stream read them

    def encode(self, buf, meta) -> None:
        seq, first_k, count, flags = meta
        HEADER.pack_into(buf, 0, MAGIC, VERSION, HEADER.size, flags, len(self.fields), count, self.decimate,
                         len(buf) - HEADER.size, seq, first_k, self.dropped, self.lost_samples, self.skipped)

    def on_drop(self, meta) -> None:
        self.lost_samples += meta[2]

    def push_block(self, rows) -> None:
        n, nf = len(rows), len(self.fields)

        def fill(buf):
            out = np.frombuffer(buf, dtype="<f8", count=n * nf, offset=HEADER.size).reshape(n, nf)
            np.take(rows, self.cols, axis=1, out=out, mode="clip")    # clip: no buffer

        self.push(HEADER.size + 8 * n * nf, fill, (self.seq, int(rows[0, rl.F_K]), n, 0))
        self.seq += 1

    def push_end(self) -> None:
        self.push(HEADER.size, lambda buf: None, (self.seq, -1, 0, FLAG_END))
        self.seq += 1
        self.end()


class StreamHub:
    """The streaming thread and its subscribers.

    Parameters
    ----------
    ring : piezo_rt.runtime.ring.Ring
        The loop's telemetry ring (read only).
    sample_rate_hz : float
    block_s : float
        How often each subscriber gets a block (``daemon.stream_block_s``).
    max_blocks : int
        Queue bound per subscriber (``daemon.stream_queue_blocks``).
    """

    def __init__(self, ring, sample_rate_hz, block_s=0.02, max_blocks=64):
        self.ring = ring
        self.sample_rate_hz = float(sample_rate_hz)
        self.block_s = float(block_s)
        self.max_blocks = int(max_blocks)
        self._subs: list[StreamSubscription] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._buf = np.empty((MAX_BLOCK_SAMPLES, rl.N_FIELDS))
        self._thread = None
        self._ended = False

    @property
    def ring_s(self) -> float:
        """Seconds of samples a backlog may reach back (the ring, less one record)."""
        return (self.ring.capacity - 1) / self.sample_rate_hz

    def budget_bytes(self, n_fields: int, decimate: int, max_blocks: int) -> int:
        """Bytes of a subscriber's queue: ``max_blocks`` blocks of one ``block_s`` tick of ``n_fields`` channels
        at ``decimate`` (room for two of the largest blocks, :data:`MAX_BLOCK_SAMPLES`, at least)."""
        tick = math.ceil(self.block_s * self.sample_rate_hz / decimate)
        return max(max_blocks * (HEADER.size + 8 * n_fields * tick), 2 * (HEADER.size + 8 * n_fields * MAX_BLOCK_SAMPLES))

    def queues(self) -> list:
        """Each subscriber's queue now: ``queued_bytes``, ``budget_bytes``, ``dropped`` (``status`` ``stream_queues``)."""
        with self._lock:
            subs = [s for s in self._subs if not s.closed]
        return [{"queued_bytes": s.queued_bytes, "budget_bytes": s.budget_bytes, "dropped": s.dropped} for s in subs]

    @property
    def subscribers(self) -> int:
        with self._lock:
            return sum(1 for s in self._subs if not s.closed)

    def subscribe(self, channels=None, decimate=1, backlog_s=0.0, queue_blocks=None):
        """A new subscription from a ``stream`` request's arguments; returns ``(subscription, reply)``.

        Raises :class:`~piezo_rt.errors.RequestError` naming the argument and what is allowed.
        """
        if self._ended:
            raise RequestError("stream: the daemon is stopping")
        if channels is None:
            channels = list(rl.FIELDS)
        if isinstance(channels, str):
            channels = [channels]
        if not isinstance(channels, (list, tuple)) or not all(isinstance(c, str) for c in channels):
            raise RequestError("stream: channels must be a list of telemetry field names", key="channels",
                               allowed=f"names from {', '.join(rl.FIELDS)}")
        bad = [c for c in channels if c not in rl.FIELDS]
        if bad:
            raise RequestError(f"stream: channel {bad[0]!r} is not allowed: must be one of {', '.join(rl.FIELDS)}",
                               key="channels", allowed=f"one of {', '.join(rl.FIELDS)}")
        fields = ["k"] + [c for i, c in enumerate(channels) if c != "k" and c not in channels[:i]]
        if isinstance(decimate, bool) or not isinstance(decimate, int) or not 1 <= decimate <= MAX_DECIMATE:
            raise RequestError(f"stream: decimate {decimate!r} is not allowed: must be an integer in [1, {MAX_DECIMATE}]",
                               key="decimate", allowed=f"an integer in [1, {MAX_DECIMATE}]")
        if isinstance(backlog_s, bool) or not isinstance(backlog_s, (int, float)) or not math.isfinite(backlog_s) \
                or backlog_s < 0:
            raise RequestError(f"stream: backlog_s {backlog_s!r} is not allowed: must be >= 0 s (at most the ring's "
                               f"{self.ring_s:g} s are there)", key="backlog_s", allowed=">= 0 s")
        if queue_blocks is None:
            queue_blocks = self.max_blocks
        if isinstance(queue_blocks, bool) or not isinstance(queue_blocks, int) or \
                not 1 <= queue_blocks <= self.max_blocks:
            raise RequestError(f"stream: queue_blocks {queue_blocks!r} is not allowed: must be an integer in [1, "
                               f"{self.max_blocks}] (daemon.stream_queue_blocks)", key="queue_blocks",
                               allowed=f"an integer in [1, {self.max_blocks}]")
        written = int(self.ring.idx[rl.I_WRITTEN])
        back = min(int(round(min(float(backlog_s), self.ring_s) * self.sample_rate_hz)), self.ring.capacity - 1)
        cursor = max(0, written - back)
        cols = [rl.FIELDS.index(f) for f in fields]
        sub = StreamSubscription(fields, cols, decimate, cursor, queue_blocks,
                                 self.budget_bytes(len(fields), decimate, queue_blocks))
        now_k = None
        if written:
            last = self.ring.tail(1)
            now_k = int(last[0, rl.F_K]) if len(last) else None
        reply = {"stream": {
            "version": VERSION, "fields": fields, "dtype": "<f8", "decimate": decimate,
            "sample_rate_hz": self.sample_rate_hz, "block_s": self.block_s, "queue_blocks": queue_blocks,
            "backlog_s": back / self.sample_rate_hz, "now_k": now_k,
            "header": {"struct": HEADER.format, "bytes": HEADER.size, "fields": list(HEADER_FIELDS),
                       "magic": MAGIC.decode(), "flag_end": FLAG_END},
        }}
        with self._lock:
            if self._ended:
                raise RequestError("stream: the daemon is stopping")
            self._subs.append(sub)
        return sub, reply

    # -- the thread ----------------------------------------------------------

    def start(self) -> "StreamHub":
        self._thread = threading.Thread(target=self._run, name="telemetry-stream", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.block_s):
            try:
                self.poll()
            except Exception:  # noqa: BLE001 - a bug must not end the streaming of the others
                log.exception("telemetry stream failed")

    def poll(self) -> None:
        """Queue every subscriber's new records (one pass)."""
        with self._lock:
            self._subs = [s for s in self._subs if not s.closed]
            subs = list(self._subs)
        for sub in subs:
            self._feed(sub)

    def _feed(self, sub: StreamSubscription) -> None:
        buf = self._buf
        while not sub.closed:
            first, n = ring_read(self.ring.data, self.ring.idx, sub.cursor, buf)
            if first > sub.cursor:
                sub.skipped += first - sub.cursor
            sub.cursor = first + n
            if n == 0:
                return
            rows = buf[:n]
            if sub.decimate > 1:
                rows = rows[np.fmod(rows[:, rl.F_K], sub.decimate) == 0]
            if len(rows):
                sub.push_block(rows)
            if n < buf.shape[0]:
                return

    def stop(self) -> None:
        """Stop the thread, queue what the loop wrote last, and end every stream (an END block each)."""
        with self._lock:
            self._ended = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.poll()
        with self._lock:
            subs, self._subs = list(self._subs), []
        for sub in subs:
            sub.push_end()
