"""The README's Python snippets run as written, and every relative link in README.md and docs/ resolves."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TOUR = "## Quick tour in Python"  # the README section whose ```python blocks are run here

FENCE = re.compile(r"^```.*?^```[ \t]*$", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]\n]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
SNIPPET = re.compile(r'^--8<-- "([^":]+)(?::[\w-]*)*"$', re.MULTILINE)  # a file, optionally a line range or a section


def section(text: str, heading: str) -> str:
    start = text.index(heading + "\n")
    rest = text[start + len(heading) + 1 :]
    end = re.search(r"^## ", rest, re.MULTILINE)
    return rest if end is None else rest[: end.start()]


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", text, re.MULTILINE | re.DOTALL)


def doc_files() -> list[Path]:
    pages = sorted({p.resolve(): p for p in (ROOT / "docs").rglob("*.md")}.values())
    return [README, *pages]


def relative_links(text: str) -> list[str]:
    prose = CODE_SPAN.sub("", FENCE.sub("", text))
    links = [m.group(1) for m in LINK.finditer(prose)]
    return [t for t in links if not re.match(r"^[a-z][a-z0-9+.-]*:", t) and not t.startswith("#")]


def test_readme_quick_tour_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    blocks = python_blocks(section(README.read_text(), TOUR))
    assert len(blocks) == 3, f"the README's {TOUR!r} should hold three python blocks, found {len(blocks)}"
    monkeypatch.chdir(ROOT)  # the snippets name the committed agent by its path from the repository root
    namespace: dict = {"__name__": "readme_tour"}
    for i, block in enumerate(blocks, 1):
        exec(compile(block, f"README.md {TOUR!r} block {i}", "exec"), namespace)
    # What each snippet claims: the chosen start fails, the search finds a failure within its budget,
    # and the estimate is a probability inside its own interval, under its certified bound.
    assert namespace["info"]["failure"] is True
    found = namespace["found"]
    assert found.found and 1 <= found.episodes <= 100
    est = namespace["est"]
    assert est.episodes == 50
    assert 0.0 <= est.ci_low <= est.p <= est.ci_high <= 1.0
    assert est.p <= est.certified_high <= 1.0 and math.isfinite(est.certified_high)


def test_readme_is_short() -> None:
    lines = README.read_text().count("\n")
    assert lines <= 200, f"README.md has {lines} lines; move the detail into a page under docs/"


@pytest.mark.parametrize("page", doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path) -> None:
    text = page.read_text()
    missing = [t for t in relative_links(text) if not (page.parent / t.split("#")[0]).exists()]
    missing += [s for s in SNIPPET.findall(text) if not (ROOT / s).exists()]  # tables included from benchmarks/
    assert not missing, f"{page.relative_to(ROOT)} links to files that do not exist: {missing}"


def test_no_issue_numbers_in_user_facing_text() -> None:
    pages = [*doc_files(), ROOT / "benchmarks" / "README.md"]
    found = ((p, m.group(0)) for p in pages for m in re.finditer(r"(?i)\bissue \d+", p.read_text()))
    hits = [f"{p.relative_to(ROOT)}: {text!r}" for p, text in found]
    assert not hits, "user-facing text names development issues: " + "; ".join(hits)
