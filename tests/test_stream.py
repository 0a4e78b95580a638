"""The telemetry stream without a daemon: a ring fed from Python, the StreamHub, the ControlServer's
subscriptions and the client's Stream (wire format: docs/stream.md)."""

import os
import shutil
import socket
import struct
import tempfile
import time

import numpy as np
import pytest

from piezo_rt.daemon import connection, server
from piezo_rt.daemon.framing import refusal
from piezo_rt.errors import RequestError
from piezo_rt.daemon.client import Stream, Trigger
from piezo_rt.daemon.stream import FLAG_END, HEADER, HEADER_FIELDS, MAGIC, StreamHub
from piezo_rt.errors import UsageError
from piezo_rt.runtime import layout as rl
from piezo_rt.runtime import recfile as trf
from piezo_rt.runtime import ring as tring

RATE = 1000.0
TIMEOUT_S = 30.0


@pytest.fixture
def sockdir():
    d = tempfile.mkdtemp(prefix="pzs-", dir="/tmp")
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _push(ring, k0, n):
    """n records k0.. with y_nm = 2k, yr_nm = 3k, flags = 1 on every 7th (as the loop would push them)."""
    for k in range(k0, k0 + n):
        tring.ring_push(ring.data, ring.idx, float(k), k / RATE, 2.0 * k, 3.0 * k, -1.0 * k, 0.001 * k, 0.0,
                     0.0, 0.0, 0.0, 0.0, 1.0 if k % 7 == 0 else 0.0, 5.0)
        ring.idx[rl.I_CONSUMED] = ring.idx[rl.I_WRITTEN]    # as if the writer kept up


class Rig:
    """A ControlServer whose handler subscribes to a StreamHub on a ring the test fills (poll by hand)."""

    def __init__(self, path, capacity=4096, max_blocks=8, max_clients=16, max_streams=8, idle_timeout_s=10.0):
        self.ring = tring.Ring(capacity)
        self.hub = StreamHub(self.ring, RATE, block_s=0.01, max_blocks=max_blocks)
        self.server = server.ControlServer(path, self.handle, max_clients=max_clients, max_streams=max_streams,
                                           idle_timeout_s=idle_timeout_s).start()
        self.path = path
        self.subs = []                 # every subscription the hub made

    def handle(self, req):
        if req["cmd"] == "stream":
            sub, reply = self.hub.subscribe(req.get("channels"), req.get("decimate", 1), req.get("backlog_s", 0.0),
                                            req.get("queue_blocks"))
            self.subs.append(sub)
            return server.Subscribe(reply, sub)
        return {"pong": True}

    def stream(self, **req):
        conn = connection.Connection(self.path, 10.0)
        reply = conn.call({"cmd": "stream", **req}, timeout_s=10.0)
        if not reply["ok"]:
            conn.close()
            raise refusal(reply)
        return Stream(conn, reply["stream"])

    def close(self):
        self.hub.stop()
        self.server.close()


