"""Tests of piezo_rt.runtime.telemetry: ring buffer, crash-safe .npy writer, metrics."""

import json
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
from piezo_rt.runtime import telemetry as T
from piezo_rt.runtime.atomic import load_acquire
from piezo_rt.runtime.telemetry import (
    FIELDS, I_CONSUMED, I_HIGH_WATER, I_WRITTEN, N_FIELDS, RECORD_DTYPE, Ring, TelemetryWriter,
    ring_copy, ring_push, ring_release,
)


@njit(nogil=True)
def ring_free(data, idx):
    """Free rows of the ring (test producers spin on it)."""
    return data.shape[0] - (load_acquire(idx, 0) - load_acquire(idx, 1))


def _push_k(ring, k, **kw):
    vals = [0.0] * N_FIELDS
    vals[T.F_K] = k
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
    assert RECORD_DTYPE.names == FIELDS
    assert all(RECORD_DTYPE[n] == np.dtype("<f8") for n in FIELDS)
    for i, name in enumerate(FIELDS):
        assert getattr(T, "F_" + name.upper()) == i
    assert (FL.FLAG_LATE, FL.FLAG_CLAMPED, FL.FLAG_SLEW, FL.FLAG_RAMP, FL.FLAG_TRIP) == \
        (1, 2, 4, 8, 16)
    assert set(T.UNITS) == set(FIELDS)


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
        got.extend(out[:n, T.F_K])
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
    assert list(out[:n, T.F_K]) == [2, 3, 4, 5]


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
    assert list(out[:n, T.F_K]) == [2, 3, 10, 11]


def test_ring_tail():
    ring = Ring(8)
    assert ring.tail(5).shape == (0, N_FIELDS)
    for k in range(3):
        _push_k(ring, k)
    assert list(ring.tail(5)[:, T.F_K]) == [0, 1, 2]
    out = np.empty((8, N_FIELDS))
    for k in range(3, 30):              # keep consuming so the ring wraps
        ring_release(ring.idx, ring_copy(ring.data, ring.idx, out))
        _push_k(ring, k)
    assert list(ring.tail(4)[:, T.F_K]) == [26, 27, 28, 29]
    # at most capacity - 1 rows (the slot being written next is excluded)
    assert list(ring.tail(100)[:, T.F_K]) == list(range(23, 30))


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
    m = np.load(path, mmap_mode="r")
    np.testing.assert_array_equal(m["k"], k)
    np.testing.assert_array_equal(T.read(path)["k"], k)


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
    assert T.read_header_count(path) == 10 and w.records_written == 10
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
    np.testing.assert_array_equal(T.read(path, mmap=True), ref)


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
    a = T.read(path)
    assert list(a["k"]) == list(range(29))
    assert list(T.read(path, mmap=True)["k"]) == list(range(29))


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
    assert T.sidecar_path(path) == str(path) + ".json"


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
    from piezo_rt.runtime.telemetry import Ring, TelemetryWriter, ring_push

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
    prev = T.read_header_count(path)
    while True:
        cur = T.read_header_count(path)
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
    assert len(a) == len(m) == T.read_header_count(path)
    # every flush committed before the kill is there, contiguous from k = 0
    assert len(a) >= committed_before_kill >= kill_after
    np.testing.assert_array_equal(a["k"], np.arange(len(a), dtype=np.float64))
    np.testing.assert_array_equal(a["latency_us"], np.ones(len(a)))
    # any bytes beyond the header are at most an unfinished flush
    tail = os.path.getsize(path) - 384 - len(a) * RECORD_DTYPE.itemsize
    assert tail >= 0


def test_window_metrics_values():
    rows = np.zeros((4, N_FIELDS))
    rows[:, T.F_E_NM] = [3.0, -3.0, 3.0, -3.0]
    rows[:, T.F_FLAGS] = [0, FL.FLAG_LATE, FL.FLAG_LATE | FL.FLAG_CLAMPED, FL.FLAG_TRIP]
    rows[:, T.F_LATENCY_US] = [10.0, 20.0, 30.0, 100.0]
    m = T.window_metrics(rows, span_nm=600.0)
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
    m2 = T.window_metrics(s)
    assert m2.e_percent == pytest.approx(100 * 3.0 / 625.0)
    assert m2.late == 2
    json.dumps(m2.as_dict())


def test_window_metrics_from_ring_tail_and_empty():
    ring = Ring(32)
    for k in range(10):
        _push_k(ring, k, e_nm=2.0, latency_us=5.0,
                flags=FL.FLAG_LATE if k % 5 == 0 else 0)
    m = T.window_metrics(ring.tail(10))
    assert m.n == 10 and m.late == 2 and m.e_rms_nm == pytest.approx(2.0)
    assert int(ring.idx[I_CONSUMED]) == 0                          # tail does not consume
    e = T.window_metrics(ring.tail(0))
    assert e.n == 0 and np.isnan(e.e_rms_nm) and e.late == 0
    with pytest.raises(ValueError):
        T.window_metrics(np.zeros((3, 4)))
