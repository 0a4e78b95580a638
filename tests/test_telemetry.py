"""Tests of the telemetry modules (piezo_rt.runtime ring, recfile, writer, reader, summary): ring buffer, crash-safe
.npy writer, reader, metrics."""

import errno
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings

import numpy as np
import pytest
from numba import njit

from piezo_rt.control import layout as FL
from piezo_rt.errors import UsageError
from piezo_rt.daemon import client as DC
from piezo_rt.runtime import layout as RL
from piezo_rt.runtime import reader as RD
from piezo_rt.runtime import recfile as RF
from piezo_rt.runtime import summary as SM
from piezo_rt.runtime import writer as W
from piezo_rt.runtime.atomic import load_acquire
from piezo_rt.runtime.layout import FIELDS, I_CONSUMED, I_HIGH_WATER, I_WRITTEN, N_FIELDS
from piezo_rt.runtime.recfile import RECORD_DTYPE
from piezo_rt.runtime.ring import Ring, ring_copy, ring_push, ring_release
from piezo_rt.runtime.writer import TelemetryWriter


@njit(nogil=True)
def ring_free(data, idx):
    """Free rows of the ring (test producers spin on it)."""
    return data.shape[0] - (load_acquire(idx, 0) - load_acquire(idx, 1))


def _push_k(ring, k, **kw):
    vals = [0.0] * N_FIELDS
    vals[RL.F_K] = k
    for name, v in kw.items():
        vals[FIELDS.index(name)] = v
    return bool(ring_push(ring.data, ring.idx, *vals))


@njit(nogil=True)
def _produce(data, idx, k0, n, backpressure):
    """Numba producer: pushes records k0..k0+n-1 with fields derived from k."""
    dropped = 0
    for k in range(k0, k0 + n):
        if backpressure:
            while ring_free(data, idx) == 0:
                pass
        ok = ring_push(data, idx, k, k * 1e-4, 2.0 * k, 2.0 * k + 1.0, -1.0,
                       0.5 * k, 0.0, 1.0, 2.0, 3.0, 4.0, float(k % 32), 10.0 + k % 7)
        if not ok:
            dropped += 1
    return dropped


def test_layout_constants():
    assert FIELDS == ("k", "t_s", "y_nm", "yr_nm", "e_nm", "u_v", "sigma_hat",
                      "e_hat0", "e_hat1", "e_hat2", "e_hat3", "flags", "latency_us")
    assert N_FIELDS == 13
    assert RECORD_DTYPE.names == FIELDS and RECORD_DTYPE.isnative
    # as a user reads it: k an int64, flags an integer bitmask, t_s a float64 (a float32 after an hour of
    # clock resolves 0.24 ms, more than a sample), the rest float32 (100 µm in float32 resolves < 0.01 nm)
    assert RECORD_DTYPE["k"] == np.dtype("<i8") and RECORD_DTYPE["t_s"] == np.dtype("<f8")
    assert np.issubdtype(RECORD_DTYPE["flags"], np.integer) and RECORD_DTYPE["flags"].itemsize == 2
    assert all(RECORD_DTYPE[n] == np.dtype("<f4") for n in FIELDS if n not in ("k", "t_s", "flags"))
    assert RECORD_DTYPE.itemsize == 58 and RECORD_DTYPE.itemsize <= 0.56 * 13 * 8    # the disk per hour: 56 %
    assert np.spacing(np.float32(1e5)) <= 0.01 and np.spacing(np.float32(10.0)) <= 1e-6
    assert np.spacing(np.float64(3600.0)) < 1e-9 < np.spacing(np.float32(3600.0))
    assert {n: t for n, _, t in RL.RECORD_FIELDS} == {n: RECORD_DTYPE[n].str for n in FIELDS}   # one home
    for i, name in enumerate(FIELDS):
        assert getattr(RL, "F_" + name.upper()) == i
    assert (FL.FLAG_LATE, FL.FLAG_CLAMPED, FL.FLAG_SLEW, FL.FLAG_RAMP, FL.FLAG_TRIP) == \
        (1, 2, 4, 8, 16)
    assert set(RL.UNITS) == set(FIELDS)


def test_ring_wraparound_in_order():
    ring = Ring(5)
    out = np.empty((3, N_FIELDS))
    got = []
    k = 0
    for _ in range(20):               # many laps around a 5-slot ring
        for _ in range(3):
            assert _push_k(ring, k)
            k += 1
        n = ring_copy(ring.data, ring.idx, out)
        assert n == 3
        got.extend(out[:n, RL.F_K])
        ring_release(ring.idx, n)
    assert got == list(range(60))
    assert int(ring.idx[I_WRITTEN]) == 60 and int(ring.idx[I_CONSUMED]) == 60 and ring.overruns == 0
    assert int(ring.idx[I_HIGH_WATER]) == 3


def test_ring_copy_partial_and_wrap():
    ring = Ring(4)
    out2 = np.empty((2, N_FIELDS))
    for k in range(3):
        _push_k(ring, k)
    assert ring_copy(ring.data, ring.idx, out2) == 2        # limited by out
    ring_release(ring.idx, 2)
    for k in range(3, 6):                                    # wraps rows 3, 0, 1
        assert _push_k(ring, k)
    out = np.empty((8, N_FIELDS))
    n = ring_copy(ring.data, ring.idx, out)
    assert list(out[:n, RL.F_K]) == [2, 3, 4, 5]


def test_overrun_accounting_drops_newest():
    ring = Ring(4)
    results = [_push_k(ring, k) for k in range(10)]
    assert results == [True] * 4 + [False] * 6
    assert int(ring.idx[I_WRITTEN]) == 4 and ring.overruns == 6 and int(ring.idx[I_WRITTEN] - ring.idx[I_CONSUMED]) == 4
    assert int(ring.idx[I_HIGH_WATER]) == 4
    out = np.empty((2, N_FIELDS))
    assert ring_copy(ring.data, ring.idx, out) == 2
    ring_release(ring.idx, 2)
    assert _push_k(ring, 10) and _push_k(ring, 11) and not _push_k(ring, 12)
    assert ring.overruns == 7
    out = np.empty((4, N_FIELDS))
    n = ring_copy(ring.data, ring.idx, out)
    # unconsumed records are never overwritten: oldest kept, newest dropped
    assert list(out[:n, RL.F_K]) == [2, 3, 10, 11]


