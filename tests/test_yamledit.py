"""piezo_rt.tools.yamledit (``piezo-rt tune --out``): values replaced in the presets' flow style and in the block
style ``yaml.safe_dump`` writes, comments kept, missing keys added, the result checked by parsing it back; and the
project's one YAML writer (piezo_rt.yamlio) that it, ``identify`` and ``check --show`` write with."""

import math

import numpy as np
import pytest
import yaml

from piezo_rt import config as C
from piezo_rt import yamlio
from piezo_rt.errors import ConfigError
from piezo_rt.tools import yamledit

SIM = open("configs/sim.yaml").read()
VALUES = {"controller.eps": 1.25, "controller.feedforward.thresholds_v": [0.5, 1.5],
          "controller.feedforward.weights": [0.25, 0.75], "filters.notch_hz": [812.5],
          "controller.feedforward.enabled": False, "reference.kind": "triangle"}


def _get(data, key):
    for part in key.split("."):
        data = data[part]
    return data


@pytest.mark.parametrize("style", ["preset", "safe_dump"])
def test_values_are_replaced_and_the_rest_is_kept(style):
    text = SIM if style == "preset" else yaml.safe_dump(yaml.safe_load(SIM), sort_keys=False)
    out = yamledit.replace_values(text, VALUES)
    before, after = yaml.safe_load(text), yaml.safe_load(out)
    for key, value in VALUES.items():
        assert _get(after, key) == value, key
    for key in ("controller.pi", "stage", "observer", "safety", "daemon"):
        assert _get(after, key) == _get(before, key), key
    assert set(after) == set(before)
    if style == "preset":
        assert "# E-509 sensor monitor output" in out and len(out.splitlines()) == len(SIM.splitlines())


def test_a_missing_key_goes_to_the_end_of_its_section():
    text = "a:\n  b: 1\n  c:\n  - 1\n  - 2\nd:\n  e: x  # kept\n"
    out = yamledit.replace_values(text, {"a.f": 2.5, "a.c": [3], "g.h": True})
    assert yaml.safe_load(out) == {"a": {"b": 1, "c": [3], "f": 2.5}, "d": {"e": "x"}, "g": {"h": True}}
    assert "# kept" in out


def test_an_edit_that_does_not_hold_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"^a\.b: reads back as 1 after the edit, not 2"):
        yamledit._check("a:\n  b: 1\n", {"a.b": 2})
    with pytest.raises(ConfigError, match=r"^a\.c: missing after the edit"):
        yamledit._check("a:\n  b: 1\n", {"a.c": 2})


def test_small_floats_are_written_as_numbers_yaml_reads_back():
    """tune --out wrote ``1e-05``, which YAML 1.1 (yaml.safe_load, and the check after the edit) reads as a
    string: the tune ended with a bare ValueError."""
    values = {"controller.pi.kp_v_per_nm": 1e-05, "observer.xi": 1e20, "controller.rho2": 2.0,
              "filters.notch_hz": [1e-05, 812.5]}
    out = yamledit.replace_values(SIM, values)
    after = yaml.safe_load(out)
    assert after["controller"]["pi"]["kp_v_per_nm"] == 1e-05 and after["observer"]["xi"] == 1e20
    assert after["filters"]["notch_hz"] == [1e-05, 812.5]
    assert "kp_v_per_nm: 1.0e-05" in out


@pytest.mark.parametrize("value, text", [
    (1e-05, "1.0e-05"), (1e20, "1.0e+20"), (0.1, "0.1"), (-2.5e-300, "-2.5e-300"), (3, "3"), (True, "true"),
    (np.float64(1e-07), "1.0e-07"), (np.float32(0.5), "0.5"), (np.int64(7), "7"), (np.bool_(False), "false"),
    (math.inf, ".inf"), (-math.inf, "-.inf"), (math.nan, ".nan"),
])
def test_numbers_read_back_as_the_same_number_by_both_yamls(value, text):
    assert yamlio.number(value) == text
    for back in (yaml.safe_load(text), yamlio.parse_value(text)):
        assert type(back) is type(value.item() if hasattr(value, "item") else value)
        assert back == value or (math.isnan(back) and math.isnan(value))


@pytest.mark.parametrize("s", ["Dev1/ai0", "prandtl_ishlinskii", "1e5", "1.0", "true", "null", "~", "yes", "",
                               "a: b", "# x", "- x", "[1]", "it's", 'say "hi"', "tab\there", "line\nbreak", "µm",
                               " lead", "0x10", "0o17", "12:30"])
def test_strings_read_back_as_strings_by_both_yamls(s):
    text = yamlio.scalar(s)
    assert yaml.safe_load(text) == s and yamlio.parse_value(text) == s, text


def test_dump_of_a_whole_config_reads_back_exactly():
    data = C.to_dict(C.load("sim"))
    text = yamlio.dump(data)
    assert yaml.safe_load(text) == data and yamlio.parse(text) == data
    assert C.from_dict(yamlio.parse(text)) == C.load("sim")
    assert yamlio.dump({"a": {}, "b": {"c": []}}) == "a: {}\nb:\n  c: []\n"
    assert yaml.safe_load(yamlio.dump({"a": {}, "b": {"c": []}})) == {"a": {}, "b": {"c": []}}
