"""``piezo-rt bench``: the project's figures, each next to the baseline a user would otherwise write.

Every entry of ``results`` is ``{name, value, unit, baseline, baseline_value,
ratio}`` with ``ratio > 1`` meaning we are faster (or smaller). Timed figures
are the median of several repeats, measured in one run so that a ratio holds
on a noisy machine. The machine, CPU, kernel and versions are in ``machine``.
This is not a test: tests run it once with ``--quick`` to check it works.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .. import config as C
from ..control import controller as ctl
from ..control import layout as cl
from ..control import reference as ref
from ..control import safety
from ..control.sensor import volts_to_nm
from ..daemon import sched
from ..jit import kernel
from ..plant import stage as stg
from ..runtime import layout as rl
from ..runtime import loop as L
from ..runtime.recfile import MIB
from ..runtime.ring import Ring, ring_push
from ..runtime.writer import telemetry_files
from ..runtime.offline import Simulation
from .experiments import sine_config


def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _entry(name, value, unit, baseline=None, baseline_value=None, ratio=None, **extra):
    e = {"name": name, "value": value, "unit": unit, "baseline": baseline, "baseline_value": baseline_value,
         "ratio": ratio}
    e.update(extra)
    return e


def machine_info():
    import numba
    import scipy
    k = sched.kernel_info()
    try:
        import nidaqmx
        nv = nidaqmx.__version__ if hasattr(nidaqmx, "__version__") else "1.7.0"
    except Exception:  # noqa: BLE001
        nv = None
    return {"cpu": k.get("cpu_model"), "cores": os.cpu_count(), "kernel": k.get("release"),
            "preempt_rt": k.get("preempt_rt"), "python": platform.python_version(), "numpy": np.__version__,
            "numba": numba.__version__, "scipy": scipy.__version__, "nidaqmx": nv,
            "machine": platform.machine(), "hostname": platform.node()}


# ------------------------------------------------------------------ step
@kernel
def _step_kernel(lp, od, cs, ss, e, out):
    u_prev = 0.0
    for k in range(e.shape[0]):
        y, ee, u = ctl.control_step(lp, od, cs, ss, e[k], 0.0, 0.0, u_prev, 0)
        out[k] = u


def _eq27_config(cfg):
    """``cfg`` with the paper's law alone: eq. (27) on σ̂ of the observer, no feedforward, no notch."""
    return C.replace(cfg, **{"controller.law": "boundary_layer", "controller.feedforward.enabled": False,
                             "filters.notch_hz": [], "filters.notch_depth_db": [], "filters.notch_width_hz": []})


def step_numpy(cfg, design, e_v):
    """The observer (eq. 16) + σ̂ (eq. 19) + law (eq. 27) step written per sample with NumPy."""
    Ad, Bd, Cd, Dd = design.Ad, design.Bd, design.Cd, design.Dd
    lam = np.asarray(cfg.controller.lambdas[::-1])
    c = cfg.controller
    x = np.zeros(design.r)
    out = np.empty(len(e_v))
    nm_per_v, off = cfg.sensor.nm_per_v, cfg.sensor.offset_nm
    for k, v in enumerate(e_v):
        e = volts_to_nm(v, nm_per_v, off)
        w = np.array([e, 0.0])
        ehat = Cd @ x + Dd @ w
        x = Ad @ x + Bd @ w
        sigma = ehat[-1] + lam[0] * e + np.dot(lam[1:], ehat[1:-1])
        out[k] = -c.rho1 * sigma - c.rho2 * sigma / (abs(sigma) + c.eps)
    return out


