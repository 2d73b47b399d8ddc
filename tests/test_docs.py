"""Every relative link of the README and of `docs/*.md` resolves.

A link `[text](target)` or an image `![alt](target)` whose target is not an absolute URL
(`http:`, `https:`, `mailto:`) must name an existing file or folder, relative to the file
that holds the link; with an anchor (`path#anchor`, or `#anchor` alone for the same file)
into a Markdown file, that file must have a heading whose GitHub-style slug is the anchor.
Links inside code (fenced blocks and inline code spans) are not links.
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

ABSOLUTE = ("http:", "https:", "mailto:")
FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
CODE_SPAN = re.compile(r"(`+)(.+?)\1")
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
INLINE_LINK_TEXT = re.compile(r"!?\[([^\]]*)\]\([^)]*\)")


def prose_lines(text: str) -> list[tuple[int, str]]:
    """`(line number, line)` of the lines outside fenced code blocks."""
    lines, fenced = [], None
    for number, line in enumerate(text.splitlines(), 1):
        fence = FENCE.match(line)
        if fence:
            if fenced is None:
                fenced = fence.group(1)
            elif fence.group(1) == fenced:
                fenced = None
            continue
        if fenced is None:
            lines.append((number, line))
    return lines


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: its text lower-cased, punctuation other than `-` and
    `_` removed, each space made a `-`."""
    text = INLINE_LINK_TEXT.sub(r"\1", heading)
    text = CODE_SPAN.sub(r"\2", text).strip().lower()
    kept = "".join(c for c in text if c.isalnum() or c in "-_ ")
    return kept.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors of a Markdown file's headings (a repeated slug gets `-1`, `-2`, …)."""
    seen: dict[str, int] = {}
    found = set()
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        match = HEADING.match(line)
        if not match:
            continue
        base = slug(match.group(2))
        count = seen.get(base, 0)
        seen[base] = count + 1
        found.add(base if count == 0 else f"{base}-{count}")
    return found


def links(path: Path) -> list[tuple[int, str]]:
    """`(line number, target)` of every Markdown link and image of a file."""
    found = []
    for number, line in prose_lines(path.read_text(encoding="utf-8")):
        line = CODE_SPAN.sub(lambda m: " " * len(m.group(0)), line)
        found.extend((number, m.group(1)) for m in LINK.finditer(line))
    return found


def broken_links(path: Path) -> list[str]:
    """What is wrong with the relative links of the Markdown file `path`, one message per
    broken link, naming its line; empty when every link resolves."""
    problems = []
    for number, target in links(path):
        if not target or target.lower().startswith(ABSOLUTE):
            continue
        where = f"{path.name}:{number}: {target}"
        file_part, _, anchor = target.partition("#")
        linked = (path.parent / unquote(file_part)).resolve() if file_part else path
        if not linked.exists():
            problems.append(f"{where}: no such file {linked}")
            continue
        if anchor and linked.suffix == ".md" and linked.is_file():
            if unquote(anchor).lower() not in anchors(linked):
                problems.append(f"{where}: no heading #{anchor} in {linked.name}")
    return problems


@pytest.mark.parametrize("document", DOCUMENTS, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(document: Path) -> None:
    assert broken_links(document) == []


def test_the_documents_exist() -> None:
    assert (ROOT / "README.md").is_file()
    assert len(DOCUMENTS) > 1, "docs/*.md found none"


def test_slug_is_githubs() -> None:
    assert slug("Retrieval quality (`viewfinder eval`)") == "retrieval-quality-viewfinder-eval"
    assert slug("The index's lifecycle") == "the-indexs-lifecycle"
    assert slug("Replicas under load (`benchmarks/load.py`)") == (
        "replicas-under-load-benchmarksloadpy"
    )
    assert slug("What `search_time_ab` costs") == "what-search_time_ab-costs"
    assert slug("A [linked](x.md) heading") == "a-linked-heading"


def test_broken_links_are_reported(tmp_path: Path) -> None:
    (tmp_path / "other.md").write_text("# Other page\n\n## Part two\n", encoding="utf-8")
    (tmp_path / "picture.png").write_bytes(b"\x89PNG")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n## Good section\n\n"
        "Fine: [other](other.md), [part](other.md#part-two), [here](#good-section),\n"
        "![a picture](picture.png), [web](https://example.org/x), [mail](mailto:a@b.org).\n"
        "Broken: [gone](missing.md), [bad anchor](other.md#part-three),\n"
        "[bad in-page](#no-such-section), ![no picture](nothing.png).\n\n"
        "```\n[in a code block](not-a-link.md)\n```\n"
        "and `[in code](not-a-link-either.md)`.\n",
        encoding="utf-8",
    )
    problems = broken_links(page)
    assert len(problems) == 4, problems
    for target in ("missing.md", "other.md#part-three", "#no-such-section", "nothing.png"):
        assert any(f": {target}: " in problem for problem in problems), (target, problems)
    assert all("page.md:" in problem for problem in problems)
    assert not any("not-a-link" in problem for problem in problems)