@pytest.fixture
def rig(sockdir):
    rigs = []

    def make(**kw):
        r = Rig(os.path.join(sockdir, f"s{len(rigs)}.sock"), **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def _wait(pred, what):
    deadline = time.monotonic() + TIMEOUT_S
    while not pred():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_blocks_carry_the_channels_decimated_with_k(rig):
    r = rig()
    s = r.stream(channels=["yr_nm", "y_nm", "yr_nm"], decimate=3)
    assert s.fields == ("k", "yr_nm", "y_nm") and s.decimate == 3 and s.sample_rate_hz == RATE
    _push(r.ring, 0, 1000)
    r.hub.poll()
    got = []
    while sum(len(b) for b in got) < 334:
        got.append(s.read(timeout_s=TIMEOUT_S))
    d = np.concatenate(got)
    np.testing.assert_array_equal(d["k"], np.arange(0, 1000, 3, dtype=float))
    np.testing.assert_array_equal(d["yr_nm"], 3.0 * d["k"])
    np.testing.assert_array_equal(d["y_nm"], 2.0 * d["k"])
    assert s.header["seq"] == len(got) - 1 and s.lost_blocks == 0 and s.skipped == 0
    assert all(len(b) <= 4096 for b in got)
    s.close()


def test_the_wire_format_by_hand(rig):
    """A raw socket reader of docs/stream.md: one JSON line, then 64-byte headers and float64 payloads."""
    r = rig()
    _push(r.ring, 0, 50)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.settimeout(TIMEOUT_S)
        c.connect(r.path)
        c.sendall(b'{"cmd":"stream","channels":["e_nm"],"backlog_s":0.02}\n')
        buf = b""
        while b"\n" not in buf:
            buf += c.recv(65536)
        line, buf = buf.split(b"\n", 1)
        import json
        info = json.loads(line)["stream"]
        assert info["fields"] == ["k", "e_nm"] and info["header"]["bytes"] == 64
        assert struct.calcsize(info["header"]["struct"]) == 64 and info["header"]["fields"] == list(HEADER_FIELDS)
        r.hub.poll()
        while len(buf) < 64:
            buf += c.recv(65536)
        h = dict(zip(HEADER_FIELDS, struct.unpack(info["header"]["struct"], buf[:64])))
        assert h["magic"] == MAGIC and h["version"] == 1 and h["flags"] == 0 and h["n_fields"] == 2
        assert h["count"] == 20 and h["first_k"] == 30 and h["payload_bytes"] == 20 * 2 * 8   # the last 20 ms
        while len(buf) < 64 + h["payload_bytes"]:
            buf += c.recv(65536)
        rows = np.frombuffer(buf[64:64 + h["payload_bytes"]], "<f8").reshape(-1, 2)
        np.testing.assert_array_equal(rows[:, 0], np.arange(30, 50))
        np.testing.assert_array_equal(rows[:, 1], -rows[:, 0])


def test_a_slow_subscriber_loses_the_oldest_blocks_and_is_told(rig):
    r = rig(capacity=1 << 16, max_blocks=4)
    s = r.stream()                                       # all 13 fields: 8 * 14 * 4096 = 459 kB a full block
    for i in range(40):                                  # 40 blocks while the subscriber reads nothing
        _push(r.ring, i * 4096, 4096)
        r.hub.poll()
    _wait(lambda: r.hub._subs[0].dropped > 0, "dropped blocks")
    blocks, seqs, lost = [], [], []
    while True:
        b = s.read(timeout_s=TIMEOUT_S)
        blocks.append(b)
        seqs.append(s.header["seq"])
        lost.append((s.lost_blocks, s.lost_samples))
        if s.header["seq"] == 39:
            break
    assert seqs == sorted(seqs) and seqs[-1] == 39
    missing = 40 - len(seqs)
    assert missing > 0 and s.lost_blocks == missing, (seqs, lost)
    assert s.lost_samples == 4096 * missing
    # every block says what was lost before it was sent: the counts never go down
    assert all(a <= b for a, b in zip(lost, lost[1:]))
    # what did come is whole and in order (the newest blocks are kept)
    k = np.concatenate(blocks)["k"]
    assert np.all(np.diff(k) > 0) and k[-1] == 40 * 4096 - 1
    s.close()


def test_a_stream_falling_a_ring_behind_counts_the_records_skipped(rig):
    r = rig(capacity=1024)
    s = r.stream(channels=["y_nm"])
    _push(r.ring, 0, 5000)                               # five rings' worth before the hub reads
    r.hub.poll()
    b = s.read(timeout_s=TIMEOUT_S)
    assert s.skipped == 5000 - 1023 and b["k"][0] == 5000 - 1023
    s.close()


def test_streams_have_a_limit_of_their_own_and_are_never_idle_closed(rig):
    r = rig(max_clients=2, max_streams=2, idle_timeout_s=0.2)
    s1 = r.stream(channels=["y_nm"])
    s2 = r.stream(channels=["y_nm"])
    _wait(lambda: r.server.subscribers == 2, "two subscribers")
    with pytest.raises(RequestError, match=r"too many streams: at most 2 .*daemon.max_streams"):
        r.stream(channels=["y_nm"])                      # refused
    idle = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(2)]
    for c in idle:                                       # max_clients idle control connections besides
        c.connect(r.path)
    _wait(lambda: r.server.control_clients == 2, "two idle connections")
    reply = connection.request(r.path, {"cmd": "ping"}, timeout_s=10.0)
    assert reply == {"pong": True, "ok": True}           # control gets in: an idle one gave its place
    for c in idle:
        c.close()
    time.sleep(0.6)                                      # > idle_timeout_s: a request connection would be closed
    _push(r.ring, 0, 10)
    r.hub.poll()
    assert len(s1.read(timeout_s=TIMEOUT_S)) == 10 and len(s2.read(timeout_s=TIMEOUT_S)) == 10
    s1.close()                                           # EOF unsubscribes: its place is free again
    _wait(lambda: r.server.subscribers == 1, "the closed subscription to go")
    _wait(lambda: r.hub.subscribers == 1, "the hub to drop it")
    s3 = r.stream(channels=["y_nm"])
    assert connection.request(r.path, {"cmd": "ping"}, timeout_s=10.0)["pong"] is True
    s2.close()
    s3.close()


