"""Tests of piezo_rt.config: presets load, every bad value is a ConfigError naming
the key path and the rule, configs are frozen, replace() validates, and the CLI's
``check`` exits 2 without a traceback."""

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import re

import numpy as np
import pytest

from piezo_rt import config as C

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
SIM = "daq:\n  backend: sim\n"          # the one key every config must state


def _write(tmp_path, text, name="cfg.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _error(tmp_path, text):
    with pytest.raises(C.ConfigError) as exc:
        C.load(_write(tmp_path, text))
    return str(exc.value)


# ----------------------------------------------------------------- presets
@pytest.mark.parametrize("name", ["sim.yaml", "paper.yaml"])
def test_presets_load(name):
    cfg = C.load(CONFIGS / name)
    assert isinstance(cfg, C.Config)
    assert cfg.controller.r == 4 and len(cfg.controller.lambdas) == 3
    assert cfg.controller.lambdas == (12.0, 48.0, 64.0)
    assert cfg.period_s == pytest.approx(1 / 20000)
    assert cfg.reference.phase_rad == pytest.approx(1.5 * math.pi)


def test_paper_preset_has_paper_numbers():
    cfg = C.load(CONFIGS / "paper.yaml")
    assert (cfg.observer.delta, cfg.observer.mu, cfg.observer.xi) == (1.0, 1.0, 1e7)
    assert (cfg.controller.rho1, cfg.controller.rho2, cfg.controller.eps) == (0.0, 0.7, 10.0)
    assert cfg.controller.time_unit_s == 1e-3


def test_round_trip_to_dict():
    cfg = C.load(CONFIGS / "sim.yaml")
    assert C.from_dict(C.to_dict(cfg)) == cfg


# ----------------------------------------------------------------- rejections
@pytest.mark.parametrize("text,path", [
    ("foo: 1\n", "foo"),
    ("controller:\n  bogus: 1\n", "controller.bogus"),
    ("stage:\n  piezo:\n    hysteresis:\n      bogus: 1\n", "stage.piezo.hysteresis.bogus"),
])
def test_unknown_keys_rejected(tmp_path, text, path):
    msg = _error(tmp_path, text)
    assert msg.startswith(path + ":")
    assert "unknown key" in msg and "allowed keys" in msg


@pytest.mark.parametrize("text,path,rule", [
    ("controller:\n  r: four\n", "controller.r", "int"),
    ("controller:\n  rho2: true\n", "controller.rho2", "float"),
    ("controller:\n  rho2: [1, 2]\n", "controller.rho2", "float"),
    ("daq:\n  ai_bits: 16.5\n", "daq.ai_bits", "integer"),
    ("daemon:\n  telemetry: 1\n", "daemon.telemetry", "true or false"),
    ("controller:\n  law: pid\n", "controller.law", "boundary_layer, sgn, pi"),
    ("observer:\n  method: tustin\n", "observer.method", "bilinear, foh, zoh, euler"),
    ("controller: 3\n", "controller", "mapping"),
    ("reference:\n  freqs_hz: hello\n", "reference.freqs_hz", "list"),
])
def test_wrong_types(tmp_path, text, path, rule):
    msg = _error(tmp_path, text)
    assert msg.startswith(path + ":")
    assert rule in msg


@pytest.mark.parametrize("text,path,rule", [
    ("observer:\n  xi: .nan\n", "observer.xi", "(0, 1e+20]"),
    ("observer:\n  xi: .inf\n", "observer.xi", "(0, 1e+20]"),
    ("controller:\n  rho2: -.inf\n", "controller.rho2", "[0, 20]"),
    ("daq:\n  sample_rate_hz: -1\n", "daq.sample_rate_hz", "[100, 500000]"),
    ("safety:\n  u_max_v: 15\n", "safety.u_max_v", "[-2, 12]"),
    ("observer:\n  mu: 0\n", "observer.mu", "(0, 1e+12]"),
    ("controller:\n  r: 9\n", "controller.r", "[1, 8]"),
])
def test_out_of_range(tmp_path, text, path, rule):
    msg = _error(tmp_path, text)
    assert msg.startswith(path + ":")
    assert rule in msg
    assert "not allowed" in msg


def test_nan_and_inf_say_finite(tmp_path):
    assert "finite" in _error(tmp_path, "observer:\n  xi: .nan\n")
    assert "finite" in _error(tmp_path, "observer:\n  xi: .inf\n")


def test_nan_in_list_names_allowed_range(tmp_path):
    msg = _error(tmp_path, SIM + "reference:\n  freqs_hz: [1, .nan]\n")
    assert msg.startswith("reference.freqs_hz[1]:")
    assert "finite" in msg and "[0, 250000)" in msg   # the Nyquist rule follows in the cross-checks


def test_cross_checks_name_keys(tmp_path):
    msg = _error(tmp_path, SIM + "safety:\n  u_max_v: 11\n")          # inside [-2, 12] but outside AO ±10 V
    assert "safety.u_min_v/u_max_v" in msg and "daq.ao_min_v" in msg
    msg = _error(tmp_path, SIM + "controller:\n  lambdas: [12, 48]\n")
    assert msg.startswith("controller.lambdas:") and "r - 1 = 3" in msg
    msg = _error(tmp_path, SIM + "controller:\n  lambdas: [-12, 48, 64]\n")
    assert msg.startswith("controller.lambdas:") and "Hurwitz" in msg
    msg = _error(tmp_path, SIM + "reference:\n  freqs_hz: [1, 20000]\n")
    assert msg.startswith("reference.freqs_hz[1]:") and "Nyquist" in msg


def test_invalid_yaml(tmp_path):
    p = _write(tmp_path, "controller: [1\n")
    with pytest.raises(C.ConfigError) as exc:
        C.load(p)
    msg = str(exc.value)
    assert str(p) in msg and "invalid YAML" in msg and "line" in msg


def test_missing_file(tmp_path):
    p = tmp_path / "nope.yaml"
    with pytest.raises(C.ConfigError) as exc:
        C.load(p)
    assert str(p) in str(exc.value) and "cannot read" in str(exc.value)


@pytest.mark.parametrize("lit", ["1e7", "1E7", "1.0e7", "+1e7"])
def test_exponent_without_dot_is_float(tmp_path, lit):
    cfg = C.load(_write(tmp_path, SIM + f"observer:\n  xi: {lit}\n"))
    assert isinstance(cfg.observer.xi, float) and cfg.observer.xi == 1e7
    cfg = C.load(_write(tmp_path, SIM + "controller:\n  time_unit_s: 1e-3\n"))
    assert cfg.controller.time_unit_s == 1e-3


def test_ints_promoted_to_float_and_ints_stay_int(tmp_path):
    cfg = C.load(_write(tmp_path, SIM + "  sample_rate_hz: 20000\n  ai_bits: 16.0\n"))
    assert isinstance(cfg.daq.sample_rate_hz, float)
    assert isinstance(cfg.daq.ai_bits, int) and cfg.daq.ai_bits == 16


# ----------------------------------------------------------------- frozen, replace
def test_configs_are_frozen():
    cfg = C.load(CONFIGS / "sim.yaml")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.controller.rho2 = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.daq = None
    assert isinstance(cfg.reference.freqs_hz, tuple)


def test_replace_validates():
    cfg = C.load(CONFIGS / "sim.yaml")
    before = cfg.controller.rho2
    c2 = C.replace(cfg, **{"controller.rho2": 0.5, "reference.freqs_hz": [10.0, 50.0]})
    assert c2.controller.rho2 == 0.5 and c2.reference.freqs_hz == (10.0, 50.0) and before != 0.5
    assert cfg.controller.rho2 == before                  # the original is untouched
    with pytest.raises(C.ConfigError, match=r"^controller\.rho2:.*\[0, 20\]"):
        C.replace(cfg, **{"controller.rho2": -1.0})
    with pytest.raises(C.ConfigError, match=r"^controller\.nope: unknown key"):
        C.replace(cfg, **{"controller.nope": 1})
    with pytest.raises(C.ConfigError, match="unknown key"):
        C.replace(cfg, **{"nosection.x": 1})
    with pytest.raises(C.ConfigError, match="finite"):
        C.replace(cfg, **{"observer.xi": float("nan")})


# ----------------------------------------------------------------- CLI
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "piezo_rt.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("text,needle", [
    ("safety:\n  u_max_v: 15\n", "safety.u_max_v"),
    ("stage:\n  mechanics:\n    bogus: 1\n", "stage.mechanics.bogus"),
    ("observer:\n  method: euler\n", "unstable"),   # sim.yaml's observer, 50 times faster, at 20 kHz: euler diverges
])
def test_cli_check_bad_config_exits_2(tmp_path, text, needle):
    if needle == "unstable":
        text = (CONFIGS / "sim.yaml").read_text().replace("method: bilinear", "method: euler")
        text = re.sub(r"(?m)^  time_unit_s: \S+", "  time_unit_s: 1.5e-5", text)
        assert "method: euler" in text and "time_unit_s: 1.5e-5" in text
    p = _write(tmp_path, text, "BAD.yaml")
    res = _cli("check", p)
    assert res.returncode == 2, res.stderr
    assert needle in res.stderr
    assert "Traceback" not in res.stderr