def test_ring_tail():
    ring = Ring(8)
    assert ring.tail(5).shape == (0, N_FIELDS)
    for k in range(3):
        _push_k(ring, k)
    assert list(ring.tail(5)[:, RL.F_K]) == [0, 1, 2]
    out = np.empty((8, N_FIELDS))
    for k in range(3, 30):              # keep consuming so the ring wraps
        ring_release(ring.idx, ring_copy(ring.data, ring.idx, out))
        _push_k(ring, k)
    assert list(ring.tail(4)[:, RL.F_K]) == [26, 27, 28, 29]
    # at most capacity - 1 rows (the slot being written next is excluded)
    assert list(ring.tail(100)[:, RL.F_K]) == list(range(23, 30))


def test_ring_rejects_bad_capacity():
    with pytest.raises(ValueError):
        Ring(1)


def test_writer_with_numba_producer_records_every_sample(tmp_path):
    n_total = 200_000
    ring = Ring(1024)          # small: many wrap-arounds, producer must wait
    path = tmp_path / "run.npy"
    writer = TelemetryWriter(ring, path, flush_interval_s=0.002,
                             sample_rate_hz=10_000.0).start()
    result = {}

    def producer():
        result["dropped"] = _produce(ring.data, ring.idx, 0, n_total, True)

    th = threading.Thread(target=producer)
    th.start()
    th.join()
    writer.stop()

    assert result["dropped"] == 0 and ring.overruns == 0
    assert writer.records_written == n_total
    a = np.load(path)
    assert a.dtype == RECORD_DTYPE and a.shape == (n_total,)
    k = np.arange(n_total, dtype=np.float64)
    np.testing.assert_array_equal(a["k"], k)
    np.testing.assert_array_equal(a["y_nm"], 2.0 * k)
    np.testing.assert_array_equal(a["yr_nm"], 2.0 * k + 1.0)
    np.testing.assert_array_equal(a["u_v"], 0.5 * k)
    np.testing.assert_array_equal(a["e_hat3"], np.full(n_total, 4.0))
    np.testing.assert_array_equal(a["flags"], k % 32)
    np.testing.assert_array_equal(a["flags"] & 16, (np.arange(n_total) % 32) & 16)   # an integer: & works
    assert a["k"].dtype == np.int64 and a["u_v"].dtype == np.float32
    m = np.load(path, mmap_mode="r")
    np.testing.assert_array_equal(m["k"], k)
    np.testing.assert_array_equal(RD.read(path)["k"], k)


def test_writer_without_backpressure_counts_drops(tmp_path):
    """Real-time behaviour: the producer never waits; every drop is counted."""
    n_total = 100_000
    ring = Ring(64)
    path = tmp_path / "run.npy"
    writer = TelemetryWriter(ring, path, flush_interval_s=0.001).start()
    dropped = _produce(ring.data, ring.idx, 0, n_total, False)
    writer.stop()
    a = np.load(path)
    assert dropped == ring.overruns
    assert len(a) + ring.overruns == n_total
    assert np.all(np.diff(a["k"]) > 0)                  # in order, gaps = drops
    assert int(a["k"][-1] - a["k"][0]) + 1 - len(a) <= ring.overruns


def test_flush_and_stop_drain_everything(tmp_path):
    ring = Ring(16)
    path = tmp_path / "run.npy"
    w = TelemetryWriter(ring, path, flush_interval_s=3600.0).start()
    for k in range(10):
        _push_k(ring, k)
    assert w.flush() == 10
    assert RD.read_header_count(path) == 10 and w.records_written == 10
    for k in range(10, 16):
        _push_k(ring, k)
    w.stop()                                            # drains the rest
    assert list(np.load(path)["k"]) == list(range(16))
    assert int(ring.idx[I_CONSUMED]) == 16
    w.stop()                                            # idempotent


def test_header_fixed_width_parsed_by_numpy(tmp_path):
    ring = Ring(16)
    path = tmp_path / "run.npy"
    with TelemetryWriter(ring, path) as w:
        size0 = os.path.getsize(path)
        assert size0 % 128 == 0                         # header only
        for k in range(5):
            _push_k(ring, k)
        w.flush()
    with open(path, "rb") as f:
        assert np.lib.format.read_magic(f) == (1, 0)
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        assert f.tell() == size0                        # header length unchanged
    assert shape == (5,) and not fortran and dtype == RECORD_DTYPE
    raw = open(path, "rb").read(size0)
    assert b"'shape': (                   5,)" in raw


