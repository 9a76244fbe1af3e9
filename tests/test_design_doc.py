"""Every "design.md section N" (or ``design.md#anchor``) cited in the code and the README names a heading that
exists in docs/design.md."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
# "design.md section 7", "design.md sections 8 and 11", "design.md section 7's", across a line break and a
# comment marker ("design.md\n#: section 7")
SECTION = re.compile(r"design\.md[\s#:]*sections?\s+(\d+(?:(?:\s*,\s*|\s+and\s+)\d+)*)")
ANCHOR = re.compile(r"design\.md#([A-Za-z0-9_-]+)")


def _sources() -> list[Path]:
    files = [ROOT / "README.md"]
    for folder in ("psirl", "models", "analysis", "tests"):
        files += sorted((ROOT / folder).rglob("*.py"))
    return [f for f in files if f.resolve() != Path(__file__).resolve()]  # this file quotes examples


def _headings() -> tuple[set[int], set[str]]:
    numbers, slugs = set(), set()
    for line in DESIGN.read_text().splitlines():
        match = re.match(r"#{2,6}\s+(.*)", line)
        if not match:
            continue
        title = match.group(1).strip()
        number = re.match(r"(\d+)\.", title)
        if number and line.startswith("## "):
            numbers.add(int(number.group(1)))
        # GitHub's anchor: lower case, punctuation dropped, spaces to hyphens
        slugs.add(re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", title.lower())))
    return numbers, slugs


def _citations() -> list[tuple[str, str]]:
    found = []
    for path in _sources():
        text = path.read_text()
        for match in SECTION.finditer(text):
            found += [(str(path.relative_to(ROOT)), n) for n in re.findall(r"\d+", match.group(1))]
        found += [(str(path.relative_to(ROOT)), f"#{a}") for a in ANCHOR.findall(text)]
    return found


def test_the_citations_are_found():
    # a broken pattern would make the next test pass vacuously
    cited = {c for _, c in _citations()}
    assert {"2", "6", "7", "8", "9", "11"} <= cited
    text = "see design.md\n    #: section 7's correction; design.md sections 8 and 11"
    assert SECTION.findall(text) == ["7", "8 and 11"]


def test_design_doc_has_numbered_sections():
    numbers, _ = _headings()
    assert numbers == set(range(1, max(numbers) + 1)) and len(numbers) >= 11


@pytest.mark.parametrize("where,cited", sorted(set(_citations())))
def test_every_citation_resolves(where, cited):
    numbers, slugs = _headings()
    if cited.startswith("#"):
        assert cited[1:] in slugs, f"{where} cites design.md{cited}, which has no such heading"
    else:
        assert int(cited) in numbers, f"{where} cites design.md section {cited}, which does not exist"
