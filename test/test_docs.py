"""The reference documentation names what the code has: docs/topics.md's parameter table lists
every parameter the node declares, and nothing the node does not declare."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from npts_roll.jobs.settings import ROS_OWN_PARAMETERS, parameter_specs

TOPICS_MD = Path(__file__).resolve().parent.parent / "docs" / "topics.md"


def parameter_table_names(text: str) -> set[str]:
    """The backticked names in the first column of the table headed ``| parameter | default |``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| parameter | default"))
    names: set[str] = set()
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        names |= set(re.findall(r"`([A-Za-z0-9_.]+)`", line.split("|")[1]))
    return names


def test_parameter_table_names_every_declared_parameter_and_no_other() -> None:
    declared = {s.name for s in parameter_specs()}
    documented = parameter_table_names(TOPICS_MD.read_text(encoding="utf-8"))
    assert declared - documented == set(), "declared but not in docs/topics.md's parameter table"
    assert documented - declared - set(ROS_OWN_PARAMETERS) == set(), "in the table but not declared"
    assert len(declared) > 50  # the table parsed is the node's, not an empty one


def test_parameter_table_reader_sees_a_missing_row() -> None:
    text = TOPICS_MD.read_text(encoding="utf-8")
    row = next(line for line in text.splitlines() if line.startswith("| `trip.sync_period_s`"))
    assert "trip.sync_period_s" not in parameter_table_names(text.replace(row + "\n", ""))


ROOT = TOPICS_MD.parent.parent
DOCS = ROOT / "docs"


def _anchors(md: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    out = set()
    for line in md.splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            out.add(re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", title)))
    return out


def _relative_links(md: str) -> list[str]:
    return [t for t in re.findall(r"\]\(([^)\s]+)\)", md) if not re.match(r"[a-z]+:", t)]


def test_the_readme_is_a_front_door_that_reaches_every_doc_page() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 200
    linked = {Path(t.split("#")[0]).name for t in _relative_links(readme) if t.startswith("docs/")}
    pages = {p.name for p in DOCS.glob("*.md")}
    assert pages - linked == set(), "doc pages the README does not link"
    assert len(pages) >= 10


@pytest.mark.parametrize("page", ["README.md", *sorted(f"docs/{p.name}" for p in DOCS.glob("*.md"))])
def test_every_relative_link_and_anchor_resolves(page: str) -> None:
    src = ROOT / page
    text = src.read_text(encoding="utf-8")
    for target in _relative_links(text):
        path, _, anchor = target.partition("#")
        dest = (src.parent / path).resolve() if path else src
        assert dest.exists(), f"{page}: link to {target} names no file"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest.read_text(encoding="utf-8")), f"{page}: no heading for #{anchor}"
