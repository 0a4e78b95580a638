"""docs/results.md is written by `piezo-rt report`: its fast tables regenerate here to the printed digit.

The simulations are deterministic, so a stale page (the code or a preset changed and the page was not
regenerated) or a hand-edited table fails; so does a Table 1 that got worse. The machine, date, commit
and benchmark lines are outside the compared sections.
"""

import copy
import difflib
import re
from pathlib import Path

import pytest

from piezo_rt.tools import report

PAGE = Path(__file__).resolve().parents[1] / "docs" / "results.md"
REGENERATE = "piezo-rt report --out docs/results.md"


@pytest.fixture(scope="module")
def quick():
    return report.collect(None, quick=True)


@pytest.fixture(scope="module")
def committed():
    return report.read_sections(PAGE.read_text(encoding="utf-8"))


def _mismatch(name, fresh, page):
    diff = "\n".join(difflib.unified_diff(page.splitlines(), fresh.splitlines(), "docs/results.md", "regenerated",
                                          lineterm=""))
    return f"docs/results.md section {name} is stale or edited by hand; regenerate: {REGENERATE}\n{diff}"


def test_the_page_has_every_section(committed):
    want = {f"table1-{a:g}" for a in report.AMPLITUDES_NM} | {"table2", "paper", "robustness", "derivatives", "bench"}
    assert want <= set(committed), sorted(want - set(committed))


def test_the_fast_tables_regenerate_to_the_printed_digit(quick, committed):
    fresh = report.sections(quick)
    assert set(report.QUICK) <= set(fresh)
    for name in report.QUICK:
        assert fresh[name] == committed[name], _mismatch(name, fresh[name], committed[name])


def test_table1_is_within_a_third_of_the_paper_at_every_frequency(quick):
    rows = quick["table1-312.5"]["rows"]
    assert [r["f_hz"] for r in rows] == [1.0, 10.0, 50.0, 100.0]
    for r in rows:
        assert r["e_percent"] <= r["paper_e_percent"] / 3.0, r


def test_a_table1_one_and_a_half_times_worse_does_not_match_the_page(quick, committed):
    worse = copy.deepcopy(quick)
    for r in worse["table1-312.5"]["rows"]:
        r["e_rms_nm"] *= 1.5
        r["e_percent"] *= 1.5
    assert report.sections(worse)["table1-312.5"] != committed["table1-312.5"]


def test_the_page_reads_back_what_it_wrote(quick):
    page = report.render(quick)
    assert report.read_sections(page) == report.sections(quick)
    assert "--quick" in page and quick["meta"]["commit"] in page


# ------------------------------------------------------------------ the documentation around the page
ROOT = PAGE.parents[1]
_LINK = re.compile(r"\]\(([^)\s]+)\)")


def _slug(heading):
    """GitHub's anchor of a markdown heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return s.replace(" ", "-")


def _anchors(path):
    return {_slug(h) for h in re.findall(r"^#+ (.+)$", path.read_text(encoding="utf-8"), re.M)}


def test_the_readme_is_short_and_starts_with_the_two_commands():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.encode()) <= 16 * 1024
    first_screen = "\n".join(text.splitlines()[:40])
    assert ".venv/bin/piezo-rt run configs/sim.yaml --duration 5" in first_screen
    assert ".venv/bin/python -m pytest -q" in first_screen


@pytest.mark.parametrize("page", ["README.md"] + sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")))
def test_every_relative_link_and_anchor_resolves(page):
    path = ROOT / page
    for target in _LINK.findall(path.read_text(encoding="utf-8")):
        if "://" in target or target.startswith("mailto:"):
            continue
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        assert dest.exists(), f"{page}: {target}"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest), f"{page}: {target}: no heading with that anchor"


def test_nothing_points_at_notes_outside_the_project():
    needle = "NO" + "TES"                       # not spelled out: this file would find itself
    hits = []
    for p in list(ROOT.glob("*.md")) + [q for d in ("docs", "configs", "hil", "piezo_rt", "tests", "systemd")
                                        for q in (ROOT / d).rglob("*") if q.is_file()]:
        if p.suffix in (".md", ".py", ".yaml", ".c", ".service", ".conf", ".sh", ".txt"):
            hits += [f"{p.relative_to(ROOT)}:{i}" for i, ln in enumerate(p.read_text(errors="replace").splitlines(), 1)
                     if needle in ln]
    assert not hits, hits


def test_report_refuses_an_out_it_cannot_write_before_running_anything(tmp_path):
    from piezo_rt.cli.parser import main
    assert main(["report", "--quick", "--out", str(tmp_path)]) == 2                      # a directory
    assert main(["report", "--quick", "--out", str(tmp_path / "no" / "page.md")]) == 2   # no such directory
