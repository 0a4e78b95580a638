"""The benchmark runs (quick mode) and reports every figure with its baseline.

Only the structure is checked, never the figures: speed lives in `piezo-rt bench`, not in tests.

The README's test command runs every entry but ``startup`` in this process (``bench.run(quick=True, only=...)``,
the memory soak's warm-up shortened): ``startup`` compiles the daemon's kernels into an empty numba cache and
starts the daemon five times, the longest part of the benchmark. The slow test runs the whole ``piezo-rt bench
--quick --json``, ``startup`` included, as a user would (``pytest -m slow``, .ci/run).
"""

import json
import subprocess
import sys

import pytest

from piezo_rt.tools import bench

#: the entries ``bench --quick`` reports, by the name of their result
REPORTED = ("step", "sim_closed_loop", "loop_step", "daqmx_loop", "startup", "memory", "pacing_10khz",
            "pacing_20khz", "loop_step_subscriber", "loop_step_notch_ff", "client_import")
#: ... and those of them that have a baseline
WITH_BASELINE = ("step", "sim_closed_loop", "loop_step", "daqmx_loop", "startup", "loop_step_subscriber",
                 "loop_step_notch_ff")


def _check(res, skip=()):
    for key in ("cpu", "kernel", "python", "numba", "numpy", "nidaqmx"):
        assert key in res["machine"]
    by_name = {e["name"]: e for e in res["results"]}
    for name in REPORTED:
        if name in skip:
            assert name not in by_name, name
            continue
        assert name in by_name, name
        e = by_name[name]
        assert set(("name", "value", "unit", "baseline", "baseline_value", "ratio")) <= set(e)
        assert isinstance(e["value"], (int, float))
    for name in WITH_BASELINE:
        if name not in skip:
            e = by_name[name]
            assert e["baseline"] and e["baseline_value"] > 0 and e["ratio"] > 0
    assert by_name["step"]["max_abs_diff_v"] <= 1e-12          # checked inside the benchmark too
    if "startup" not in skip:
        assert by_name["startup"]["cold_s"] > 0 and by_name["startup"]["warm_s"] > 0
    mem = by_name["memory"]
    assert "rss_growth_kib" in mem
    # the soak's telemetry rotates and stays under its cap; every record is written or counted as lost
    assert mem["telemetry_cap_bytes"] >= 2 * mem["telemetry_file_bytes"] > 0
    assert 0 < mem["telemetry_max_dir_bytes"] <= mem["telemetry_cap_bytes"] and mem["telemetry_under_cap"]
    assert mem["records_lost"] == mem["records_dropped"] + mem["ring_overruns"]
    for k in ("p50_us", "p99_us", "p99_9_us", "max_us", "missed"):
        assert k in by_name["pacing_20khz"]
    sub = by_name["loop_step_subscriber"]                       # reported, not judged: only that it measured
    assert sub["streamed_samples"] > 0 and sub["samples_with"] > 0 and sub["samples_without"] > 0


def test_bench_quick_reports_every_entry_but_the_cold_startup(monkeypatch):
    monkeypatch.setattr(bench, "WARMUP_S", 1.0)                 # the memory soak's warm-up (5 s): structure only
    res = bench.run(quick=True, only=tuple(e for e in bench.ENTRIES if e != "startup"))
    assert res["quick"] is True
    _check(res, skip=("startup",))


@pytest.mark.slow
def test_bench_quick_reports_every_entry():
    r = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "bench", "--quick", "--json"], capture_output=True,
                       text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-3000:]
    _check(json.loads(r.stdout))


def test_tune_entry_reports_wall_cpu_and_how_the_search_ended(monkeypatch):
    """``bench --tune``: the entry carries the tune's wall and CPU time and its convergence, as the tuner
    reported them (the tuner itself replaced by a report: a whole tune takes minutes)."""
    from piezo_rt import config as C
    from piezo_rt.tools import tuning_search
    rep = {"structure": "tracking_smc + notch", "converged": False, "convergence": "stopped by --budget-s 5",
           "ended_by": ["stall"], "stopped_by": "budget", "stopped_by_budget": True, "budget_s": 5.0, "wall_s": 5.2,
           "family_worst_e_rms_nm": 120.0, "closed_loop_bandwidth_hz": 420.0, "nonlinear_evaluations": 3,
           "evaluations": [{"complete": 3, "partial": 1, "diverged": 0, "member_runs": 30, "cached": 2,
                            "verifications": 1}],
           "cpu_s": 9.0, "cpu_per_worker_s": 4.5, "idle_estimate_s": 5.5, "tuner_workers": 2, "work": {}}
    monkeypatch.setattr(tuning_search, "tune", lambda cfg, log, **kw: (cfg, rep))
    e = bench.bench_tune(C.load(C.default_config()), quick=True)
    assert e["name"] == "tune" and e["unit"] == "s" and e["value"] >= 0
    assert (e["tune_wall_s"], e["cpu_s"], e["idle_estimate_s"]) == (5.2, 9.0, 5.5)
    assert (e["converged"], e["stopped_by"], e["ended_by"], e["budget_s"]) == (False, "budget", ["stall"], 5.0)
    assert e["evaluations"]["partial"] == 1 and e["evaluations"]["member_runs"] == 30
