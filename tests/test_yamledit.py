"""piezo_rt.tools.yamledit (``piezo-rt tune --out``): values replaced in the presets' flow style and in the block
style ``yaml.safe_dump`` writes, comments kept, missing keys added, the result checked by parsing it back."""

import yaml

import pytest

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


def test_an_edit_that_does_not_hold_is_refused():
    with pytest.raises(ValueError, match="a.b"):
        yamledit._check("a:\n  b: 1\n", {"a.b": 2})
