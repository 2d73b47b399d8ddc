"""The examples of docs/python.md run: each `pycon` block's `>>>` lines are a doctest,
run in order in one namespace, in a folder laid out as `viewfinder demo --no-serve` leaves
one (`index.sqlite`, a private copy of the demo index, with `images/` and `queries/`)."""

from __future__ import annotations

import doctest
import re
from pathlib import Path

import pytest
from demo_index import BuiltIndex, copy_index

ROOT = Path(__file__).resolve().parents[1]
DOCUMENT = ROOT / "docs" / "python.md"
#: A fenced block of a Python session: its opening fence, its text, its closing fence.
SESSION = re.compile(r"^```pycon\n(.*?)^```$", re.DOTALL | re.MULTILINE)
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def sessions_only(text: str) -> str:
    """`text` with every line outside the `pycon` blocks blanked, so that line numbers in
    a failure's report are the document's."""
    kept = ["" for _ in text.splitlines()]
    for block in SESSION.finditer(text):
        first = text.count("\n", 0, block.start(1))
        for offset, line in enumerate(block.group(1).splitlines()):
            kept[first + offset] = line
    return "\n".join(kept) + "\n"


def test_sessions_only_keeps_the_sessions_at_their_lines() -> None:
    text = "# Title\n\n```pycon\n>>> 1 + 1\n2\n```\n\n```python\nx = 1\n```\n"
    kept = sessions_only(text).splitlines()
    assert kept[3:5] == [">>> 1 + 1", "2"] and not any(kept[:3] + kept[5:])


@pytest.fixture
def demo_folder(built_index: BuiltIndex, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    copy_index(built_index.path, tmp_path)
    (tmp_path / "images").symlink_to(built_index.collection.images_dir)
    (tmp_path / "queries").symlink_to(built_index.collection.queries_dir)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_the_examples_of_the_python_docs_run(demo_folder: Path) -> None:
    text = sessions_only(DOCUMENT.read_text(encoding="utf-8"))
    test = doctest.DocTestParser().get_doctest(text, {}, DOCUMENT.name, str(DOCUMENT), 0)
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    report: list[str] = []
    runner.run(test, out=report.append)
    assert runner.failures == 0, "".join(report)
    assert runner.tries >= 30, runner.tries  # the examples were found
    assert not (demo_folder / "missing.sqlite").exists()