def test_a_silent_subscriber_holds_its_queue_budget_and_no_more(rig):
    """Frames the socket does not take stay in the queue (the one being sent included), bounded by queue_blocks;
    the bytes go when the subscriber does."""
    max_blocks = 6
    r = rig(capacity=1 << 16, max_blocks=max_blocks)
    silent = []
    for _ in range(3):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.settimeout(TIMEOUT_S)
        c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # a reader that takes nothing more
        c.connect(r.path)
        c.sendall(b'{"cmd":"stream"}\n')
        line = b""
        while not line.endswith(b"\n"):
            line += c.recv(1)
        assert b'"ok":true' in line
        silent.append(c)
    _wait(lambda: r.server.subscribers == 3, "three subscribers")
    subs = list(r.subs)
    block_bytes = HEADER.size + 100 * rl.N_FIELDS * 8              # 100 samples of every field
    k = 0
    for _ in range(200):                                            # 20 000 samples: far beyond the queue
        _push(r.ring, k, 100)
        k += 100
        r.hub.poll()
        for sub in subs:
            assert sub.queued_items <= max_blocks
            assert sub.queued_bytes <= max_blocks * block_bytes
    _wait(lambda: all(sub.queued_items == max_blocks for sub in subs), "the queues to fill")
    assert all(sub.dropped > 0 for sub in subs)
    for c in silent:
        c.close()
    _wait(lambda: r.server.subscribers == 0, "the subscribers to go")
    assert all(sub.queued_bytes == 0 for sub in subs)


def test_stop_ends_every_stream_after_its_last_records(rig):
    r = rig()
    s = r.stream(channels=["y_nm"])
    _push(r.ring, 0, 30)
    r.hub.stop()                                         # the daemon's way out: last records, then END
    b = s.read(timeout_s=TIMEOUT_S)
    assert len(b) == 30
    assert s.read(timeout_s=TIMEOUT_S) is None and s.ended and s.header["flags"] & FLAG_END
    with pytest.raises(RequestError, match="stopping"):
        r.stream(channels=["y_nm"])


@pytest.mark.parametrize("req, key", [({"channels": ["nope"]}, "channels"), ({"decimate": 0}, "decimate"),
                                      ({"decimate": 2.5}, "decimate"), ({"backlog_s": -1}, "backlog_s"),
                                      ({"queue_blocks": 9}, "queue_blocks")])
def test_bad_stream_requests_are_refused_with_the_key(rig, req, key):
    r = rig()
    reply = connection.request(r.path, {"cmd": "stream", **req}, timeout_s=10.0)
    assert reply["ok"] is False and reply["key"] == key and reply["allowed"], reply
    assert r.server.subscribers == 0


def test_backlog_starts_in_the_past(rig):
    r = rig(capacity=4096)
    _push(r.ring, 0, 3000)
    s = r.stream(channels=["y_nm"], backlog_s=1.0)       # 1000 samples back
    r.hub.poll()
    b = s.read(timeout_s=TIMEOUT_S)
    assert b["k"][0] == 2000 and s.backlog_s == 1.0 and s.now_k == 2999
    s.close()


def test_ring_read_matches_ring_tail_and_never_reads_overwritten_rows():
    ring = tring.Ring(100)
    _push(ring, 0, 250)
    out = np.empty((500, rl.N_FIELDS))
    first, n = tring.ring_read(ring.data, ring.idx, 0, out)
    assert (first, n) == (151, 99)
    np.testing.assert_array_equal(out[:n], ring.tail(99))
    first, n = tring.ring_read(ring.data, ring.idx, 240, out)
    assert (first, n) == (240, 10) and out[0, rl.F_K] == 240
    assert tring.ring_read(ring.data, ring.idx, 250, out) == (250, 0)