def test_cli_check_good_config_exits_0():
    res = _cli("check", "configs/sim.yaml")
    assert res.returncode == 0, res.stderr
    assert "ok" in res.stdout
    assert "Traceback" not in res.stderr


# ----------------------------------------------------------------- files that must not surprise (issue 9)
BROKEN = {   # name: (file content, what the one-line message must say)
    "empty": (b"", "empty config"),
    "comments": (b"# a config\n\n   # with nothing in it\n", "empty config"),
    "document_marker": (b"---\n", "empty config"),
    "null": (b"~\n", "empty config"),
    "daq_empty": (b"daq: {}\n", "daq.backend: not given"),
    "no_backend": (b"daq:\n  device: Dev1\ncontroller:\n  rho2: 1.0\n", "daq.backend: not given"),
    "duplicate_section": (b"daq:\n  backend: daqmx\ncontroller:\n  rho2: 1.0\ndaq:\n  backend: sim\n",
                          "line 5: duplicate key daq (first at line 1)"),
    "duplicate_nested": (b"daq:\n  backend: sim\nstage:\n  piezo:\n    hysteresis:\n      weights: [1]\n"
                         b"      model: none\n      weights: [2]\n",
                         "line 8: duplicate key stage.piezo.hysteresis.weights (first at line 6)"),
    "duplicate_flow": (b"daq: {backend: sim, backend: daqmx}\n", "line 1: duplicate key daq.backend"),
    "invalid_utf8": (b"daq:\n  backend: sim\n  device: Dev\xff1\n", "not UTF-8 text: byte 0xff at line 3"),
    "list": (b"- daq\n- controller\n", "the document is a list"),
    "scalar": (b"just some words\n", "the document is a str"),
    "two_documents": (b"daq:\n  backend: sim\n---\ndaq:\n  backend: daqmx\n", "line 3: a second YAML document"),
    "nested_too_deep": (b"[" * 100_000 + b"\n", "nested too deeply"),
    "invalid_yaml": (b"daq:\n  backend: sim\ncontroller: [1\n", "invalid YAML: line 4"),
    # issue 15: yaml's ReaderError escaped the loader (a traceback)
    "nul": (b"daq:\n  backend: sim\x00\n", "line 2, column 15: unacceptable character #x0000"),
    "nul_only": (b"\x00" * 64, "line 1, column 1: unacceptable character #x0000"),
    "control": (b"daq:\n  backend: sim\n\x01\x02\x1b[2J\n", "line 3, column 1: unacceptable character #x0001"),
    "truncated": ((CONFIGS / "sim.yaml").read_bytes()[:(CONFIGS / "sim.yaml").read_bytes().index(b"notch_hz: [") + 14],
                  "invalid YAML: line"),
    "truncated_quote": (b"daq:\n  backend: sim\n  device: \"Dev1\n", "invalid YAML: line"),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_files_are_refused_in_one_line_naming_the_file(tmp_path, name):
    text, needle = BROKEN[name]
    p = tmp_path / f"{name}.yaml"
    p.write_bytes(text)
    with pytest.raises(C.ConfigError) as exc:
        C.load(p)
    msg = str(exc.value)
    assert needle in msg
    assert "\n" not in msg and len(msg) < 400
    if not needle.startswith("daq.backend"):          # a value error names the key path instead
        assert msg.startswith(f"{p}: ")


def test_backend_is_required_and_names_the_choices(tmp_path):
    msg = _error(tmp_path, "daq:\n  clock: virtual\n")
    assert msg.startswith("daq.backend: not given") and "sim, daqmx" in msg
    with pytest.raises(C.ConfigError, match=r"^daq\.backend: not given"):
        C.from_dict({})
    with pytest.raises(C.ConfigError, match=r"^daq\.backend: not given"):
        C.from_dict({"controller": {"rho2": 1.0}})
    assert C.from_dict({"daq": {"backend": "daqmx"}}).daq.backend == "daqmx"
    assert C.load(_write(tmp_path, SIM)).daq.backend == "sim"


def test_from_dict_refuses_a_non_mapping():
    with pytest.raises(C.ConfigError, match="mapping"):
        C.from_dict(["daq"])


def test_a_huge_integer_is_a_config_error_naming_the_key(tmp_path):
    """Python refuses to convert an integer of more than 4300 digits (ValueError): the loader says which key."""
    text = SIM + "controller:\n  rho2: " + "1" * 5000 + "\n"
    with pytest.raises(C.ConfigError, match=r"controller\.rho2: an integer of 5000 digits is not allowed: at most 30"):
        C.load(_write(tmp_path, text))
    assert C.load(_write(tmp_path, SIM + "controller:\n  r: " + "0" * 29 + "4\n")).controller.r == 4


def test_merge_keys_are_not_duplicates(tmp_path):
    """``<<: *base`` then an own key is YAML's override, said in the file: allowed."""
    cfg = C.load(_write(tmp_path, SIM + "observer: &o\n  xi: 1e6\n  mu: 2.0\n"
                                        "controller:\n  <<: {rho2: 0.5, rho1: 0.1}\n  rho2: 0.25\n"))
    assert (cfg.controller.rho2, cfg.controller.rho1, cfg.observer.xi) == (0.25, 0.1, 1e6)


def test_large_file_is_refused_before_it_is_read(tmp_path):
    """A 50 MB file (the issue's one-list config was killed at 6.9 GB RSS) is refused from its size."""
    import tracemalloc
    p = tmp_path / "big.yaml"
    with open(p, "wb") as f:
        f.write(b"reference:\n  freqs_hz: [")
        f.truncate(50 * 2**20)                                 # sparse: no 50 MB written
    tracemalloc.start()
    try:
        with pytest.raises(C.ConfigError) as exc:
            C.load(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(exc.value).startswith(f"{p}: {50 * 2**20} bytes is too large for a config")
    assert peak < 1 * 2**20                                     # nothing of the file was read


def test_size_limit_is_exactly_one_mib(tmp_path):
    head = SIM.encode() + b"# "
    p = tmp_path / "at_limit.yaml"
    p.write_bytes(head + b"x" * (C.MAX_CONFIG_BYTES - len(head) - 1) + b"\n")
    assert p.stat().st_size == C.MAX_CONFIG_BYTES
    assert C.load(p).daq.backend == "sim"
    p.write_bytes(p.read_bytes() + b"\n")
    with pytest.raises(C.ConfigError, match="too large"):
        C.load(p)


def test_a_directory_is_not_a_config(tmp_path):
    with pytest.raises(C.ConfigError, match="not a regular file"):
        C.load(tmp_path)


def test_error_messages_stay_short_whatever_the_value(tmp_path):
    long_list = "[" + ", ".join(["1"] * 20000) + "]"
    for text in (SIM + f"reference:\n  freqs_hz: {long_list}\n", SIM + f"controller:\n  rho2: {long_list}\n",
                 SIM + f"controller:\n  law: {'x' * 100000}\n", SIM + f"controller: {long_list}\n",
                 SIM + f"stage:\n  piezo:\n    creep:\n      time_constants_s: {long_list}\n"):
        msg = _error(tmp_path, text)
        assert len(msg) < 300 and "..." in msg, msg[:300]


def test_parse_value_refuses_duplicate_keys():
    with pytest.raises(C.ConfigError, match="duplicate key a"):
        C.parse_value("{a: 1, a: 2}")
    assert C.parse_value("1e7") == 1e7 and C.parse_value("[1, 2]") == [1, 2]


def test_section_from_dict_validates_one_section():
    assert C.section_from_dict("daq", {"backend": "daqmx", "ao_channel": "Dev2/ao1"}).ao_channel == "Dev2/ao1"
    with pytest.raises(C.ConfigError, match=r"^daq\.backend: not given"):
        C.section_from_dict("daq", {"ao_channel": "Dev2/ao1"})
    with pytest.raises(C.ConfigError, match=r"^daq\.ao_max_v:"):
        C.section_from_dict("daq", {"backend": "daqmx", "ao_max_v": 99})
    with pytest.raises(C.ConfigError, match="unknown section"):
        C.section_from_dict("nope", {})


BROKEN_FOR_CLI = ["empty", "daq_empty", "duplicate_section", "invalid_utf8", "two_documents", "nested_too_deep",
                  "nul", "control", "truncated"]


@pytest.mark.parametrize("name", BROKEN_FOR_CLI + ["too_large"])
def test_cli_check_refuses_broken_files_in_one_line(tmp_path, name):
    p = tmp_path / f"{name}.yaml"
    if name == "too_large":
        with open(p, "wb") as f:
            f.truncate(2 * C.MAX_CONFIG_BYTES)
        needle = "too large"
    else:
        p.write_bytes(BROKEN[name][0])
        needle = BROKEN[name][1]
    res = _cli("check", p)
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("piezo-rt: error: ") and needle in res.stderr
    assert res.stdout == ""


@pytest.mark.parametrize("command", [["run", "--duration", "0.1"], ["start", "--duration", "0.1", "--timeout", "5"]])
@pytest.mark.parametrize("name", BROKEN_FOR_CLI + ["too_large"])
def test_cli_run_and_start_refuse_broken_files_in_one_line(tmp_path, command, name):
    p = tmp_path / f"{name}.yaml"
    if name == "too_large":
        with open(p, "wb") as f:
            f.truncate(2 * C.MAX_CONFIG_BYTES)
    else:
        p.write_bytes(BROKEN[name][0])
    needle = "too large" if name == "too_large" else BROKEN[name][1]
    for d in ("run", "state"):             # were the file taken, the daemon would stay in here and stop by itself
        (tmp_path / d).mkdir(mode=0o700)
    env = {**os.environ, "RUNTIME_DIRECTORY": str(tmp_path / "run"), "STATE_DIRECTORY": str(tmp_path / "state")}
    res = subprocess.run([sys.executable, "-m", "piezo_rt.cli", command[0], str(p), *command[1:]], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("piezo-rt: error: ")
    assert needle in res.stderr and "Traceback" not in res.stderr


# ----------------------------------------------------------------- huge numbers
@pytest.mark.parametrize("key, digits", [("controller.rho2", 4000), ("controller.rho2", 400),
                                         ("safety.max_late_in_row", 5000), ("reference.freqs_hz", 4000)])
def test_huge_integers_are_a_config_error_naming_key_and_range(key, digits):
    """A 4000-digit integer (as `piezo-rt set controller.rho2=999...` sends it) is refused, not an OverflowError."""
    cfg = C.load(CONFIGS / "sim.yaml")
    value = 10**digits - 1                               # (int("9" * 5000) exceeds int_max_str_digits)
    if key == "reference.freqs_hz":
        value = [value]
    with pytest.raises(C.ConfigError) as ei:
        C.replace(cfg, **{key: value})
    msg = str(ei.value)
    assert msg.startswith(key) and f"about {digits} digits" in msg and "must be in [" in msg
    assert len(msg) < 200


def test_large_integers_within_range_still_load():
    cfg = C.load(CONFIGS / "sim.yaml")
    assert C.replace(cfg, **{"observer.xi": 10**20}).observer.xi == 1e20


def test_name_lists(tmp_path):
    cfg = C.load(_write(tmp_path, "daq:\n  backend: sim\ndaemon:\n  allowed_groups: [piezo-rt, lab]\n"
                                  "  allowed_users: piezo-rt\n"))
    assert cfg.daemon.allowed_groups == ("piezo-rt", "lab") and cfg.daemon.allowed_users == ("piezo-rt",)
    msg = _error(tmp_path, "daq:\n  backend: sim\ndaemon:\n  allowed_groups: [7]\n")
    assert msg.startswith("daemon.allowed_groups:") and "list of names" in msg


# ----------------------------------------------------------------- preallocated buffers (issue 15)
@pytest.mark.parametrize("text, key", [
    ("daq:\n  backend: sim\n  sample_rate_hz: 500000\ndaemon:\n  ring_seconds: 600\n", "daemon.ring_seconds"),
    ("daq:\n  backend: sim\n  sample_rate_hz: 500000\ndaemon:\n  stream_block_s: 1.0\n  stream_queue_blocks: 10000\n",
     "daemon.stream_queue_blocks"),
])
def test_buffers_run_cannot_allocate_are_refused_naming_the_key(tmp_path, text, key):
    msg = _error(tmp_path, text)
    assert msg.startswith(f"{key}: ") and "preallocated buffers would take" in msg and "MiB allowed" in msg
    assert "\n" not in msg
    p = _write(tmp_path, text, "big.yaml")
    res = _cli("check", p)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and key in res.stderr
    assert "Traceback" not in res.stderr


def test_the_preallocation_bound_is_what_the_daemon_allocates():
    """The bound counts every record at RECORD_BYTES_MAX, at least what the ring's record takes; the presets
    (ring, stream queues, trajectory banks) stay well inside the limit, which is at most 2 GiB."""
    from piezo_rt.runtime import layout as rl
    from piezo_rt.runtime.recfile import RECORD_DTYPE
    assert rl.N_FIELDS * np.dtype(np.float64).itemsize <= C.RECORD_BYTES_MAX      # the ring's row
    assert RECORD_DTYPE.itemsize <= C.RECORD_BYTES_MAX                             # the file's record
    cfg = C.load("sim")
    sizes = C.preallocated_bytes(cfg)
    assert sizes["daemon.ring_seconds"] == 3 * int(cfg.daemon.ring_seconds * cfg.daq.sample_rate_hz) * 128
    assert sizes["daemon.max_trajectory_samples"] == 16 * cfg.daemon.max_trajectory_samples
    assert 0 < C.preallocation_limit() <= C.MAX_PREALLOCATED_BYTES == 2 << 30
    assert sum(sizes.values()) < C.preallocation_limit() / 4
    with pytest.raises(C.ConfigError, match=r"^daemon\.ring_seconds: 300\.0 is not allowed"):
        C.replace(cfg, **{"daemon.ring_seconds": 300.0})       # 6e6 records at 20 kHz, three copies: 2.3 GB


# ----------------------------------------------------------------- late-sample limits (issue 15)
@pytest.mark.parametrize("name", ["sim", "paper"])
def test_simulated_presets_allow_a_desktop_but_at_most_100_ms_of_edges_in_a_row(name):
    cfg = C.load(name)
    rate = cfg.daq.sample_rate_hz
    assert cfg.daq.backend == "sim"
    assert 0.05 * rate <= cfg.safety.max_late_in_row <= 0.1 * rate       # tens of ms of stall, at most 100 ms
    assert cfg.safety.max_late_per_s >= 0.5 * rate                        # a busy PC misses 35-83 % of its edges


def test_the_rig_keeps_tight_late_sample_limits():
    cfg = C.load(ROOT / "hil" / "rig.yaml")
    rate = cfg.daq.sample_rate_hz
    assert cfg.daq.backend == "daqmx"
    assert cfg.safety.max_late_in_row <= 0.001 * rate and cfg.safety.max_late_per_s <= 0.01 * rate


def test_a_trip_message_names_the_setting_that_tripped_it():
    from piezo_rt.control import layout as cl
    cfg = C.replace(C.load("sim"), **{"safety.max_late_in_row": 10})
    assert cl.trip_message(cl.TRIP_LATE_ROW, cfg) == "too many late samples in a row (safety.max_late_in_row=10)"
    assert cl.trip_message(cl.TRIP_LATE_RATE, cfg).endswith("(safety.max_late_per_s=18000)")
    assert "safety.sensor_max_v=9.99" in cl.trip_message(cl.TRIP_SENSOR_RANGE, cfg)
    for code in cl.TRIP_SETTINGS:                  # every setting named is a key of the config
        for key in cl.TRIP_SETTINGS[code]:
            assert key in C.flatten(C.to_dict(cfg)), key
    assert cl.trip_message(cl.TRIP_NAN, cfg) == cl.TRIP_NAMES[cl.TRIP_NAN]


# ----------------------------------------------------------------- a preset's name for a config (issue 15)
def test_a_preset_name_is_a_config_and_a_file_of_that_name_wins(tmp_path, monkeypatch):
    assert C.to_dict(C.load("sim")) == C.to_dict(C.load(C.preset_path("sim")))
    assert C.resolve("paper.yaml") == C.preset_path("paper")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sim").write_text("daq:\n  backend: daqmx\n")
    assert C.resolve("sim") == Path("sim") and C.load("sim").daq.backend == "daqmx"
    with pytest.raises(C.ConfigError, match=r"^simm: no such file \(simm\) and no such preset; presets: paper, sim$"):
        C.load("simm")


@pytest.mark.parametrize("command", [["check"], ["run", "--duration", "0.1"], ["start", "--duration", "0.1"]])
def test_cli_commands_take_a_preset_name_where_a_config_path_goes(tmp_path, command):
    """``run sim`` and ``start sim``: the name reaches the loader (an unknown one lists the presets), and a file
    of that name in the working directory wins over the preset (an empty one is refused as a file)."""
    env = {**os.environ, "RUNTIME_DIRECTORY": str(tmp_path / "run"), "STATE_DIRECTORY": str(tmp_path / "state")}
    for d in ("run", "state"):
        (tmp_path / d).mkdir(mode=0o700)
    (tmp_path / "sim").write_text("")
    for name, needle in (("simm", "simm: no such file (simm) and no such preset; presets: paper, sim"),
                         ("sim", "sim: empty config")):
        res = subprocess.run([sys.executable, "-m", "piezo_rt.cli", command[0], name, *command[1:]], cwd=tmp_path,
                             env=env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 2 and res.stderr.count("\n") == 1 and needle in res.stderr, res.stderr
    helps = subprocess.run([sys.executable, "-m", "piezo_rt.cli", command[0], "--help"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120).stdout
    assert "a preset's name" in helps and "wins over the preset" in " ".join(helps.split())
    if command[0] == "check":
        res = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "check", "paper"], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0 and res.stdout == "paper: ok\n", res.stderr
