"""README.md and docs/*.md stand on their own in a clone.

Every relative Markdown link (and image) points at a file or directory inside the
repository, and nothing sends the reader to notes that live outside it.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

_FENCE = re.compile(r"^```.*?^```\s*$", re.S | re.M)
_CODE_SPAN = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|//|#)", re.I)
_OUTSIDE = ("shared notes", "../shared", "DESIGN.md", "ARCHITECTURE.md")


def links(text: str) -> list[str]:
    """Targets of the Markdown links and images in ``text``, outside code."""
    prose = _CODE_SPAN.sub("", _FENCE.sub("", text))
    return _LINK.findall(prose)


def relative_targets(text: str) -> list[str]:
    """The link targets that are paths in the repository (no URL, no bare anchor)."""
    return [t.split("#", 1)[0] for t in links(text) if not _EXTERNAL.match(t)]


def test_link_parser() -> None:
    text = (
        "[a](docs/design.md) ![b](docs/x.png) [c](https://example.org) [d](#layers)\n"
        "[e](../plant#top) `[f](not/a/link.md)`\n```\n[g](in/a/fence.md)\n```\n"
    )
    assert relative_targets(text) == ["docs/design.md", "docs/x.png", "../plant"]


def test_there_is_a_design_document() -> None:
    assert (ROOT / "docs" / "design.md").is_file()
    assert "docs/design.md" in relative_targets((ROOT / "README.md").read_text())


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve_inside_the_repository(doc: Path) -> None:
    for target in relative_targets(doc.read_text(encoding="utf-8")):
        path = (doc.parent / target).resolve()
        assert path.is_relative_to(ROOT), f"{doc.name}: {target} leaves the repository"
        assert path.exists(), f"{doc.name}: {target} does not exist"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_reference_to_material_outside_the_repository(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    for phrase in _OUTSIDE:
        assert phrase not in text, f"{doc.name} mentions {phrase!r}"


def test_scripting_guide_builds_its_study() -> None:
    text = (ROOT / "docs" / "scripting.md").read_text()
    (block,) = re.findall(r"^```python runnable\n(.*?)^```", text, re.S | re.M)
    names: dict[str, object] = {}
    exec(compile(block, "docs/scripting.md", "exec"), names)
    study = names["study"]
    assert [r.label for r in study.rows()][-1] == "pf/mpc"
    assert study.estimators[1].settings_dict == {"n_particles": 1000}