def test_the_seqlock_check_drops_rows_the_producer_overwrote_during_the_copy():
    """The copy both readers share: rows copied while the producer moved on past them are dropped, the rest
    shifted to the front (a producer 3 records further than at the copy's start overwrote records 2 and 3)."""
    ring = tring.Ring(8)
    _push(ring, 0, 10)                          # records 3..9 are in the ring (capacity - 1 readable)
    out = np.empty((8, rl.N_FIELDS))
    first, n = tring.copy_checked(ring.data, ring.idx, 3, 5, out)
    assert (first, n) == (3, 5) and out[:n, rl.F_K].tolist() == [3, 4, 5, 6, 7]
    _push(ring, 10, 3)                          # now at 13: records <= 5 are no longer trustworthy
    first, n = tring.copy_checked(ring.data, ring.idx, 3, 5, out)
    assert (first, n) == (6, 2) and out[:n, rl.F_K].tolist() == [6, 7]
    assert tring.copy_checked(ring.data, ring.idx, 3, 2, out) == (5, 0)      # all of it overwritten

# ----------------------------------------------------------------------------- triggers (no eval)
@pytest.mark.parametrize("text, field, op, value", [("trip", "flags", "trip", 16), ("late", "flags", "late", 1),
                                                    ("e_nm>50", "e_nm", ">", 50.0), (" y_nm <= -1.5e3 ", "y_nm", "<=", -1500.0),
                                                    ("latency_us>=100", "latency_us", ">=", 100.0),
                                                    ("flags!=0", "flags", "!=", 0.0)])
def test_trigger_conditions(text, field, op, value):
    t = Trigger(text)
    assert (t.field, t.op, t.value) == (field, op, value)


@pytest.mark.parametrize("text", ["__import__('os').system('true')>1", "e_nm>50 or 1", "e_nm>>5", "e_nm>nan",
                                  "e_nm>inf", "nope>1", "e_nm", "e_nm>1>2", "abs(e_nm)>1", "e_nm > 1e999", ""])
def test_trigger_refuses_anything_else(text):
    with pytest.raises(UsageError):
        Trigger(text)


def test_trigger_finds_the_first_sample():
    d = np.zeros(10, trf.RECORD_DTYPE)
    d["e_nm"] = [0, 1, 60, 2, 70, 0, 0, 0, 0, 0]
    d["flags"][5] = 16 | 1
    assert Trigger("e_nm>50").first(d) == 2
    assert Trigger("trip").first(d) == 5 and Trigger("late").first(d) == 5
    assert Trigger("e_nm<-1").first(d) is None


# ----------------------------------------------------------------------------- the live scope, without a display
def test_live_scope_rolls_pauses_and_autoscales(rig):
    from matplotlib.figure import Figure
    from piezo_rt.daemon.client import Client
    from piezo_rt.tools import scope

    r = rig(capacity=1 << 15)
    handle = r.handle
    r.server.handler = lambda req: {"sample_rate_hz": RATE, "state": "running"} if req["cmd"] == "status" \
        else handle(req)
    sc = scope.LiveScope(Client(socket=r.path), Figure(), window_s=2.0, decimate=1)
    try:
        _push(r.ring, 0, 1000)
        r.hub.poll()
        _wait(lambda: len(sc.data()) == 1000, "the first second")
        sc.update()
        x, y = sc.lines["y_nm"].get_data()
        np.testing.assert_array_equal(y, 2.0 * np.arange(1000))
        lim = sc.axes[0].get_ylim()
        sc.on_key(" ")                                   # pause: the view stays, the stream goes on
        _push(r.ring, 1000, 4000)
        r.hub.poll()
        _wait(lambda: sc.data()["k"][-1] == 4999, "the rest")
        sc.update()
        assert len(sc.lines["y_nm"].get_data()[1]) == 1000
        sc.on_key(" ")                                   # resume: the rolling window, 2 s = 2000 samples
        sc.update()
        k = sc.data()["k"]
        assert k[-1] == 4999 and 2000 <= len(k) <= 2000 + 4096
        x, y = sc.lines["y_nm"].get_data()
        assert y[-1] == 2.0 * 4999 and sc.axes[0].get_xlim()[1] == pytest.approx(4.999)
        assert sc.axes[0].get_ylim() != lim               # autoscaled to the new data
        sc.on_key("a")                                   # autoscale off: the limits stay
        lim = sc.axes[0].get_ylim()
        _push(r.ring, 5000, 3000)
        r.hub.poll()
        _wait(lambda: sc.data()["k"][-1] == 7999, "more")
        sc.update()
        assert sc.axes[0].get_ylim() == lim and sc.lines["y_nm"].get_data()[1][-1] == 2.0 * 7999
        late = sc.lines["late"].get_data()[0]
        assert len(late) > 0                             # flags bit 1 on every 7th sample: marked
    finally:
        sc.close()
