"""The project's front door: the README's shape, the version written once (and repeated only where a format
needs it), the Makefile's declared targets, and the documentation's relative links."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import dpfrl

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "docs").glob("*/*.md")])
"""The hand-written pages: the README and docs/ with its results and notes pages (not the report outputs under
docs/results/<experiment>/)."""


def test_readme_first_command_within_40_lines_and_under_200_lines() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) < 200, f"README.md has {len(lines)} lines"
    first_block = next(i for i, line in enumerate(lines) if line.startswith("```bash"))
    first_command = next(i for i in range(first_block + 1, len(lines)) if lines[i].strip())
    assert first_command < 40, f"README.md's first command is on line {first_command + 1}"


def test_version_agrees_with_citation_file() -> None:
    """dpfrl.__version__ is the version; CITATION.cff's format needs a copy, which must agree."""
    cff = re.search(r"^version:\s*(\S+)\s*$", (ROOT / "CITATION.cff").read_text(), re.MULTILINE)
    assert cff is not None and cff.group(1) == dpfrl.__version__
    assert 'version = { attr = "dpfrl.__version__" }' in (ROOT / "pyproject.toml").read_text()
    assert dpfrl.__version__ not in (ROOT / "README.md").read_text()


def test_every_phony_make_target_has_a_rule() -> None:
    text = (ROOT / "Makefile").read_text()
    phony = re.search(r"^\.PHONY:(.*)$", text, re.MULTILINE)
    assert phony is not None
    rules = set(re.findall(r"^([A-Za-z][\w-]*):", text, re.MULTILINE))
    assert set(phony.group(1).split()) <= rules, f"declared without a rule: {set(phony.group(1).split()) - rules}"


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors of a page: lower case, punctuation dropped, spaces as hyphens, repeats numbered."""
    out: set[str] = set()
    in_code = False
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            in_code = not in_code
        heading = None if in_code else re.match(r"#+\s+(.*)", line)
        if heading:
            base = re.sub(r"[^\w\- ]", "", heading.group(1).strip().lower()).replace(" ", "-")
            anchor, n = base, 0
            while anchor in out:
                n += 1
                anchor = f"{base}-{n}"
            out.add(anchor)
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path) -> None:
    for link in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if re.match(r"[a-z]+:", link):
            continue
        path, _, fragment = link.partition("#")
        target = (page.parent / path).resolve() if path else page
        assert target.exists(), f"{page.relative_to(ROOT)}: {link} points at nothing"
        if fragment and target.suffix == ".md":
            assert fragment in _anchors(target), f"{page.relative_to(ROOT)}: {link}: no such heading"


def test_docs_contents_page_links_every_page() -> None:
    contents = (ROOT / "docs" / "README.md").read_text()
    linked = {link.partition("#")[0] for link in re.findall(r"\]\(([^)\s]+)\)", contents)}
    pages = {p.name for p in (ROOT / "docs").glob("*.md")} - {"README.md"}
    folders = {f"{p.parent.name}/README.md" for p in (ROOT / "docs").glob("*/README.md")}
    assert pages | folders <= linked, f"not in docs/README.md: {sorted((pages | folders) - linked)}"
