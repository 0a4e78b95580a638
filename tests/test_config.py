"""Tests of piezo_rt.config: presets load, every bad value is a ConfigError naming
the key path and the rule, configs are frozen, replace() validates, and the CLI's
``check`` exits 2 without a traceback."""

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import pytest

from piezo_rt import config as C

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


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
    msg = _error(tmp_path, "reference:\n  freqs_hz: [1, .nan]\n")
    assert msg.startswith("reference.freqs_hz[1]:")
    assert "finite" in msg and "[0, 250000)" in msg   # the Nyquist rule follows in the cross-checks


def test_cross_checks_name_keys(tmp_path):
    msg = _error(tmp_path, "safety:\n  u_max_v: 11\n")          # inside [-2, 12] but outside AO ±10 V
    assert "safety.u_min_v/u_max_v" in msg and "daq.ao_min_v" in msg
    msg = _error(tmp_path, "controller:\n  lambdas: [12, 48]\n")
    assert msg.startswith("controller.lambdas:") and "r - 1 = 3" in msg
    msg = _error(tmp_path, "controller:\n  lambdas: [-12, 48, 64]\n")
    assert msg.startswith("controller.lambdas:") and "Hurwitz" in msg
    msg = _error(tmp_path, "reference:\n  freqs_hz: [1, 20000]\n")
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
    cfg = C.load(_write(tmp_path, f"observer:\n  xi: {lit}\n"))
    assert isinstance(cfg.observer.xi, float) and cfg.observer.xi == 1e7
    cfg = C.load(_write(tmp_path, "controller:\n  time_unit_s: 1e-3\n"))
    assert cfg.controller.time_unit_s == 1e-3


def test_ints_promoted_to_float_and_ints_stay_int(tmp_path):
    cfg = C.load(_write(tmp_path, "daq:\n  sample_rate_hz: 20000\n  ai_bits: 16.0\n"))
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
    c2 = C.replace(cfg, **{"controller.rho2": 0.5, "reference.freqs_hz": [10.0, 50.0]})
    assert c2.controller.rho2 == 0.5 and c2.reference.freqs_hz == (10.0, 50.0)
    assert cfg.controller.rho2 == 1.0                     # the original is untouched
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
    ("observer:\n  method: euler\n", "unstable"),   # sim.yaml's observer at 20 kHz: euler diverges
])
def test_cli_check_bad_config_exits_2(tmp_path, text, needle):
    if needle == "unstable":
        text = (CONFIGS / "sim.yaml").read_text().replace("method: bilinear", "method: euler")
        assert "method: euler" in text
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
    cfg = C.load(_write(tmp_path, "daemon:\n  allowed_groups: [piezo-rt, lab]\n  allowed_users: piezo-rt\n"))
    assert cfg.daemon.allowed_groups == ("piezo-rt", "lab") and cfg.daemon.allowed_users == ("piezo-rt",)
    msg = _error(tmp_path, "daemon:\n  allowed_groups: [7]\n")
    assert msg.startswith("daemon.allowed_groups:") and "list of names" in msg
