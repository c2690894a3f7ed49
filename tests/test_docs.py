"""The documents in docs/ match the code: every "§N" the code cites is a heading of
docs/model.md (§1–§10 first, in order, later models from §11 on), and docs/mavlink.md's mode
table gives every flight mode of drone/vehicle/copter.py its number."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from drone.vehicle.copter import Mode

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "docs" / "model.md"
MAVLINK = ROOT / "docs" / "mavlink.md"
#: Packages whose comments and docstrings cite the model by section.
CITING = ("coordinator", "robots", "drone")
#: "§5", "§ 6", and both ends of a range such as "§5–6" or "§3-4".
CITATION = re.compile(r"§\s?(\d+)(?:\s?[–-]\s?(\d+))?")
HEADING = re.compile(r"^## §(\d+) \S", re.MULTILINE)


def cited_sections(text: str) -> set[int]:
    """Section numbers cited in ``text``, range ends included."""
    out: set[int] = set()
    for first, last in CITATION.findall(text):
        out.add(int(first))
        if last:
            out.add(int(last))
    return out


def model_headings() -> list[int]:
    return [int(n) for n in HEADING.findall(MODEL.read_text(encoding="utf-8"))]


def test_citation_pattern() -> None:
    # The scan below is only as good as this pattern: singles, spaced, ranges, and no digits
    # that merely follow a section (e.g. "§10 (ties" or "§9's").
    got = cited_sections("spec §5–6 and § 7, §3-4; §10 (ties), §9's maps")
    assert got == {3, 4, 5, 6, 7, 9, 10}
    assert cited_sections("supplementary §VI, no number") == set()


def test_every_cited_section_has_a_heading() -> None:
    headings = set(model_headings())
    missing: dict[int, list[str]] = {}
    sources = [p for package in CITING for p in sorted((ROOT / package).rglob("*.py"))]
    assert sources, "no source files found to scan"
    cited_anywhere: set[int] = set()
    for path in sources:
        cited = cited_sections(path.read_text(encoding="utf-8"))
        cited_anywhere |= cited
        for n in cited - headings:
            missing.setdefault(n, []).append(str(path.relative_to(ROOT)))
    assert cited_anywhere, "the code cites no section at all: is the pattern still right?"
    assert not missing, (
        f"sections cited in the code but not headed '## §N ' in docs/model.md: {missing}"
    )


def test_model_sections_in_order() -> None:
    headings = model_headings()
    assert headings[:10] == list(range(1, 11)), headings
    later = headings[10:]
    # Models added later take §11 on, each once, in order.
    assert later == list(range(11, 11 + len(later))), headings


@pytest.mark.parametrize("mode", list(Mode), ids=lambda m: m.name)
def test_mavlink_mode_table_matches_vehicle(mode: Mode) -> None:
    text = MAVLINK.read_text(encoding="utf-8")
    row = re.search(rf"^\|\s*`{mode.name}`\s*\|\s*(\d+)\s*\|", text, re.MULTILINE)
    assert row is not None, f"docs/mavlink.md has no mode-table row for {mode.name}"
    assert int(row.group(1)) == int(mode), f"{mode.name} is {int(mode)} in drone/vehicle/copter.py"