def test_trailing_bytes_beyond_header_count_ignored(tmp_path):
    """An unfinished flush (data written, header not yet updated) is invisible."""
    ring = Ring(128)
    path = tmp_path / "run.npy"
    with TelemetryWriter(ring, path) as w:
        for k in range(100):
            _push_k(ring, k, y_nm=k * 3.0)
        w.flush()
    ref = np.load(path)
    extra = np.zeros(3, RECORD_DTYPE)
    extra["k"] = [100, 101, 102]
    with open(path, "ab") as f:                         # 3 whole + 1/2 record
        f.write(extra.tobytes())
        f.write(b"\xff" * (RECORD_DTYPE.itemsize // 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # no warning either
        a = np.load(path)
        m = np.load(path, mmap_mode="r")
    assert a.shape == (100,) and m.shape == (100,)
    np.testing.assert_array_equal(a, ref)
    np.testing.assert_array_equal(m, ref)
    np.testing.assert_array_equal(RD.read(path, mmap=True), ref)


def test_header_overclaim_is_recovered_by_read(tmp_path):
    """Power-loss case: header count ahead of the data; read() clamps it."""
    ring = Ring(64)
    path = tmp_path / "run.npy"
    with TelemetryWriter(ring, path) as w:
        for k in range(40):
            _push_k(ring, k)
        w.flush()
    size = os.path.getsize(path)
    with open(path, "r+b") as f:          # drop 10.5 records from the end
        f.truncate(size - 10 * RECORD_DTYPE.itemsize - 4)
    with pytest.raises(ValueError):
        np.load(path)
    a = RD.read(path)
    assert list(a["k"]) == list(range(29))
    assert list(RD.read(path, mmap=True)["k"]) == list(range(29))


def test_sidecar_json(tmp_path):
    ring = Ring(8)
    path = tmp_path / "run.npy"
    meta = {"controller": "ltr-smc", "gains": [1.0, 2.0]}
    TelemetryWriter(ring, path, metadata=meta, sample_rate_hz=10_000.0).stop()
    side = json.loads((tmp_path / "run.npy.json").read_text())
    assert side["fields"] == list(FIELDS)
    assert side["units"]["u_v"] == "V" and side["units"]["y_nm"] == "nm"
    assert side["sample_rate_hz"] == 10_000.0
    assert side["metadata"] == meta
    assert side["flag_bits"]["late"] == 1
    assert RF.sidecar_path(path) == str(path) + ".json"


def test_existing_file_refused_unless_overwrite(tmp_path):
    path = tmp_path / "run.npy"
    TelemetryWriter(Ring(4), path).stop()
    with pytest.raises(FileExistsError):
        TelemetryWriter(Ring(4), path)
    ring = Ring(4)
    _push_k(ring, 7)
    TelemetryWriter(ring, path, overwrite=True).stop()
    assert list(np.load(path)["k"]) == [7]


def test_fsync_interval_path(tmp_path):
    ring = Ring(32)
    path = tmp_path / "run.npy"
    w = TelemetryWriter(ring, path, fsync_interval_s=0.0)
    for k in range(20):
        _push_k(ring, k)
    assert w.flush() == 20
    w.stop()
    assert list(np.load(path)["k"]) == list(range(20))


_CHILD = textwrap.dedent("""
    import sys, time
    from numba import njit
    from piezo_rt.runtime.atomic import load_acquire
    from piezo_rt.runtime.ring import Ring, ring_push
    from piezo_rt.runtime.writer import TelemetryWriter

    @njit(nogil=True, cache=True)
    def ring_free(data, idx):
        return data.shape[0] - (load_acquire(idx, 0) - load_acquire(idx, 1))

    @njit(nogil=True, cache=True)
    def produce(data, idx, k0, n):
        for k in range(k0, k0 + n):
            while ring_free(data, idx) == 0:
                pass
            ring_push(data, idx, k, k * 1e-4, 0.0, 0.0, 0.0, 0.0, 0.0,
                      0.0, 0.0, 0.0, 0.0, 0.0, 1.0)

    ring = Ring(4096)
    w = TelemetryWriter(ring, sys.argv[1], flush_interval_s=0.005).start()
    k = 0
    while True:
        produce(ring.data, ring.idx, k, 997)
        k += 997
        time.sleep(0.0005)
""")


def _stable_count(path):
    """Header count read twice alike (the live writer may be updating it)."""
    prev = RD.read_header_count(path)
    while True:
        cur = RD.read_header_count(path)
        if cur == prev:
            return cur
        prev = cur


@pytest.mark.parametrize("kill_after", [3_000, 40_000])
def test_sigkill_mid_run_leaves_loadable_file(tmp_path, kill_after):
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    path = tmp_path / "run.npy"
    proc = subprocess.Popen([sys.executable, str(script), str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        seen = 0
        deadline = time.monotonic() + 120.0    # hang guard only, not asserted on
        while seen < kill_after:
            assert proc.poll() is None, proc.stderr.read().decode()
            if time.monotonic() > deadline:
                pytest.fail("child never produced telemetry")
            if os.path.exists(path) and os.path.getsize(path) >= 384:
                seen = _stable_count(path)
            time.sleep(0.001)
        committed_before_kill = _stable_count(path)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    a = np.load(path)                                 # loads in one line
    m = np.load(path, mmap_mode="r")
    assert len(a) == len(m) == RD.read_header_count(path)
    # every flush committed before the kill is there, contiguous from k = 0
    assert len(a) >= committed_before_kill >= kill_after
    np.testing.assert_array_equal(a["k"], np.arange(len(a), dtype=np.float64))
    np.testing.assert_array_equal(a["latency_us"], np.ones(len(a)))
    # any bytes beyond the header are at most an unfinished flush
    tail = os.path.getsize(path) - 384 - len(a) * RECORD_DTYPE.itemsize
    assert tail >= 0


def test_window_metrics_values():
    rows = np.zeros((4, N_FIELDS))
    rows[:, RL.F_E_NM] = [3.0, -3.0, 3.0, -3.0]
    rows[:, RL.F_FLAGS] = [0, FL.FLAG_LATE, FL.FLAG_LATE | FL.FLAG_CLAMPED, FL.FLAG_TRIP]
    rows[:, RL.F_LATENCY_US] = [10.0, 20.0, 30.0, 100.0]
    m = SM.window_metrics(rows, span_nm=600.0)
    assert m.n == 4
    assert m.e_rms_nm == pytest.approx(3.0) and m.e_max_nm == pytest.approx(3.0)
    assert m.e_percent == pytest.approx(0.5)
    assert (m.late, m.clamped, m.slew, m.trip) == (2, 1, 0, 1)
    assert m.latency_p50_us == pytest.approx(25.0)
    assert m.latency_max_us == 100.0
    assert 30.0 < m.latency_p99_us <= 100.0
    # same answer from the structured (on-disk) form, default span 625 nm
    s = np.zeros(4, RECORD_DTYPE)
    for name in FIELDS:
        s[name] = rows[:, FIELDS.index(name)]
    m2 = SM.window_metrics(s)
    assert m2.e_percent == pytest.approx(100 * 3.0 / 625.0)
    assert m2.late == 2
    json.dumps(m2.as_dict())


def test_window_metrics_from_ring_tail_and_empty():
    ring = Ring(32)
    for k in range(10):
        _push_k(ring, k, e_nm=2.0, latency_us=5.0,
                flags=FL.FLAG_LATE if k % 5 == 0 else 0)
    m = SM.window_metrics(ring.tail(10))
    assert m.n == 10 and m.late == 2 and m.e_rms_nm == pytest.approx(2.0)
    assert int(ring.idx[I_CONSUMED]) == 0                          # tail does not consume
    e = SM.window_metrics(ring.tail(0))
    assert e.n == 0 and np.isnan(e.e_rms_nm) and e.late == 0
    with pytest.raises(ValueError):
        SM.window_metrics(np.zeros((3, 4)))


# ----------------------------------------------------------------------------- rotation, retention, disk full
ITEM = RECORD_DTYPE.itemsize
HDR = RF.HEADER_LEN


def _push_range(ring, k0, n, rate_hz=1000.0, edge_of=lambda k: k):
    """Records k0.. with y = 2 k; t_s the clock edge's time (``edge_of(k)`` / rate: every edge by default)."""
    for k in range(k0, k0 + n):
        assert _push_k(ring, k, y_nm=2.0 * k, t_s=edge_of(k) / rate_hz)


def _ours(directory):
    return [os.path.basename(f["path"]) for f in W.telemetry_files(directory)]


def _dir_bytes(directory):
    return sum(f["bytes"] for f in W.telemetry_files(directory))


def test_rotation_by_size_and_cap_deletes_oldest_only_ours(tmp_path):
    # a previous run's telemetry (ours, older) and files that are not ours
    old = TelemetryWriter(Ring(64), tmp_path / "20200101T000000-1.npy")
    _push_range(old.ring, 0, 50)
    old.stop()
    # its mtime in 2096 (a clock stepped back since): still older than this run's files
    os.utime(tmp_path / "20200101T000000-1.npy", ns=(4 * 10**18, 4 * 10**18))
    foreign = {
        "daemon.log": b"log line\n",
        "notes.npy": None,                                   # np.save of the same dtype: no sidecar, other header
        "fake.npy": b"\x93NUMPY garbage",                     # our kind of name, not our content
        "fake.npy.json": b'{"file": "fake.npy"}',
    }
    for name, data in foreign.items():
        if data is None:
            np.save(tmp_path / name, np.zeros(3, RECORD_DTYPE))
        else:
            (tmp_path / name).write_bytes(data)
    os.symlink(tmp_path / "20200101T000000-1.npy", tmp_path / "link.npy")
    before = {n: (tmp_path / n).read_bytes() for n in foreign}

    ring = Ring(256)
    file_bytes = HDR + 100 * ITEM
    cap = 4 * file_bytes
    w = TelemetryWriter(ring, tmp_path / "run.npy", file_bytes=file_bytes, max_total_bytes=cap)
    assert "20200101T000000-1.npy" in _ours(tmp_path)   # still fits: only deleted when the cap needs it
    k = 0
    for _ in range(30):                                   # 30 × 70 records: 21 files of 100
        _push_range(ring, k, 70)
        k += 70
        assert w.flush() == 70
        assert _dir_bytes(tmp_path) <= cap                # enforced at every new file, never exceeded
        assert os.path.getsize(w.path) <= file_bytes
    st = w.status()
    w.stop()
    assert st["state"] == "writing" and st["records_written"] == k and st["dropped"] == 0
    assert st["dir_bytes"] == _dir_bytes(tmp_path) <= st["max_total_bytes"] == cap
    ours = _ours(tmp_path)
    assert "20200101T000000-1.npy" not in ours and not (tmp_path / "20200101T000000-1.npy.json").exists()
    # the newest files are kept, oldest deleted first; each loads alone, together contiguous up to the last k
    assert ours == [f"run.{i}.npy" for i in range(21 - len(ours), 21)] and len(ours) == st["files"] >= 3
    ks = np.concatenate([np.load(tmp_path / n)["k"] for n in ours])
    np.testing.assert_array_equal(ks, np.arange(k - len(ks), k, dtype=float))
    assert all(len(np.load(tmp_path / n)) == 100 for n in ours[:-1])
    for name, data in before.items():                     # never deleted nor changed
        assert (tmp_path / name).read_bytes() == data
    assert os.path.islink(tmp_path / "link.npy")
    side = json.loads((tmp_path / (ours[0] + ".json")).read_text())
    assert (side["series"], side["file"], side["sequence"]) == ("run", ours[0], int(ours[0].split(".")[1]))


def test_min_free_stops_and_resumes_into_a_new_file(tmp_path, monkeypatch, caplog):
    free = {"bytes": 10 * RF.MIB}
    monkeypatch.setattr(W, "free_bytes", lambda path: free["bytes"])
    ring = Ring(256)
    w = TelemetryWriter(ring, tmp_path / "run.npy", file_bytes=HDR + 1000 * ITEM, max_total_bytes=10 * RF.MIB,
                        min_free_bytes=2 * RF.MIB, resume_margin_bytes=RF.MIB, retry_interval_s=0.0)
    _push_range(ring, 0, 10)
    assert w.flush() == 10
    free["bytes"] = RF.MIB                                 # below the minimum
    with caplog.at_level(logging.INFO, logger="piezo_rt.runtime.writer"):
        _push_range(ring, 10, 5)
        assert w.flush() == 0
        st = w.status()
        assert st["state"] == "stopped" and st["since_k"] == 10 and "low free space" in st["reason"]
        free["bytes"] = int(2.5 * RF.MIB)                  # above the minimum, not above it plus the margin
        for j in range(3):
            _push_range(ring, 15 + 5 * j, 5)
            assert w.flush() == 0
        assert w.status()["state"] == "stopped" and w.status()["dropped"] == 20
        free["bytes"] = 4 * RF.MIB                         # back above minimum + margin
        _push_range(ring, 30, 5)
        assert w.flush() == 5
    st = w.status()
    assert st["state"] == "writing" and st["reason"] is None and st["since_k"] is None
    assert st["last_stop"]["since_k"] == 10 and st["last_stop"]["resumed_k"] == 30
    assert st["last_stop"]["dropped"] == 20 and st["dropped"] == 20 and st["stops"] == 1
    assert st["file"] == str(tmp_path / "run.1.npy")      # a new file, the stopped one left as it was
    w.stop()
    assert list(np.load(tmp_path / "run.npy")["k"]) == list(range(10))
    assert list(np.load(tmp_path / "run.1.npy")["k"]) == list(range(30, 35))
    msgs = [r.getMessage() for r in caplog.records if r.name == "piezo_rt.runtime.writer"]
    assert sum("telemetry stopped" in m for m in msgs) == 1       # one line per state change
    assert sum("telemetry resumed" in m for m in msgs) == 1


def _enospc_after(monkeypatch, budget_bytes):
    """os.pwrite that writes data (beyond the header) until ``budget_bytes``, then fails with ENOSPC."""
    real = os.pwrite
    left = {"bytes": budget_bytes, "calls": 0}

    def fake(fd, data, offset):
        if offset < HDR:                                  # the header count: overwrites allocated blocks
            return real(fd, data, offset)
        left["calls"] += 1
        if left["bytes"] <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        data = memoryview(data)[:left["bytes"]]
        n = real(fd, data, offset)
        left["bytes"] -= n
        return n

    monkeypatch.setattr(os, "pwrite", fake)
    return left


def test_enospc_mid_block_keeps_every_complete_record(tmp_path, monkeypatch, caplog):
    ring = Ring(512)
    path = tmp_path / "run.npy"
    w = TelemetryWriter(ring, path)
    _push_range(ring, 0, 100)
    assert w.flush() == 100
    _enospc_after(monkeypatch, int(37.5 * ITEM))          # 37 whole records and half of one fit
    with caplog.at_level(logging.WARNING, logger="piezo_rt.runtime.writer"):
        _push_range(ring, 100, 100)
        assert w.flush() == 37                            # no exception
        for j in range(5):                                # the loop keeps running: the ring keeps draining
            _push_range(ring, 200 + 50 * j, 50)
            assert w.flush() == 0
        w.stop()                                          # no exception either
    a = np.load(path)                                     # np.load reads exactly the complete records
    assert RD.read_header_count(path) == len(a) == 137
    np.testing.assert_array_equal(a["k"], np.arange(137, dtype=float))
    np.testing.assert_array_equal(a["y_nm"], 2.0 * np.arange(137))
    assert os.path.getsize(path) == HDR + 137 * ITEM      # the partial record is gone
    st = w.status()
    assert st["state"] == "stopped" and st["since_k"] == 137
    assert "ENOSPC" in st["reason"] and "No space left" in st["reason"]
    assert st["records_written"] == 137 and st["dropped"] == 63 + 250 and ring.overruns == 0
    assert int(ring.idx[I_CONSUMED]) == 450
    warnings_ = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings_) == 1 and "k=137" in warnings_[0].getMessage()
    assert not any(r.exc_info for r in caplog.records)    # no traceback


def test_background_thread_on_enospc_logs_once_and_keeps_draining(tmp_path, monkeypatch, caplog):
    ring = Ring(64)
    w = TelemetryWriter(ring, tmp_path / "run.npy", flush_interval_s=0.001)
    _enospc_after(monkeypatch, 10 * ITEM)
    with caplog.at_level(logging.INFO, logger="piezo_rt.runtime.writer"):
        w.start()
        dropped = _produce(ring.data, ring.idx, 0, 20_000, True)   # back-pressure: hangs if nobody drains
        w.stop()
    assert dropped == 0 and w.records_written == 10 and w.dropped == 20_000 - 10
    assert len(np.load(tmp_path / "run.npy")) == 10
    assert sum(r.levelno >= logging.WARNING for r in caplog.records) == 1
    assert not any(r.exc_info for r in caplog.records)


def test_a_persistent_write_error_does_not_flap(tmp_path, monkeypatch, caplog):
    """Space looks free (statvfs) but writes fail (a quota, a full btrfs): retries stay quiet and leave no files."""
    ring = Ring(64)
    w = TelemetryWriter(ring, tmp_path / "run.npy", retry_interval_s=0.0)
    _push_range(ring, 0, 5)
    w.flush()
    _enospc_after(monkeypatch, 0)
    with caplog.at_level(logging.INFO, logger="piezo_rt.runtime.writer"):
        for j in range(10):                               # each flush tries a new file, and fails writing it
            _push_range(ring, 5 + 10 * j, 10)
            assert w.flush() == 0
        st = w.status()
        assert st["state"] == "stopped" and st["since_k"] == 5 and st["stops"] == 1 and st["dropped"] == 100
        assert st["file"] == str(tmp_path / "run.npy") and st["files"] == 1
        assert sorted(os.listdir(tmp_path)) == ["run.npy", "run.npy.json"]
        monkeypatch.undo()                                # the disk works again
        _push_range(ring, 105, 10)
        assert w.flush() == 10
    st = w.status()
    assert st["state"] == "writing" and st["stops"] == 1
    assert st["last_stop"] == {"since_k": 5, "resumed_k": 105, "reason": st["last_stop"]["reason"], "dropped": 100}
    assert "ENOSPC" in st["last_stop"]["reason"]
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("telemetry stopped" in m for m in msgs) == 1 and sum("telemetry resumed" in m for m in msgs) == 1
    w.stop()
    (newer,) = [n for n in os.listdir(tmp_path) if n.endswith(".npy") and n != "run.npy"]
    assert list(np.load(tmp_path / newer)["k"]) == list(range(105, 115))


def test_errors_at_close_and_start(tmp_path, monkeypatch):
    ring = Ring(64)
    w = TelemetryWriter(ring, tmp_path / "a.npy")
    _push_range(ring, 0, 5)

    def no_fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", no_fsync)
    w.stop()                                              # the fsync at close fails: logged, not raised
    assert len(np.load(tmp_path / "a.npy")) == 5
    monkeypatch.undo()

    # a full directory: the writer starts stopped, no file, status says why
    real_pwrite = os.pwrite

    def full(fd, data, offset):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "pwrite", full)
    w = TelemetryWriter(ring, tmp_path / "b.npy")
    assert w.status()["state"] == "stopped" and "ENOSPC" in w.status()["reason"] and w.path is None
    assert not (tmp_path / "b.npy").exists() and not (tmp_path / "b.npy.json").exists()
    _push_range(ring, 5, 3)
    assert w.flush() == 0 and w.status()["since_k"] == 5 and w.dropped == 3
    w.stop()
    monkeypatch.setattr(os, "pwrite", real_pwrite)

    # below the minimum free space at start: stopped too
    monkeypatch.setattr(W, "free_bytes", lambda path: RF.MIB)
    w = TelemetryWriter(Ring(8), tmp_path / "c.npy", min_free_bytes=2 * RF.MIB)
    assert w.status()["state"] == "stopped" and "low free space" in w.status()["reason"]
    w.stop()

    # an unwritable directory: one clear line (UsageError), no file
    def refuse(path, flags, mode=0o640):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    monkeypatch.setattr(W.paths, "open_file", refuse)
    with pytest.raises(UsageError, match=r"d\.npy: cannot write telemetry: Permission denied"):
        TelemetryWriter(Ring(8), tmp_path / "d.npy")


def test_files_and_sidecars_are_0640_sidecar_atomic(tmp_path):
    old = os.umask(0o022)
    try:
        (tmp_path / "run.npy.json.tmp").write_text("left by a crash")
        ring = Ring(64)
        w = TelemetryWriter(ring, tmp_path / "run.npy", file_bytes=HDR + 10 * ITEM, max_total_bytes=10**6)
        _push_range(ring, 0, 25)
        w.flush()
        w.stop()
    finally:
        os.umask(old)
    names = sorted(os.listdir(tmp_path))
    assert names == ["run.1.npy", "run.1.npy.json", "run.2.npy", "run.2.npy.json", "run.npy", "run.npy.json"]
    for n in names:
        assert (os.stat(tmp_path / n).st_mode & 0o777) == 0o640, n
    assert json.loads((tmp_path / "run.npy.json").read_text())["file"] == "run.npy"


# ----------------------------------------------------------------------------- readers
def _write_file(path, n, ring_cap=8192):
    ring = Ring(ring_cap)
    w = TelemetryWriter(ring, path)
    k = 0
    while k < n:
        m = min(ring_cap, n - k)
        out = np.zeros((m, N_FIELDS))
        out[:, RL.F_K] = np.arange(k, k + m)
        out[:, RL.F_Y_NM] = 2.0 * out[:, RL.F_K]
        ring.data[:m] = out                               # fill the ring directly: fast
        ring.idx[I_WRITTEN] += m
        w.flush()
        ring.idx[:2] = 0
        k += m
    w.stop()


def test_reader_reads_only_the_tail_of_a_large_file(tmp_path, monkeypatch):
    path = tmp_path / "big.npy"
    n = 400_000                                           # 41.6 MB
    _write_file(path, n)
    monkeypatch.setattr(np, "load", lambda *a, **k: pytest.fail("np.load of the whole file"))
    monkeypatch.setattr(RD, "read", lambda *a, **k: pytest.fail("reader.read of the whole file"))
    r = RD.TelemetryReader(path)
    r.seek_k(n - 1000)
    rows = r.read()
    np.testing.assert_array_equal(rows["k"], np.arange(n - 1000, n, dtype=float))
    np.testing.assert_array_equal(rows["y_nm"], 2.0 * rows["k"])
    assert r.bytes_read < 1000 * ITEM + 64 * 1024         # the records asked for, headers, a binary search
    before = r.bytes_read
    assert len(r.read()) == 0 and r.bytes_read - before < 1024   # an idle poll reads the header only
    r.close()


def test_reader_follows_rotation_even_into_deleted_files(tmp_path):
    ring = Ring(512)
    w = TelemetryWriter(ring, tmp_path / "run.npy", file_bytes=HDR + 100 * ITEM, max_total_bytes=3 * (HDR + 100 * ITEM))
    _push_range(ring, 0, 50)
    w.flush()
    r = RD.TelemetryReader(tmp_path / "run.npy")
    r.seek_k(20)
    got = []
    k = 50
    for step in range(40):
        if step % 3 == 0:                                 # the reader falls behind: retention deletes its file
            for _ in range(2):
                _push_range(ring, k, 60)
                k += 60
                w.flush()
        while True:
            rows = r.read(max_records=37)
            if not len(rows):
                break
            got.extend(rows["k"])
    w.stop()
    while len(rows := r.read()):
        got.extend(rows["k"])
    r.close()
    # the deleted files' records came from the open descriptor; the others followed by name
    assert got == list(range(20, k))
    assert not (tmp_path / "run.npy").exists()


def test_record_file_and_sink_checks(tmp_path):
    rf = W.RecordFile(tmp_path)
    a = np.zeros(5, RECORD_DTYPE)
    a["k"] = range(5)
    rf.append(a)
    rf.append(a[:0])
    rf.commit(tmp_path / "out.npy", metadata={"seconds": 1.0})
    assert list(np.load(tmp_path / "out.npy")["k"]) == list(range(5))
    assert sorted(os.listdir(tmp_path)) == ["out.npy", "out.npy.json"]
    assert (os.stat(tmp_path / "out.npy").st_mode & 0o777) == 0o640
    side = json.loads((tmp_path / "out.npy.json").read_text())
    assert side["file"] == "out.npy" and side["kind"] == "record" and side["records"] == 5
    assert side["dtype"] == [list(x) for x in RECORD_DTYPE.descr] and side["metadata"] == {"seconds": 1.0}
    assert _ours(tmp_path) == []                          # a record copy is never taken for telemetry
    # nothing replaced without force: a file, a symbolic link, a sidecar at the name
    (tmp_path / "taken.npy").write_bytes(b"theirs")
    os.symlink(tmp_path / "elsewhere", tmp_path / "link.npy")
    (tmp_path / "side.npy.json").write_text("{}")
    for name in ("taken.npy", "link.npy", "side.npy"):
        rf = W.RecordFile(tmp_path)
        rf.append(a)
        with pytest.raises(FileExistsError):
            rf.commit(tmp_path / name)
        rf.discard()
    assert (tmp_path / "taken.npy").read_bytes() == b"theirs" and not (tmp_path / "elsewhere").exists()
    assert (tmp_path / "side.npy.json").read_text() == "{}" and not (tmp_path / "side.npy").exists()
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    rf = W.RecordFile(tmp_path)
    rf.append(a[:3])
    rf.commit(tmp_path / "taken.npy", force=True)          # --force replaces
    assert list(np.load(tmp_path / "taken.npy")["k"]) == [0, 1, 2]


# ----------------------------------------------------------------------------- record (the CLI side)
class _FakeDaemon:
    """Answers cmd_record's requests like the daemon, writing telemetry (rotating) as the polls go by."""

    def __init__(self, tmp_path, stop_after_polls=None, edge_of=lambda k: k, on_poll=None):
        self.edge_of, self.on_poll = edge_of, on_poll
        self.ring = Ring(4096)
        fb = HDR + 300 * ITEM
        self.w = TelemetryWriter(self.ring, tmp_path / "tel" / "run.npy", file_bytes=fb, max_total_bytes=50 * fb)
        self.k = 0
        self.requests = []
        self.stop_after_polls = stop_after_polls
        self.advance(20_000)                              # history: 66 full files, 50 kept (the cap)
        self.k_record = self.k - 200                      # records k_record.. are in the file before the current one

    def advance(self, n):
        while n > 0:
            m = min(n, 2000)
            _push_range(self.ring, self.k, m, edge_of=self.edge_of)
            self.k += m
            n -= m
            self.w.flush()

    def __call__(self, path, obj, timeout_s=10.0, **kw):
        """``piezo_rt.daemon.connection.request``."""
        from piezo_rt.errors import DaemonNotRunning
        self.requests.append(obj["cmd"])
        if obj["cmd"] == "record":
            self.record_path = self.w.path
            return {"ok": True, "telemetry": self.w.path, "sample": self.k_record, "records_written": self.k,
                    "sample_rate_hz": 1000.0, "telemetry_writer": self.w.status()}
        polls = self.requests.count("status")
        if self.on_poll is not None:
            self.on_poll(polls)
        if self.stop_after_polls is not None and polls > self.stop_after_polls:
            raise DaemonNotRunning(f"no piezo-rt daemon listening on {path}")
        if polls == 2:                                    # a failed request is not the end of the daemon
            return {"ok": False, "error": "internal error: RuntimeError: ..."}
        self.advance(250)
        return {"ok": True, "state": "running", "telemetry_writer": self.w.status()}


def _record_args(out, seconds=2.0):
    import argparse
    return argparse.Namespace(out=None if out is None else str(out), seconds=seconds, socket="/nonexistent.sock",
                              config=None)


def test_record_out_unwritable_fails_before_asking_or_waiting(tmp_path, monkeypatch):
    from piezo_rt.cli import daemon as cd
    from piezo_rt.daemon import connection
    monkeypatch.setattr(connection, "request", lambda *a, **k: pytest.fail("--out must be checked first"))
    with pytest.raises(UsageError, match="no such directory"):
        cd.cmd_record(_record_args(tmp_path / "missing" / "x.npy"))
    with pytest.raises(UsageError, match="no such directory"):
        cd.cmd_record(_record_args(str(tmp_path / "missing") + "/"))
    (tmp_path / "sub").mkdir()
    os.chmod(tmp_path / "sub", 0o777)                     # others may plant files there: refused
    with pytest.raises(UsageError, match="--out .*writable by others"):
        cd.cmd_record(_record_args(tmp_path / "sub" / "x.npy"))

    def cannot(directory):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(W, "RecordFile", cannot)
    with pytest.raises(UsageError, match="--out .*cannot write in .*Permission denied"):
        cd.cmd_record(_record_args(tmp_path / "x.npy"))
    # through the command line: one line, exit 2, no traceback
    p = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "record", "--socket", "/nonexistent.sock",
                        "--out", str(tmp_path / "missing" / "x.npy")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == [f"piezo-rt: error: --out {tmp_path}/missing/x.npy: no such directory "
                                             f"{tmp_path}/missing"]


def test_record_follows_rotation_reading_only_new_records(tmp_path, monkeypatch, capsys):
    from piezo_rt.cli import daemon as cd
    from piezo_rt.daemon import connection
    (tmp_path / "tel").mkdir()
    fake = _FakeDaemon(tmp_path)
    monkeypatch.setattr(connection, "request", fake)
    monkeypatch.setattr(cd.time, "sleep", lambda s: None)
    monkeypatch.setattr(np, "load", lambda *a, **k: pytest.fail("np.load of a telemetry file"))
    readers = []

    class Reader(RD.TelemetryReader):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            readers.append(self)

    monkeypatch.setattr(DC, "TelemetryReader", Reader)
    out = tmp_path / "out"
    out.mkdir()
    # 2000 samples from k0 = 19800: the first 100 are in the file before the current one (found backwards)
    assert cd.cmd_record(_record_args(out, seconds=2.0)) == 0
    monkeypatch.undo()
    k0 = fake.k_record
    files = sorted(os.listdir(out))
    stem = os.path.basename(fake.record_path)[:-4]
    assert stem == "run.66" and files == [f"{stem}-k{k0}.npy", f"{stem}-k{k0}.npy.json"]   # DIR/<stem>-k<first k>.npy
    d = np.load(out / files[0])
    np.testing.assert_array_equal(d["k"], np.arange(k0, k0 + 2000, dtype=float))
    np.testing.assert_array_equal(d["y_nm"], 2.0 * d["k"])
    assert f"wrote 2000 samples (k {k0}..{k0 + 1999})" in capsys.readouterr().out
    # what was read: the records from k0 on, headers, a binary search; not the 15000 records of history before
    (r,) = readers
    assert _dir_bytes(tmp_path / "tel") > 14_000 * ITEM
    assert r.bytes_read < (fake.k - k0) * ITEM + 64 * 1024
    fake.w.stop()


def test_record_when_the_daemon_stops_early_writes_what_there_is(tmp_path, monkeypatch, capsys):
    from piezo_rt.cli import daemon as cd
    from piezo_rt.daemon import connection
    (tmp_path / "tel").mkdir()
    fake = _FakeDaemon(tmp_path, stop_after_polls=3)
    monkeypatch.setattr(connection, "request", fake)
    monkeypatch.setattr(cd.time, "sleep", lambda s: None)
    assert cd.cmd_record(_record_args(tmp_path / "x.npy", seconds=5.0)) == 0
    d = np.load(tmp_path / "x.npy")
    np.testing.assert_array_equal(d["k"], np.arange(fake.k_record, fake.k, dtype=float))
    err = capsys.readouterr().err
    assert f"{5000 - len(d)} of 5000 samples missing: the daemon stopped" in err
    fake.w.stop()


def test_record_seconds_are_sample_clock_time_on_a_machine_that_misses_edges(tmp_path, monkeypatch, capsys):
    """--seconds 2 at 1000 Hz: the 2000 clock edges from the request, not 2000 samples; one edge in five missed."""
    from piezo_rt.cli import daemon as cd
    from piezo_rt.daemon import connection as ipc
    (tmp_path / "tel").mkdir()
    fake = _FakeDaemon(tmp_path, edge_of=lambda k: k + k // 4)    # after every 4 samples the loop misses an edge
    monkeypatch.setattr(ipc, "request", fake)
    monkeypatch.setattr(cd.time, "sleep", lambda s: None)
    assert cd.cmd_record(_record_args(tmp_path / "x.npy", seconds=2.0)) == 0
    d = np.load(tmp_path / "x.npy")
    edge = np.rint(d["t_s"] * 1000.0).astype(np.int64)
    assert d["k"][0] == fake.k_record and np.all(np.diff(d["k"]) == 1)            # nothing lost
    assert edge[-1] - edge[0] <= 1999 and edge[-1] - edge[0] >= 1998              # 2 s of clock, not more
    assert len(d) == 1600                                                          # 4 of every 5 edges
    io = capsys.readouterr()
    assert "wrote 1600 samples" in io.out and "2 s of sample-clock time" in io.out
    assert "the loop missed 400 of the 2000 clock edges" in io.err and "samples missing" not in io.err
    side = json.loads((tmp_path / "x.npy.json").read_text())
    assert side["kind"] == "record" and side["file"] == "x.npy" and side["records"] == 1600
    assert side["metadata"]["clock_edges"] == 2000 and side["metadata"]["missed_edges"] == 400
    assert _ours(tmp_path) == []
    fake.w.stop()


def test_record_refuses_an_existing_out_and_seconds_out_of_range(tmp_path, monkeypatch):
    from piezo_rt.cli import daemon as cd
    from piezo_rt.daemon import connection as ipc
    monkeypatch.setattr(ipc, "request", lambda *a, **k: pytest.fail("refused before asking the daemon"))
    for bad in ("inf", "nan", "-1", "0"):
        with pytest.raises(UsageError, match=rf"^--seconds {bad}: the value is not allowed: must be > 0 and finite"):
            cd.cmd_record(_record_args(tmp_path / "x.npy", seconds=float(bad)))
    old = tmp_path / "old.npy"
    old.write_bytes(b"keep me")
    with pytest.raises(UsageError, match=r"old\.npy exists: not replaced \(--force replaces it\)"):
        cd.cmd_record(_record_args(old))
    os.symlink(tmp_path / "nowhere", tmp_path / "link.npy")
    with pytest.raises(UsageError, match=r"link\.npy: exists and is not a regular file"):   # --force or not
        cd.cmd_record(_record_args(tmp_path / "link.npy"))
    assert old.read_bytes() == b"keep me" and not (tmp_path / "nowhere").exists()
    # through the command line: exit 2, one line naming the path or the flag, no traceback
    for argv, line in ((["--out", str(old)], f"piezo-rt: error: --out {old}: {old} exists: not replaced (--force "
                                                 f"replaces it)"),
                       (["--seconds", "inf", "--out", str(tmp_path / "y.npy")],
                        "piezo-rt: error: --seconds inf: the value is not allowed: must be > 0 and finite (seconds of "
                        "sample-clock time)")):
        p = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "record", "--socket", str(tmp_path / "none.sock"),
                            *argv], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and p.stderr.strip().splitlines() == [line], p.stderr
    assert old.read_bytes() == b"keep me" and not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT"])
def test_an_interrupted_record_keeps_what_it_had(tmp_path, monkeypatch, capsys, how):
    from piezo_rt.cli import daemon as cd
    from piezo_rt.daemon import connection as ipc
    (tmp_path / "tel").mkdir()
    signum = getattr(signal, how)

    def interrupt(polls):
        if polls == 4:
            os.kill(os.getpid(), signum)            # SIGTERM: the record's handler; SIGINT: KeyboardInterrupt

    fake = _FakeDaemon(tmp_path, on_poll=interrupt)
    monkeypatch.setattr(ipc, "request", fake)
    monkeypatch.setattr(cd.time, "sleep", lambda s: None)
    before = signal.getsignal(signal.SIGTERM)
    # SIGINT as a terminal delivers it: Python's own handler (a test runner's worker may have set another)
    int_before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code = cd.cmd_record(_record_args(tmp_path / "x.npy", seconds=60.0))
    finally:
        signal.signal(signal.SIGINT, int_before)
    assert code == 128 + signum
    assert signal.getsignal(signal.SIGTERM) == before                  # restored
    d = np.load(tmp_path / "x.npy")
    assert 0 < len(d) < 60_000
    np.testing.assert_array_equal(d["k"], np.arange(fake.k_record, fake.k_record + len(d)))
    assert json.loads((tmp_path / "x.npy.json").read_text())["metadata"]["interrupted_by_signal"] == signum
    assert sorted(os.listdir(tmp_path)) == ["tel", "x.npy", "x.npy.json"]                # no .tmp left
    assert f"interrupted (signal {signum}) after {len(d)} samples" in capsys.readouterr().err
    fake.w.stop()


def test_a_planted_name_cannot_suppress_the_trip_capture(tmp_path):
    rows = np.zeros((30, N_FIELDS))
    rows[:, RL.F_K] = np.arange(100, 130)
    rows[:, RL.F_FLAGS] = FL.FLAG_TRIP
    (tmp_path / "run-trip-k100.npy").write_bytes(b"planted")                       # a file at the name
    os.symlink(tmp_path / "victim", tmp_path / "b-trip-k100.npy")                  # a symbolic link
    os.mkdir(tmp_path / "c-trip-k100.npy.json")                                    # a directory at the sidecar's
    for stem in ("run", "b", "c", "d"):
        want = str(tmp_path / f"{stem}-trip-k100.npy")
        got = W.write_capture(want, rows, metadata={"trip_k": 100})
        assert (got == want) == (stem == "d") and os.path.dirname(got) == str(tmp_path)
        d = np.load(got)
        assert list(d["k"]) == list(range(100, 130)) and np.all(d["flags"] & FL.FLAG_TRIP)
        side = json.loads(open(got + ".json").read())
        assert side["file"] == os.path.basename(got) and side["kind"] == "trip capture"
        assert got in [f["path"] for f in W.telemetry_files(tmp_path)]            # retention counts it
    assert (tmp_path / "run-trip-k100.npy").read_bytes() == b"planted" and not (tmp_path / "victim").exists()


def test_files_of_the_float64_record_are_still_read_and_retained(tmp_path):
    """Files written before the narrow record (every field float64): the reader converts, retention counts them."""
    n = 500
    old = np.zeros(n, RF.LEGACY_DTYPE)
    old["k"] = np.arange(n)
    old["y_nm"] = 0.5 * np.arange(n)
    old["flags"] = 16.0
    path = tmp_path / "old.npy"
    path.write_bytes(RF.header_bytes(n, RF.LEGACY_DTYPE) + old.tobytes())
    (tmp_path / "old.npy.json").write_text(json.dumps({"file": "old.npy", "series": "old", "sequence": 0}))
    assert _ours(tmp_path) == ["old.npy"]
    with RD.TelemetryReader(path) as r:
        r.seek_k(123)
        got = r.read()
    assert got.dtype == RECORD_DTYPE and list(got["k"]) == list(range(123, n)) and np.all(got["flags"] & 16)
    np.testing.assert_array_equal(got["y_nm"], 0.5 * np.arange(123, n))
    assert RD.read(path).dtype == RF.LEGACY_DTYPE



def _trigger_args(out, force=False):
    import argparse
    return argparse.Namespace(out=str(out), trigger="e_nm>50", pre=0.01, post=0.01, timeout=None, force=force,
                              seconds=1.0, socket="/nonexistent.sock", config=None)


def test_record_trigger_writes_a_sidecar_takes_a_free_name_and_leaves_nothing_when_interrupted(tmp_path, monkeypatch,
                                                                                               capsys):
    from piezo_rt.cli import daemon as cd
    from piezo_rt.daemon.client import Capture
    data = np.zeros(21, RECORD_DTYPE)
    data["k"] = np.arange(490, 511)
    data["e_nm"][10:] = 60.0

    class Fake:
        interrupt = False

        def capture(self, trigger, pre_s, post_s, timeout_s):
            if self.interrupt:
                raise KeyboardInterrupt
            return Capture(data=data, trigger_k=500, trigger=trigger, pre_s=pre_s, post_s=post_s, lost_samples=0,
                           complete=True)

    fake = Fake()
    monkeypatch.setattr(cd, "_client", lambda args: fake)
    out = tmp_path / "caps"
    out.mkdir()
    (out / "capture-k500.npy").write_bytes(b"an earlier capture")         # taken: the next free name
    assert cd.cmd_record(_trigger_args(out)) == 0
    got = np.load(out / "capture-k500-2.npy")
    assert list(got["k"]) == list(range(490, 511)) and (out / "capture-k500.npy").read_bytes() == b"an earlier capture"
    side = json.loads((out / "capture-k500-2.npy.json").read_text())
    assert side["kind"] == "record" and side["metadata"]["trigger"] == "e_nm>50" and side["metadata"]["trigger_k"] == 500
    assert f"to {out / 'capture-k500-2.npy'}" in capsys.readouterr().out
    fake.interrupt = True                                                    # Ctrl-C while waiting for the event
    assert cd.cmd_record(_trigger_args(tmp_path / "ev.npy")) == 130
    assert "before the event: nothing written" in capsys.readouterr().err
    assert not (tmp_path / "ev.npy").exists() and not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
