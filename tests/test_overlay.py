"""Configs as overlays (issue 16): ``base:`` (a preset's name or a path relative to the file) and only what
differs, merged deeply; chains, cycles and their bound; ``check --show``; ``tune --out`` of an overlay; the rig's
overlay states only what differs from its base."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from piezo_rt import config as C
from piezo_rt import yamlio
from piezo_rt.cli import tools as cli_tools

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "hil" / "rig.yaml"


def _write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "piezo_rt.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_an_overlay_over_a_preset_changes_only_what_it_states(tmp_path):
    p = _write(tmp_path / "mine.yaml", "base: sim\nsafety:\n  max_late_in_row: 20\ncontroller:\n  feedforward:\n"
                                       "    thresholds_v: [0.5]\n    weights: [0.25]\nfilters:\n")
    sim, mine = C.flatten(C.to_dict(C.load("sim"))), C.flatten(C.to_dict(C.load(p)))
    changed = {k for k in sim if sim[k] != mine[k]}
    assert changed == {"safety.max_late_in_row", "controller.feedforward.thresholds_v",
                       "controller.feedforward.weights"}
    assert mine["controller.feedforward.thresholds_v"] == [0.5]          # a list replaces the base's, whole
    assert mine["controller.feedforward.gain_nm_per_v"] == sim["controller.feedforward.gain_nm_per_v"]
    assert mine["filters.notch_hz"] == sim["filters.notch_hz"]           # an empty section changes nothing


def test_a_chain_of_relative_bases_merges_in_order(tmp_path):
    _write(tmp_path / "a" / "root.yaml", "daq:\n  backend: sim\nreference:\n  amplitude_nm: 100.0\n  offset_nm: 100.0\n")
    _write(tmp_path / "b" / "mid.yaml", "base: ../a/root.yaml\nreference:\n  amplitude_nm: 50.0\n")
    top = _write(tmp_path / "top.yaml", "base: b/mid.yaml\nreference:\n  freqs_hz: [2.0]\n")
    sources = []
    data = C.load_data(top, sources)
    assert data == {"daq": {"backend": "sim"}, "reference": {"amplitude_nm": 50.0, "offset_nm": 100.0,
                                                            "freqs_hz": [2.0]}}
    assert [Path(s).resolve() for s in sources] == [top, tmp_path / "b" / "mid.yaml", tmp_path / "a" / "root.yaml"]
    assert C.load(top).reference.amplitude_nm == 50.0


@pytest.mark.parametrize("files, needle", [
    ({"a.yaml": "base: b.yaml\n", "b.yaml": "base: a.yaml\n"}, "b.yaml: base: a.yaml: a cycle of bases: "),
    ({"a.yaml": "base: a.yaml\n"}, "a.yaml: base: a.yaml: a cycle of bases"),
    ({"a.yaml": "base: 3\n"}, "a.yaml: base: 3 is not allowed: must be a preset's name (paper, sim) or a path"),
    ({"a.yaml": "base: ''\n"}, "a.yaml: base: '' is not allowed"),
    ({"a.yaml": "base: [sim]\n"}, "a.yaml: base: ['sim'] is not allowed"),
    ({"a.yaml": "base: nothere\n"}, "a.yaml: base: nothere: no such file"),
    ({"a.yaml": "base: nothere.yaml\n"}, "nothere.yaml: cannot read config: No such file"),
    ({"a.yaml": "base: b.yaml\n", "b.yaml": "daq: [1\n"}, "a.yaml: base: "),
    ({"a.yaml": "base: b.yaml\n", "b.yaml": "daq:\n  backend: sim\x00\n"}, "unacceptable character #x0000"),
    ({"a.yaml": "daq:\n  base: sim\n  backend: sim\n"}, "daq.base: unknown key"),
])
def test_bad_bases_are_one_line_naming_the_file_and_base(tmp_path, files, needle):
    for name, text in files.items():
        _write(tmp_path / name, text)
    with pytest.raises(C.ConfigError) as exc:
        C.load(tmp_path / "a.yaml")
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg, msg
    res = _cli("check", tmp_path / "a.yaml")
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "Traceback" not in res.stderr, res.stderr


def test_a_chain_longer_than_the_bound_is_refused(tmp_path):
    n = C.MAX_BASE_CHAIN
    _write(tmp_path / f"c{n}.yaml", "daq:\n  backend: sim\n")
    for i in range(n):
        _write(tmp_path / f"c{i}.yaml", f"base: c{i + 1}.yaml\n")
    with pytest.raises(C.ConfigError, match=rf"c{n - 1}\.yaml: base: c{n}\.yaml: a chain of more than {n} configs"):
        C.load(tmp_path / "c0.yaml")
    assert C.load(tmp_path / "c1.yaml").daq.backend == "sim"           # n files: allowed


def test_every_key_the_rig_sets_differs_from_its_base():
    own = yamlio.parse(RIG.read_text(), str(RIG))
    assert own.pop("base") == "sim" and "daq" in own and "safety" in own
    base = C.flatten(C.to_dict(C.load(C.resolve("sim", relative_to=RIG))))
    stated = C.flatten(own)
    same = {k: v for k, v in stated.items() if base.get(k) == v}
    assert not same, f"hil/rig.yaml states what its base already has: {same}"
    assert set(stated) <= set(base)
    rig = C.load(RIG)
    assert rig.daq.backend == "daqmx" and rig.safety.max_late_in_row == 10
    assert rig.controller == C.load("sim").controller                 # a retuned preset is the rig's controller


def test_check_show_prints_the_merged_config_as_yaml_that_loads_back(tmp_path):
    res = _cli("check", RIG, "--show")
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f"# {RIG}: ok. The config as it runs ({RIG} over ")
    shown = yamlio.parse(res.stdout, "shown")
    assert shown == yaml.safe_load(res.stdout)                      # YAML 1.1 reads the same numbers
    assert C.from_dict(shown) == C.load(RIG)
    assert set(C.flatten(shown)) == set(C.flatten(C.to_dict(C.load(RIG))))     # every key, defaults included
    out = _cli("check", RIG)
    assert out.returncode == 0 and out.stdout.startswith(f"{RIG}: ok (over ") and "sim.yaml" in out.stdout


def test_tune_out_of_an_overlay_writes_an_overlay_over_the_same_base(tmp_path):
    base = _write(tmp_path / "lab" / "base.yaml", (ROOT / "configs" / "sim.yaml").read_text())
    src = _write(tmp_path / "lab" / "mine.yaml", "# my rig\nbase: base.yaml   # the lab's\ncontroller:\n"
                                                 "  rho2: 1.5   # mine\n")
    out = tmp_path / "tuned" / "t.yaml"
    out.parent.mkdir()
    sim = C.load(base)
    values = {"controller.rho2": 2.0, "controller.eps": 1e-05 * 1e12, "observer.xi": 1e-05,
              "controller.law": sim.controller.law, "filters.notch_hz": list(sim.filters.notch_hz),
              "controller.ki_v_per_nm_s": 0.5}
    text = cli_tools.tuned_text(src, out, values)
    out.write_text(text)
    own = yamlio.parse(text, "t")
    assert own["base"] == "../lab/base.yaml"                         # the same base, seen from out's directory
    assert C.flatten({k: v for k, v in own.items() if k != "base"}) == {
        "controller.rho2": 2.0, "controller.eps": 1e7, "observer.xi": 1e-05, "controller.ki_v_per_nm_s": 0.5}
    assert "# my rig" in text and "# mine" in text
    assert yaml.safe_load(text)["observer"]["xi"] == 1e-05             # a number to YAML 1.1 too, not '1e-05'
    tuned = C.load(out)
    assert tuned.controller.rho2 == 2.0 and tuned.observer.xi == 1e-05 and tuned.filters == sim.filters
    preset = _write(tmp_path / "p.yaml", "base: sim\nreference:\n  amplitude_nm: 20.0\n")
    assert yamlio.parse(cli_tools.tuned_text(preset, out, {"controller.rho2": 2.5}), "t")["base"] == "sim"


def test_tune_says_which_stage_it_tunes_on(tmp_path):
    sim = C.load("sim")
    line = cli_tools.stage_line(sim, "configs/sim.yaml", None)
    assert "\n" not in line and "stage: section of configs/sim.yaml:" in line and "simulated plant itself" in line
    rig = cli_tools.stage_line(C.load(RIG), RIG, None)
    assert "simulated plant" not in rig and "not a model measured on this rig" in rig
    assert f"sim.yaml (the base of {RIG})" in rig                      # the rig states no stage: its base's
    bare = _write(tmp_path / "bare.yaml", "daq:\n  backend: sim\n")
    assert "on the defaults' stage:" in cli_tools.stage_line(C.load(bare), bare, None)
    assert "model.yaml (--stage)" in cli_tools.stage_line(sim, "configs/sim.yaml", "model.yaml")