def bench_step(cfg, n, repeats):
    cfg = _eq27_config(cfg)
    d = ctl.design_observer(cfg)
    od = ctl.design_vector(cfg, d)
    lp = ctl.loop_params(cfg)
    rng = np.random.default_rng(0)
    e_v = 0.01 * np.sin(np.arange(n) * 1e-3) + 1e-4 * rng.standard_normal(n)
    out = np.zeros(n)
    ss = safety.new_state(lp)
    _step_kernel(lp, od, ctl.new_state(), ss, e_v[:10], out[:10])
    t_fast = _median_time(lambda: _step_kernel(lp, od, ctl.new_state(), ss, e_v, out), repeats)
    n_np = min(n, 20000)
    ref = step_numpy(cfg, d, e_v[:n_np])
    t_np = _median_time(lambda: step_numpy(cfg, d, e_v[:n_np]), max(1, repeats // 2))
    _step_kernel(lp, od, ctl.new_state(), ss, e_v, out)
    err = float(np.max(np.abs(out[:n_np] - ref)))
    if err > 1e-12:
        raise AssertionError(f"step: numba and NumPy outputs differ by {err:g} V")
    fast_ns, np_ns = t_fast / n * 1e9, t_np / n_np * 1e9
    return _entry("step", round(fast_ns, 2), "ns/sample", "NumPy per-sample step", round(np_ns, 1),
                  round(np_ns / fast_ns, 1), max_abs_diff_v=err)


# ------------------------------------------------------------------ sim_closed_loop
def closed_loop_numpy(cfg, n):
    """The closed loop as a user would first write it: a Python loop of small NumPy operations."""
    from scipy import linalg
    d = ctl.design_observer(cfg)
    st = cfg.stage
    T = cfg.period_s
    wn = 2 * np.pi * st.mechanics.resonance_hz
    A = np.array([[0.0, 1.0], [-wn**2, -2 * st.mechanics.damping_ratio * wn]])
    B = np.array([[0.0], [wn**2]])
    M = linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * T)
    Phi, Gam = M[:2, :2], M[:2, 2]
    hy = st.piezo.hysteresis
    r_v = np.asarray(hy.thresholds_v)
    w = np.asarray(hy.weights)
    play = np.zeros_like(r_v)
    a_amp = np.exp(-2 * np.pi * st.amplifier.bandwidth_hz * T)
    a_s = np.exp(-2 * np.pi * st.sensor.bandwidth_hz * T)
    lam = np.asarray(cfg.controller.lambdas[::-1])
    c = cfg.controller
    rng = np.random.default_rng(1)
    x = np.zeros(2)
    xo = np.zeros(d.r)
    v_amp = ps = u = 0.0
    y = np.empty(n)
    for k in range(n):
        t = k * T
        yr = 312.5 + 312.5 * np.sin(2 * np.pi * t + 1.5 * np.pi)
        ai = ps / st.sensor.nm_per_v + rng.standard_normal() * st.sensor.noise_nm_rms / st.sensor.nm_per_v
        e = volts_to_nm(ai, cfg.sensor.nm_per_v, cfg.sensor.offset_nm) - yr
        wv = np.array([e, u])
        ehat = d.Cd @ xo + d.Dd @ wv
        xo = d.Ad @ xo + d.Bd @ wv
        sigma = ehat[-1] + lam[0] * e + np.dot(lam[1:], ehat[1:-1])
        u = float(np.clip(-c.rho2 * sigma / (abs(sigma) + c.eps), cfg.safety.u_min_v, cfg.safety.u_max_v))
        v_amp = a_amp * v_amp + (1 - a_amp) * st.amplifier.gain * u
        play = np.maximum(v_amp - r_v, np.minimum(v_amp + r_v, play))
        yh = (hy.linear_weight * v_amp + w @ play) * st.piezo.nm_per_v
        x = Phi @ x + Gam * yh
        ps = a_s * ps + (1 - a_s) * x[0]
        y[k] = ps
    return y


def bench_sim(cfg, seconds, repeats):
    c = sine_config(_eq27_config(cfg), [1.0])
    S = Simulation(c)
    S.run(0.01)
    t = _median_time(lambda: S.run(seconds), repeats)
    rate = seconds * c.daq.sample_rate_hz / t
    n_np = 4000
    t_np = _median_time(lambda: closed_loop_numpy(c, n_np), max(1, repeats // 2))
    rate_np = n_np / t_np
    return _entry("sim_closed_loop", round(rate), "samples/s",
                  "Python loop of NumPy operations", round(rate_np), round(rate / rate_np, 1))


# ------------------------------------------------------------------ loop_step
#: loop_step's ceiling (ns/sample; reported, not judged): what a quiet run of the product's loop on the 2-core VM
#: of docs/performance.md stays under, telemetry and every safety check included (924 ns before the hot kernels
#: were inlined, ~19 % fewer instructions since; the 200 ns of an older, smaller loop no longer applied)
LOOP_STEP_LIMIT_NS = 1000.0


def _loop_setup(cfg, n):
    """``(config, od, ring, n)`` of one loop_step round: the virtual simulated backend, telemetry on."""
    from ..runtime.learning_design import design_vector
    c = C.replace(cfg, **{"daq.backend": "sim", "daq.clock": "virtual"})
    od = design_vector(c)              # with controller.learning's block (off unless enabled)
    # a ring of the daemon's size (2 s at 20 kHz = 40000 rows), touched as mlockall leaves it, and runs
    # short enough that it never fills (no consumer here)
    ring = Ring(65536)
    ring.data[:] = 1.0
    return c, od, ring, min(n, 60000)


def _loop_round(setup):
    """One run of the hard loop on a fresh simulated stage (the setup of :func:`_loop_setup`); returns its seconds."""
    c, od, ring, n = setup
    run = L.SimulatedRun(c, n, ring=ring, od=od)
    ring.idx[:] = 0
    t = time.perf_counter()
    run()
    return time.perf_counter() - t


def _stage_round(cfg, n):
    """A function timing ``n`` ticks of the simulated stage alone (the "hardware" loop_step subtracts), s."""
    model = stg.build(cfg.stage, cfg.daq, cfg.period_s)
    p, s = model.params, model.new_state()
    _ticks(p, s, 10)

    def one():
        t = time.perf_counter()
        _ticks(p, s, n)
        return time.perf_counter() - t
    return one


def bench_loop_step(cfg, n, repeats):
    """The hard loop's own cost per sample, telemetry on, on the virtual simulated backend minus the stage."""
    from ..runtime.simdaq import SimBackend
    setup = _loop_setup(cfg, n)
    c, od, ring, n = setup
    _loop_round(setup)
    t_loop = statistics.median(_loop_round(setup) for _ in range(max(repeats, 15)))
    stage = _stage_round(c, n)
    t_stage = statistics.median(stage() for _ in range(repeats))
    per = (t_loop - t_stage) / n * 1e9
    # baseline: the same sample written as a Python loop calling the same compiled kernels
    n_py = 5000
    b = SimBackend(c, faults="")
    kind, bi, bf = b.open()
    lp = ctl.loop_params(c)
    rp, rs, smp = ref.arrays(c.reference, c.period_s)
    cs, ss = ctl.new_state(), safety.new_state(lp)
    from ..runtime.simdaq import sim_read, sim_wait, sim_write

    def py_loop():
        u = 0.0
        for k in range(n_py):
            sim_wait(bi, bf)
            v = sim_read(bi, bf)
            yr = ref.reference_value(rp, rs, smp)
            ya = ref.reference_ahead(rp, rs, smp, od[cl.OD_FF_PREVIEW_S])
            safety.check_input(lp, ss, v, 0)
            y, e, u_raw = ctl.control_step(lp, od, cs, ss, v, yr, ya, u, 0)
            u = safety.limit_output(lp, ss, u_raw, u)
            safety.check_motion(lp, od, ss, e, u, yr)
            sim_write(bi, bf, u)
            ring_push(ring.data, ring.idx, k, k * c.period_s, y, yr, e, u, cs[cl.CS_SIGMA], 0.0, 0.0, 0.0,
                      0.0, 0.0, 0.0)
            ref.reference_advance(rp, rs, smp)

    ring.idx[:] = 0
    py_loop()
    ring.idx[:] = 0
    t_py = _median_time(py_loop, 3)
    per_py = t_py / n_py * 1e9 - t_stage / n * 1e9
    return _entry("loop_step", round(per, 1), "ns/sample", "Python loop calling the same compiled kernels",
                  round(per_py, 1), round(per_py / per, 1),
                  note="hard loop incl. telemetry and two clock reads, without the wait and the simulated stage",
                  limit=LOOP_STEP_LIMIT_NS, total_ns=round(t_loop / n * 1e9, 1), stage_ns=round(t_stage / n * 1e9, 1))


def bench_notch_ff(cfg, n, rounds):
    """The config's law against eq. (27) alone (:func:`_eq27_config`) on the same hard loop: interleaved rounds.

    Each pair runs both loops back to back (in alternating order), and the stage alone once; the stage's
    median over all pairs is taken off both (one slow stage round would otherwise spoil its pair), and a
    pair's ratio is ``(product - stage) / (eq27 - stage)``. The entry is the median of the pairs' ratios,
    with their quartiles and extremes: a machine shared with other work drifts between two runs far more
    than within one pair. Issue 14's bar (``limit_ratio``) is reported, not judged.
    """
    a, b = _loop_setup(cfg, n), _loop_setup(_eq27_config(cfg), n)
    n = a[3]
    stage = _stage_round(a[0], n)
    _loop_round(a), _loop_round(b)
    xs, ys, st = [], [], []
    for i in range(rounds):
        st.append(stage())
        if i % 2:
            y, x = _loop_round(b), _loop_round(a)
        else:
            x, y = _loop_round(a), _loop_round(b)
        xs.append(x)
        ys.append(y)
    ts = statistics.median(st)
    ta = [(x - ts) / n * 1e9 for x in xs]
    tb = [(y - ts) / n * 1e9 for y in ys]
    ratios = [pa / pb for pa, pb in zip(ta, tb)]
    q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else ratios * 3
    return _entry("loop_step_notch_ff", round(statistics.median(ta), 1), "ns/sample",
                  "eq. (27) alone: no notch, no feedforward, no integral", round(statistics.median(tb), 1),
                  round(statistics.median(ratios), 3), limit_ratio=1.15, rounds=rounds,
                  ratio_q25=round(q[0], 3), ratio_q75=round(q[2], 3), ratio_min=round(min(ratios), 3),
                  ratio_max=round(max(ratios), 3), stage_ns=round(ts / n * 1e9, 1),
                  note="the config's law against the paper's on the same hard loop, interleaved pairs; "
                       "ratio = median of the pairs' cost ratios (> 1: the product costs more)")


def bench_learning(cfg, n, repeats):
    """loop_step with ``controller.learning`` against without, on the same 100 Hz sine of 5 µm: reported.

    The issue's bar is a ratio of at most 1.3 in the same run (reported, not judged here).
    """
    from . import experiments as E
    c = E.sine_config(cfg, [100.0], 5000.0)
    c_on = C.replace(c, **{"controller.learning.enabled": True})
    offs, ons = [], []
    for _ in range(3):                       # alternated: a machine shared with other work drifts between runs
        offs.append(bench_loop_step(c, n, repeats)["value"])
        ons.append(bench_loop_step(c_on, n, repeats)["value"])
    off, on = statistics.median(offs), statistics.median(ons)
    return _entry("loop_step_learning", on, "ns/sample", "the same loop without learning", off,
                  round(on / off, 2), limit_ratio=1.3, rounds_on=ons, rounds_off=offs,
                  note="controller.learning on a 100 Hz sine: the table read and the error binned each sample, the "
                       "update (FFT, harmonics, inverse FFT) a few items a sample every second period")


@kernel
def _ticks(p, s, n):
    acc = 0.0
    for _ in range(n):
        stg.stage_write(p, s, 0.01)
        acc += stg.stage_tick(p, s)
    return acc


# ------------------------------------------------------------------ daqmx_loop
@kernel
def _io_loop(kind, bi, bf, n):
    """n times the loop's wait, read and write (the value read back); returns the first bad status."""
    for _ in range(n):
        st = L.io_wait(kind, bi, bf)
        v = L.io_read(kind, bi, bf)
        if st < 0 or bi[rl.IO_STATUS] < 0:
            return min(st, bi[rl.IO_STATUS])
        st = L.io_write(kind, bi, bf, v)
        if st < 0:
            return st
    return 0


def _daqmx_in_process(n, n_python):
    """The daqmx_loop figures in this process (the fake driver must be the library nidaqmx loads)."""
    import ctypes
    from types import SimpleNamespace

    from nidaqmx.stream_readers import AnalogSingleChannelReader
    from nidaqmx.stream_writers import AnalogSingleChannelWriter

    from ..errors import DaqmxError
    from ..runtime import daqmx
    cfg = SimpleNamespace(device="Dev1", product_type="PCIe-6346", ai_channel="Dev1/ai0", ai_terminal="DIFF",
                          ai_min_v=-10.0, ai_max_v=10.0, ao_channel="Dev1/ao0", ao_min_v=-10.0, ao_max_v=10.0,
                          sample_rate_hz=20000.0, convert_late_errors_to_warnings=True, wait_mode="poll",
                          warmup_iterations=0, timeout_s=1.0)
    be = daqmx.DaqmxBackend(cfg)
    kind, bi, bf = be.open()
    try:
        _io_loop(kind, bi, bf, 1)
        t0 = time.perf_counter_ns()
        st = _io_loop(kind, bi, bf, n)
        numba_ns = (time.perf_counter_ns() - t0) / n
        if st < 0:
            raise DaqmxError(int(st), daqmx.describe_status(int(st)))
        # the same with nidaqmx's stream reader/writer and a ctypes wait, from Python
        reader = AnalogSingleChannelReader(be.ai_task.in_stream)
        writer = AnalogSingleChannelWriter(be.ao_task.out_stream, auto_start=False)
        wait_py = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_double,
                                   ctypes.POINTER(ctypes.c_uint32))(int(bi[daqmx.BI_FN_WAIT]))
        ai_h = ctypes.c_void_p(int(bi[daqmx.BI_AI_TASK]))
        late = ctypes.c_uint32(0)
        t0 = time.perf_counter_ns()
        for _ in range(n_python):
            wait_py(ai_h, 1.0, ctypes.byref(late))
            writer.write_one_sample(reader.read_one_sample(timeout=1.0), timeout=1.0)
        python_ns = (time.perf_counter_ns() - t0) / n_python
    finally:
        be.close()
    return {"numba_ns": numba_ns, "python_ns": python_ns, "ratio": python_ns / numba_ns, "n": n,
            "n_python": n_python, "driver": daqmx.driver_version()}


def bench_daqmx(n):
    """numba calling the (fake) NI-DAQmx C functions against nidaqmx's stream reader/writer.

    Runs in a subprocess, so that the fake driver is the library ``nidaqmx`` loads whatever this
    process has loaded (also on the rig). Virtual clock: the figures are the loop's own cost.
    """
    from ..fakedaq.build import build, fake_env
    if shutil.which("gcc") is None:
        return _entry("daqmx_loop", None, "ns/sample", skipped="gcc not found: the fake driver cannot be built")
    with tempfile.TemporaryDirectory() as d:
        env = fake_env(build(d), FAKE_DAQMX_CLOCK="virtual")
        for var in ("FAKE_DAQMX_FAULTS", "FAKE_DAQMX_AO_LOG"):
            env.pop(var, None)
        proc = subprocess.run([sys.executable, "-m", "piezo_rt.tools.bench", "_daqmx", str(n), str(min(n, 50000))],
                              env=env, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"daqmx_loop benchmark failed ({proc.returncode}):\n{proc.stderr}")
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    return _entry("daqmx_loop", round(r["numba_ns"], 1), "ns/sample",
                  "Python loop over nidaqmx stream reader/writer", round(r["python_ns"], 1),
                  round(r["ratio"], 1), driver="fake libnidaqmx.so.1 (piezo_rt/fakedaq)")


# ------------------------------------------------------------------ startup, memory, pacing
def _daemon_cfg(cfg, tmp, **over):
    data = C.to_dict(cfg)
    data["daemon"].update(socket_path=str(Path(tmp) / "control.sock"), lock_dir=str(tmp),
                          telemetry_dir=str(Path(tmp) / "telemetry"))
    for k, v in over.items():
        sec, key = k.split(".", 1)
        data[sec][key] = v
    path = Path(tmp) / "bench.yaml"
    import yaml
    path.write_text(yaml.safe_dump(data))
    return path


def _cli(*args, env=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "piezo_rt.cli", *args], capture_output=True, text=True,
                          env=env, timeout=timeout)


#: the warm start's bar, issue 15 item 8 (on an idle 2-core machine): reported beside the figure, not judged
STARTUP_LIMIT_S = 1.5


def bench_startup(cfg):
    """``piezo-rt start`` until ready (``daemon.start_settle_s`` 0), as a user runs it (no ``--json``), with an
    empty numba cache (cold) and again (warm: the numba cache and the bytecode cache warm, as after an
    install); ``piezo-rt status --json`` after each start gives the daemon's phases.

    Beside the wall times: the CPU time of the ``start`` command (its own, from ``getrusage``) and of the
    daemon until READY (its ``status``' ``startup``, :class:`piezo_rt.daemon.startup.StartupClock`), and the
    daemon's phases in the median warm start. On a loaded machine the wall time waits for the cores; the CPU
    time (``cpu_s``: both processes) is what a start costs on an idle one. ``start`` spawns the daemon
    before its own checks, which run on the other core while the daemon imports (the daemon's ``go`` phase:
    its wait for them), so on an idle 2-core machine the daemon's CPU until READY (``daemon_cpu_s``) is the
    critical path, plus the few tens of ms ``start`` spends before it spawns.
    """
    import resource

    def children_cpu_s():
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    with tempfile.TemporaryDirectory() as tmp:
        path = _daemon_cfg(cfg, tmp, **{"daq.clock": "virtual", "daemon.start_settle_s": 0.0})   # to READY
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        env.pop("PYTHONDONTWRITEBYTECODE", None)     # an install writes the bytecode cache: a warm start reads it
        runs = []
        for _ in range(5):                      # one cold start, then four warm ones (median)
            sock = str(Path(tmp) / "control.sock")
            c0, t = children_cpu_s(), time.perf_counter()
            r = _cli("start", str(path), "--duration", "600", "--timeout", "900", env=env,   # a cold start
                     timeout=960)                                                     # compiles on a busy PC
            wall, cli_cpu = time.perf_counter() - t, children_cpu_s() - c0
            st = _cli("status", "--socket", sock, "--json", env=env)     # the daemon's phases, after the start
            _cli("stop", "--socket", sock, env=env)
            if r.returncode != 0:          # reported, not raised: the other entries still run
                last = (r.stderr.strip().splitlines() or ["(no output)"])[-1]
                return _entry("startup", None, "s", "cold numba cache", error=f"start exited {r.returncode}: {last}")
            try:
                startup = json.loads(st.stdout).get("startup") or {}
            except ValueError:
                startup = {}
            runs.append({"wall_s": wall, "cli_cpu_s": cli_cpu, "startup": startup})
        numpy_cpu = []                          # a reference for the CPU figures: this machine's numpy import
        for _ in range(3):
            c0 = children_cpu_s()
            subprocess.run([sys.executable, "-c", "import numpy"], env=env, capture_output=True, timeout=120)
            numpy_cpu.append(children_cpu_s() - c0)
    cold, warm_runs = runs[0], sorted(runs[1:], key=lambda x: x["wall_s"])
    warm = statistics.median(x["wall_s"] for x in warm_runs)
    mid = warm_runs[len(warm_runs) // 2]                  # the phases of a median warm start
    daemon_cpu = [x["startup"].get("total_cpu_s") for x in warm_runs]
    daemon_cpu_s = statistics.median(daemon_cpu) if None not in daemon_cpu else None
    cli_cpu_s = statistics.median(x["cli_cpu_s"] for x in warm_runs)
    st = mid["startup"]
    outside = (round(mid["wall_s"] - st["total_wall_s"], 3) if st.get("total_wall_s") is not None else None)
    return _entry("startup", round(warm, 3), "s", "cold numba cache", round(cold["wall_s"], 3),
                  round(cold["wall_s"] / warm, 2), cold_s=round(cold["wall_s"], 3), warm_s=round(warm, 3),
                  limit=STARTUP_LIMIT_S, cli_cpu_s=round(cli_cpu_s, 3),
                  daemon_cpu_s=daemon_cpu_s, cpu_s=(round(cli_cpu_s + daemon_cpu_s, 3) if daemon_cpu_s else None),
                  daemon_phases_wall_s=st.get("wall_s"), daemon_phases_cpu_s=st.get("cpu_s"),
                  outside_daemon_s=outside, load_avg=round(os.getloadavg()[0], 2),
                  numpy_import_cpu_s=round(statistics.median(numpy_cpu), 3),
                  note="warm: median of 4; cpu_s: the start command's CPU time plus the daemon's until READY "
                       "(they overlap: start checks while the daemon imports; daemon_cpu_s is the critical path); "
                       "outside_daemon_s: the start command before it spawned the daemon and after READY")


def bench_client_import(repeats):
    """``from piezo_rt import Client`` in a fresh interpreter (median of ``repeats``), against ``import numpy``."""
    def once(code):
        r = subprocess.run([sys.executable, "-c", "import time; t = time.perf_counter(); " + code +
                            "; print(time.perf_counter() - t)"], capture_output=True, text=True, timeout=120,
                           cwd=tempfile.gettempdir())
        return float(r.stdout.split()[-1])
    client = statistics.median(once("from piezo_rt import Client") for _ in range(repeats))
    numpy = statistics.median(once("import numpy") for _ in range(repeats))
    return _entry("client_import", round(client, 3), "s", "import numpy alone", round(numpy, 3),
                  round(client / numpy, 2), limit=0.3, note="issue 17: the client loads the standard library and numpy")


def _rss_kb(pid):
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                out[line.split(":")[0]] = int(line.split()[1])
    return out


WARMUP_S = 5.0


#: the soak's telemetry rotation: small, so that rotation and retention run many times in a short soak
SOAK_FILE_MB, SOAK_MAX_TOTAL_MB = 5.0, 20.0


def _watch_telemetry(tdir, seconds, seen):
    """Poll the telemetry directory for ``seconds``: the most bytes of piezo-rt telemetry in it, the files seen."""
    end = time.monotonic() + seconds
    while True:
        try:
            files = telemetry_files(tdir)
        except OSError:
            files = []
        seen["max_bytes"] = max(seen.get("max_bytes", 0), sum(f["bytes"] for f in files))
        seen.setdefault("paths", set()).update(f["path"] for f in files)
        if time.monotonic() >= end:
            return
        time.sleep(min(0.2, max(end - time.monotonic(), 0.0)))


def bench_memory(cfg, soak_s):
    """Peak RSS of the daemon and its growth over a soak (simulated backend, realtime clock); telemetry on disk.

    The soak rotates telemetry every ``SOAK_FILE_MB`` and caps it at ``SOAK_MAX_TOTAL_MB``: it reports
    the most telemetry the directory held (it must stay under the cap), the files it saw, and the
    records lost (samples minus records written; the writer's and the ring's counts say why).
    """
    from ..daemon.connection import request
    with tempfile.TemporaryDirectory() as tmp:
        # the robust PI law and no late-sample trip: the soak measures memory, not this VM's scheduling
        path = _daemon_cfg(cfg, tmp, **{"daq.clock": "realtime", "controller.law": "pi",
                                         "safety.max_late_in_row": 10**9, "safety.max_late_per_s": 10**9,
                                         "daemon.telemetry_file_mb": SOAK_FILE_MB,
                                         "daemon.telemetry_max_total_mb": SOAK_MAX_TOTAL_MB})
        sock = str(Path(tmp) / "control.sock")
        tdir = Path(tmp) / "telemetry"
        r = _cli("start", str(path), "--duration", str(soak_s + 60), "--json")
        if r.returncode != 0:
            raise RuntimeError(f"memory bench: start failed: {r.stderr[-500:]}")
        pid = json.loads(r.stdout)["pid"]
        seen = {}
        _watch_telemetry(tdir, WARMUP_S, seen)   # the first seconds fill the telemetry ring and the writer's buffers
        samples0 = request(sock, {"cmd": "status"})["samples"]   # status allocates its metrics window once
        first = _rss_kb(pid)
        _watch_telemetry(tdir, soak_s, seen)
        samples1 = request(sock, {"cmd": "status"})["samples"]
        last = _rss_kb(pid)
        stop = _cli("stop", "--socket", sock, "--json")
        _watch_telemetry(tdir, 0.0, seen)
    summary = json.loads(stop.stdout) if stop.returncode == 0 else {}
    w = summary.get("telemetry_writer") or {}
    growth = last["VmRSS"] - first["VmRSS"]
    cap = int(SOAK_MAX_TOTAL_MB * MIB)
    lost = summary["samples"] - w["records_written"] if w else None
    return _entry("memory", round(last["VmHWM"] / 1024, 1), "MiB peak RSS", None, None, None,
                  rss_growth_kib=growth, soak_s=soak_s, warmup_s=WARMUP_S, samples_during_soak=samples1 - samples0,
                  telemetry_file_bytes=int(SOAK_FILE_MB * MIB), telemetry_cap_bytes=cap,
                  telemetry_max_dir_bytes=seen["max_bytes"], telemetry_under_cap=seen["max_bytes"] <= cap,
                  telemetry_files_seen=len(seen["paths"]), telemetry_files_left=w.get("files"),
                  telemetry_state=w.get("state"), telemetry_reason=w.get("reason"),
                  records_lost=lost, records_dropped=w.get("dropped"), ring_overruns=w.get("overruns"),
                  late_samples=summary.get("late"), missed_edges=summary.get("missed"),
                  note="RSS includes everything mlockall locked (numba/LLVM); records_lost = samples - records "
                       "written, reported by the writer as dropped (while stopped) plus ring overruns; "
                       "late_samples/missed_edges: this machine's scheduling, counted by the loop (no trip)")


def bench_pacing(cfg, seconds):
    """Realtime pacing of the simulated backend at 10 and 20 kHz: reported, not judged."""
    from ..daemon.report import latency_percentiles
    from ..runtime.simdaq import BI_MISSED
    rows = []
    for rate in (10000.0, 20000.0):
        c = C.replace(cfg, **{"daq.backend": "sim", "daq.clock": "realtime", "daq.sample_rate_hz": rate,
                              "safety.max_late_in_row": 10**9, "safety.max_late_per_s": 10**9,
                              "controller.law": "pi"})
        run = L.SimulatedRun(c, int(seconds * rate))
        run()
        cc, hist, bi = run.ctl, run.hist, run.bi
        p = latency_percentiles(hist)
        rows.append(_entry(f"pacing_{int(rate / 1000)}khz", p["p99"], "µs p99 latency", None, None, None,
                           p50_us=p["p50"], p99_us=p["p99"], p99_9_us=p["p99_9"], max_us=p["max"],
                           samples=int(cc[rl.C_SAMPLES]), late=int(cc[rl.C_LATE]), missed=int(bi[BI_MISSED]),
                           wait_mode=c.daq.wait_mode))
    return rows


def bench_subscriber(cfg, seconds, rounds, warmup_s=3.0):
    """loop_step measured on the daemon, with and without one full-rate telemetry subscriber: reported, not judged.

    A daemon on the simulated backend, paced in real time at the config's rate (``wait_mode: poll``, the PI
    law, no late-sample trips); its loop counts its own work, the time from the clock wait's return to the
    written command (``status`` ``loop_busy_ns``, from the two clock reads the loop takes anyway). Windows of
    ``seconds`` alternate (ABBA: nothing subscribed, one subscriber of every field at decimation 1 reading
    as fast as it can, then the other way round), after a warm-up; the figure is the median busy time per
    sample of each kind of window.
    """
    from ..daemon.client import Client
    with tempfile.TemporaryDirectory() as tmp:
        path = _daemon_cfg(cfg, tmp, **{"daq.clock": "realtime", "daq.wait_mode": "poll", "controller.law": "pi",
                                         "safety.max_late_in_row": 10**9, "safety.max_late_per_s": 10**9})
        duration = warmup_s + 2 * rounds * seconds + 60.0
        r = _cli("start", str(path), "--duration", str(duration), "--json")
        if r.returncode != 0:
            raise RuntimeError(f"subscriber bench: start failed: {r.stderr[-500:]}")
        client = Client(path)
        try:
            time.sleep(warmup_s)                # past the start: caches, page faults, the writer's first flushes

            def window(fn):
                s0 = client.status()
                extra = fn() or {}
                s1 = client.status()
                n = s1.samples - s0.samples
                return dict(extra, ns=(s1.loop_busy_ns - s0.loop_busy_ns) / max(n, 1), samples=n,
                            late=s1.late - s0.late)

            def subscribed():
                with client.stream(None, decimate=1) as st:
                    end = time.monotonic() + seconds
                    while time.monotonic() < end:
                        if st.read() is None:
                            break
                    return {"streamed": st.samples, "lost_blocks": st.lost_blocks, "skipped": st.skipped}

            without, with_sub = [], []
            for i in range(rounds):
                for sub in ((False, True) if i % 2 == 0 else (True, False)):
                    if sub:
                        with_sub.append(window(subscribed))
                    else:
                        without.append(window(lambda: time.sleep(seconds)))
        finally:
            client.stop()
    ns_with = statistics.median(w["ns"] for w in with_sub)
    ns_without = statistics.median(w["ns"] for w in without)
    return _entry("loop_step_subscriber", round(ns_with, 1), "ns/sample", "no subscriber", round(ns_without, 1),
                  round(ns_without / ns_with, 3), rounds=rounds, window_s=seconds, warmup_s=warmup_s,
                  sample_rate_hz=cfg.daq.sample_rate_hz,
                  streamed_samples=sum(w["streamed"] for w in with_sub),
                  lost_blocks=sum(w["lost_blocks"] for w in with_sub),
                  skipped_records=sum(w["skipped"] for w in with_sub),
                  late_with=sum(w["late"] for w in with_sub), late_without=sum(w["late"] for w in without),
                  samples_with=sum(w["samples"] for w in with_sub),
                  samples_without=sum(w["samples"] for w in without),
                  windows_with_ns=[round(w["ns"], 1) for w in with_sub],
                  windows_without_ns=[round(w["ns"], 1) for w in without],
                  note="the daemon's loop_busy_ns per sample (clock wait's return to the written command) on the "
                       "simulated backend paced in real time (poll), with one subscriber of every field at full "
                       "rate and without; reported, not judged")


# ------------------------------------------------------------------ driver
def bench_tune(cfg, quick=False):
    """A whole ``piezo-rt tune`` of the config's law for its ``stage:`` (reported, not judged; opt-in: minutes):
    its wall time, its CPU time (the workers' and the parent's; ``idle_estimate_s``: the parent's, then the
    workers' shared among them, what an idle machine with that many cores would take), its evaluations,
    whether it converged and how (``converged``, each Nelder-Mead start's ``ended_by``, ``stopped_by``: the
    budget or the evaluation limit, or None), with the load average it ran under (the machine may be shared)."""
    from . import tuning_search
    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    budget = dict(n_screen=32, maxiter=4, n_score=2, n_starts=1) if quick else {}
    _, rep = tuning_search.tune(cfg, log=lambda s: None, **budget)
    wall = time.perf_counter() - t
    ev = rep["evaluations"]
    return _entry("tune", round(wall, 1), "s", note="piezo-rt tune of the config's law, on every core",
                  structure=rep["structure"], converged=rep["converged"], convergence=rep["convergence"],
                  ended_by=rep["ended_by"], stopped_by=rep["stopped_by"], stopped_by_budget=rep["stopped_by_budget"],
                  budget_s=rep["budget_s"], tune_wall_s=rep["wall_s"], family_worst_e_rms_nm=rep["family_worst_e_rms_nm"],
                  closed_loop_bandwidth_hz=rep["closed_loop_bandwidth_hz"],
                  nonlinear_evaluations=rep["nonlinear_evaluations"],
                  evaluations={k: sum(e[k] for e in ev) for k in ("complete", "partial", "diverged", "member_runs",
                                                                  "cached", "verifications")},
                  cpu_s=rep["cpu_s"], cpu_per_worker_s=rep["cpu_per_worker_s"], idle_estimate_s=rep["idle_estimate_s"],
                  workers=rep["tuner_workers"],
                  work=rep["work"], load_average=[round(load0, 2), round(os.getloadavg()[0], 2)])


#: the benchmarks :func:`run` runs, in order (``only`` picks some of them)
ENTRIES = ("step", "sim_closed_loop", "loop_step", "loop_step_learning", "daqmx_loop", "startup", "memory", "pacing",
           "subscriber", "client_import")


def run(quick=False, soak_s=5.0, config=None, only=None, tune=False):
    """Run every benchmark (``tune``: also a whole tune); returns ``{"machine": ..., "results": [...]}``.

    The daemons it starts lock and latch the simulated device in a directory of the benchmark's own
    (``$PIEZO_RT_SYSTEM_DIR``), not the machine's: another run, or a daemon, on ``sim-Dev1`` is no obstacle.
    """
    from .. import paths
    with tempfile.TemporaryDirectory(prefix="piezo-rt-bench-") as own:
        os.chmod(own, paths.SYSTEM_DIR_MODE)
        old = os.environ.get(paths.SYSTEM_DIR_ENV)
        os.environ[paths.SYSTEM_DIR_ENV] = own
        try:
            return _run(quick, soak_s, config, only, tune)
        finally:
            if old is None:
                os.environ.pop(paths.SYSTEM_DIR_ENV, None)
            else:
                os.environ[paths.SYSTEM_DIR_ENV] = old


def _run(quick, soak_s, config, only, tune=False):
    cfg = C.load(config or C.default_config())
    reps = 3 if quick else 7
    res = []
    todo = only or ENTRIES
    if tune and "tune" not in todo:
        todo = (*todo, "tune")
    if "step" in todo:
        res.append(bench_step(cfg, 20000 if quick else 2_000_000, reps))
    if "sim_closed_loop" in todo:
        res.append(bench_sim(cfg, 0.5 if quick else 20.0, reps))
    if "loop_step" in todo:
        res.append(bench_loop_step(cfg, 20000 if quick else 2_000_000, reps))
        res.append(bench_notch_ff(cfg, 20000 if quick else 2_000_000, 6 if quick else 40))
    if "loop_step_learning" in todo:
        res.append(bench_learning(cfg, 20000 if quick else 2_000_000, reps))
    if "daqmx_loop" in todo:
        res.append(bench_daqmx(20000 if quick else 200_000))
    if "startup" in todo:
        res.append(bench_startup(cfg))
    if "memory" in todo:
        res.append(bench_memory(cfg, 1.0 if quick else soak_s))
    if "pacing" in todo:
        res.extend(bench_pacing(cfg, 0.2 if quick else 3.0))
    if "subscriber" in todo:
        res.append(bench_subscriber(cfg, 0.5 if quick else 3.0, 1 if quick else 4, warmup_s=1.0 if quick else 3.0))
    if "tune" in todo:
        res.append(bench_tune(cfg, quick))
    if "client_import" in todo:
        res.append(bench_client_import(reps))
    return {"machine": machine_info(), "quick": quick, "repeats": reps,
            "command": "piezo-rt bench --json" + (" --quick" if quick else f" --soak {soak_s:g}"), "results": res}


def _fmt(v):
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, int) and abs(v) >= 10000:
        return f"{v:,}".replace(",", " ")
    return str(v)


def markdown(res):
    """The benchmark table (docs/results.md, docs/performance.md) from a ``bench --json`` result."""
    m = res["machine"]
    lines = [f"Measured with `{res['command']}` on {m['cpu']} ({m['cores']} cores), Linux {m['kernel']}"
             f"{' PREEMPT_RT' if m.get('preempt_rt') else ''}, Python {m['python']}, numba {m['numba']}, "
             f"numpy {m['numpy']}; median of {res['repeats']} repeats.", "",
             "| figure | value | unit | baseline | baseline value | ratio |", "|---|---|---|---|---|---|"]
    for r in res["results"]:
        extra = ""
        if r["name"] == "startup":
            extra = f" (cold {r['cold_s']} s"
            if r.get("cpu_s") is not None:
                extra += f"; CPU {r['cpu_s']} s: start {r['cli_cpu_s']} s, daemon {r['daemon_cpu_s']} s"
            extra += f"; bar {r['limit']} s idle)" if r.get("limit") else ")"
        if r["name"] == "memory":
            extra = f" (growth {r['rss_growth_kib']} KiB over {r['soak_s']} s"
            if "telemetry_max_dir_bytes" in r:
                extra += (f"; telemetry at most {r['telemetry_max_dir_bytes'] / MIB:.1f} of "
                          f"{r['telemetry_cap_bytes'] / MIB:g} MiB, {r['telemetry_files_seen']} files, "
                          f"{r['records_lost']} records lost")
            if r.get("missed_edges") is not None:
                extra += f"; {r['late_samples']} late, {r['missed_edges']} edges missed"
            extra += ")"
        if r["name"] == "loop_step_subscriber":
            extra = (f" ({r['streamed_samples']} samples streamed, {r['lost_blocks']} blocks lost; late "
                     f"{r['late_with']} / {r['samples_with']} with, {r['late_without']} / {r['samples_without']} "
                     "without)")
        if r["name"].startswith("pacing"):
            mx = r["max_us"]
            mx = f"≥ {mx:g}" if mx is not None and mx >= rl.HIST_BINS - 1 else f"{mx}"   # the overflow bin
            extra = (f" (p50 {r['p50_us']}, p99.9 {r['p99_9_us']}, max {mx} µs; "
                     f"{r['late']} late / {r['samples']}, {r['missed']} missed)")
        lines.append(f"| {r['name']} | {_fmt(r['value'])}{extra} | {r['unit']} | {r.get('baseline') or '—'} | "
                     f"{_fmt(r.get('baseline_value'))} | {_fmt(r.get('ratio'))} |")
    return "\n".join(lines)


def print_table(res):
    m = res["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, kernel {m['kernel']}, python {m['python']}, "
          f"numba {m['numba']}, numpy {m['numpy']}, nidaqmx {m['nidaqmx']}")
    for r in res["results"]:
        base = ""
        if r.get("baseline"):
            base = f"   vs {r['baseline']}: {_fmt(r['baseline_value'])}  (ratio {_fmt(r['ratio'])})"
        print(f"{r['name']:>16}: {_fmt(r['value'])} {r['unit']}{base}")
        for k in ("cold_s", "structure", "converged", "load_average", "rss_growth_kib", "telemetry_max_dir_bytes", "telemetry_cap_bytes", "telemetry_files_seen",
                  "records_lost", "records_dropped", "ring_overruns", "p50_us", "p99_9_us", "max_us", "late", "missed",
                  "skipped", "streamed_samples", "lost_blocks", "late_with", "late_without", "windows_with_ns",
                  "windows_without_ns", "error"):
            if k in r:
                print(f"{'':>18}{k} = {r[k]}")


if __name__ == "__main__":  # python -m piezo_rt.tools.bench --markdown bench.json
    if len(sys.argv) == 3 and sys.argv[1] == "--markdown":
        print(markdown(json.loads(Path(sys.argv[2]).read_text())))
    elif len(sys.argv) == 4 and sys.argv[1] == "_daqmx":      # bench_daqmx's subprocess
        import piezo_rt.tools.bench as canonical                # not __main__: share the numba cache
        print(json.dumps(canonical._daqmx_in_process(int(sys.argv[2]), int(sys.argv[3]))))
    else:
        print("usage: python -m piezo_rt.tools.bench --markdown BENCH.json", file=sys.stderr)
        sys.exit(2)
