"""Every command's help and usage errors, as a person reads them at 80 columns: the text of
the help strings whole, paragraphs wrapped without orphan lines, conventional metavars, no
completion options below the top level, and refused values in click's words."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from viewfinder.indexer.descriptor_code import train_descriptor_code
from viewfinder.service.cli import COMMANDS, app, load_command
from viewfinder.service.cli.index import build_options

#: Square-bracketed text in a help string (`'viewfinder[cluster]'`).
BRACKETED = re.compile(r"\[[^\[\]]*\]")
#: The first word of a line of help, a note such as `[default: 200]` counting as one.
FIRST_WORD = re.compile(r"\[[^\]]*\]|\S+")
#: An option row's choices as help shows them: `--verify <none|ransac|hough>`.
CHOICES = re.compile(r"^  (?:-\w, )?(--[\w-]+) <([\w-]+(?:\|[\w-]+)+)>", re.MULTILINE)
#: The usage line of a command: options, then arguments in capitals (`NAME`, `NAME...`,
#: `[NAME]...`); a group's ends with ` COMMAND [ARGS]...` instead.
USAGE = re.compile(
    r"^Usage: viewfinder(?: [a-z]+)* \[OPTIONS\]"
    r"(?: COMMAND \[ARGS\]\.\.\.|(?P<arguments>(?: (?:[A-Z_]+|\[[A-Z_]+\])(?:\.\.\.)?)*))$"
)


def _commands(command: Any, path: tuple[str, ...]) -> Iterator[tuple[tuple[str, ...], Any]]:
    yield path, command
    for name, sub in getattr(command, "commands", {}).items():
        yield from _commands(sub, (*path, name))


#: Every command and group below the top level, by its words on the command line.
ALL = dict(item for name in COMMANDS for item in _commands(load_command(name), (name,)))
PATHS = sorted(ALL)


def _id(path: tuple[str, ...]) -> str:
    return " ".join(path) or "viewfinder"


def _help(path: tuple[str, ...], capsys: pytest.CaptureFixture[str], columns: int = 80) -> str:
    """`viewfinder PATH --help` as it prints in a terminal of `columns` columns (not
    through `CliRunner`, which fixes the width at 80 where a terminal of 80 columns gets
    click's 78)."""
    with pytest.MonkeyPatch.context() as env:
        env.setenv("COLUMNS", str(columns))
        capsys.readouterr()
        status = app([*path, "--help"], prog_name="viewfinder", standalone_mode=False)
    assert status == 0
    return capsys.readouterr().out


def help_paragraphs(text: str) -> list[list[str]]:
    """The paragraphs of a plain-text help page, each the text of its lines: the
    description's paragraphs (between blank lines, before the first section) and the help
    of each row of a section (`Options:`…), from its first line's text (after the name and
    two spaces or more) through its continuation lines. Usage and section titles, which
    start at column 0, are no paragraph."""
    paragraphs: list[list[str]] = []
    in_sections = False
    for line in text.splitlines():
        indent = len(line) - len(line.lstrip())
        if not line.strip() or indent == 0:
            paragraphs.append([])
            in_sections = in_sections or line.endswith(":")
        elif in_sections and indent == 2:  # a new row: the name, then its help
            first = re.split(r"\s{2,}", line.strip(), maxsplit=1)
            paragraphs.append(first[1:])
        elif paragraphs:
            paragraphs[-1].append(line.strip())
    return [p for p in paragraphs if p]


def orphan_lines(paragraph: list[str]) -> list[str]:
    """The orphan fragments of a wrapped paragraph: lines other than its last after which
    the next line's first word would still have fitted within the paragraph's longest
    line. Wrapping to a width fills each line until the next word does not fit (and the
    width is at least the longest line), so only a line break kept from the help string
    leaves such a line ("…weighting of the␤last␤prepare until…"). A note such as
    `[default: 200]` is one word: it is never split."""
    longest = max(len(line) for line in paragraph)
    return [
        line
        for line, after in zip(paragraph, paragraph[1:], strict=False)
        if len(line) + 1 + len(FIRST_WORD.match(after).group()) <= longest
    ]


def test_the_orphan_check_finds_a_hard_line_break() -> None:
    kept_break = """\
Usage: viewfinder add [OPTIONS] FILES...

  Each is searchable as soon as it is added; scores use the weighting of the
  last
  prepare until `viewfinder prepare` runs again.

Options:
  --id <str>  Id to store the image under (one file only;
              default: its file name).
"""
    paragraphs = help_paragraphs(kept_break)
    assert (
        paragraphs[0][1] == "last"
        and paragraphs[1][0] == "Id to store the image under (one file only;"
    )
    assert [orphan_lines(p) for p in paragraphs] == [["last"], []]


@pytest.mark.parametrize("path", PATHS, ids=_id)
def test_help_shows_the_bracketed_text_of_every_help_string(
    path: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    command = ALL[path]
    texts = [command.help or ""] + [param.help or "" for param in command.params]
    shown = " ".join(_help(path, capsys).split())
    for bracketed in (b for text in texts for b in BRACKETED.findall(text)):
        assert " ".join(bracketed.split()) in shown


def test_the_bracketed_texts_checked_include_the_cluster_extra(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert "pip install 'viewfinder[cluster]'." in " ".join(_help(("build",), capsys).split())


@pytest.mark.parametrize("path", [(), *PATHS], ids=_id)
def test_help_wraps_at_80_columns_without_orphan_lines(
    path: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    text = _help(path, capsys)
    assert max(len(line) for line in text.splitlines()) <= 80
    paragraphs = help_paragraphs(text)
    assert paragraphs
    for paragraph in paragraphs:
        assert not orphan_lines(paragraph), paragraph
    for line in text.splitlines():  # a note such as [default: 200] is never split
        assert line.count("[") == line.count("]"), line


@pytest.mark.parametrize("path", [(), *PATHS], ids=_id)
def test_flags_show_no_type_and_arguments_read_like_their_usage(
    path: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    text = _help(path, capsys, columns=200)
    assert "<bool>" not in text
    usage = USAGE.match(text.splitlines()[0])
    assert usage, text.splitlines()[0]
    if not path:
        return
    arguments = [p for p in ALL[path].params if p.param_type_name == "argument"]
    shown = (usage["arguments"] or "").split()
    assert len(shown) == len(arguments)
    for param, name in zip(arguments, shown, strict=True):
        assert name.endswith("...") == (param.nargs != 1), name
        assert name.startswith("[") == (not param.required), name


def test_delete_takes_ids(capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(("delete",), capsys)
    assert text.startswith("Usage: viewfinder delete [OPTIONS] ID...\n")
    assert "\n  ID...  Ids of the images to remove." in text


@pytest.mark.parametrize("path", PATHS, ids=_id)
def test_only_the_top_level_installs_completion(
    path: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    text = _help(path, capsys)
    assert "--install-completion" not in text and "--show-completion" not in text
    assert "--install-completion" in _help((), capsys)


def _required_arguments(command: Any) -> list[str]:
    """Placeholder values for the required arguments and options of `command`."""
    given: list[str] = []
    for param in command.params:
        if param.required:
            given += ["1"] if param.param_type_name == "argument" else [param.opts[0], "1"]
    return given


CHOICE_OPTIONS = [
    (path, option, choices.split("|"))
    for path in PATHS
    for option, choices in CHOICES.findall(
        CliRunner().invoke(app, [*path, "--help"], terminal_width=200).stdout
    )
]


def test_the_choice_options_found_include_every_mode() -> None:
    found = {(path, option) for path, option, _ in CHOICE_OPTIONS}
    assert {
        (("query",), "--verify"),
        (("build",), "--kmeans"),
        (("serve",), "--log-level"),
        (("bench", "build"), "--vocabulary-size"),
    } <= found


@pytest.mark.parametrize(
    ("path", "option", "choices"),
    CHOICE_OPTIONS,
    ids=[f"{_id(path)} {option}" for path, option, _ in CHOICE_OPTIONS],
)
def test_a_bad_choice_is_refused_in_clicks_words(
    path: tuple[str, ...], option: str, choices: list[str]
) -> None:
    args = [*path, *_required_arguments(ALL[path]), option, "magic"]
    result = CliRunner().invoke(app, args, terminal_width=200)
    assert result.exit_code == 2, result.output
    listed = ", ".join(repr(choice) for choice in choices)
    assert f"Invalid value for '{option}': 'magic' is not one of {listed}." in result.output
    assert "Value error" not in result.output


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--verify", "magic", "'magic' is not one of 'none', 'ransac', 'hough'."),
        ("--top-k", "0", "0 is not in the range x>=1."),
        ("--top-k", "many", "'many' is not a valid integer."),
    ],
)
def test_a_bad_value_is_refused_in_clicks_words(option: str, value: str, message: str) -> None:
    result = CliRunner().invoke(
        app, ["query", "q.jpg", "--index", "i.sqlite", option, value], terminal_width=200
    )
    assert result.exit_code == 2, result.output
    assert f"Error: Invalid value for '{option}': {message}" in result.output
    assert "Value error" not in result.output and "Input should be" not in result.output


@pytest.mark.parametrize("path", [("build",), ("train",)], ids=_id)
def test_code_dims_help_says_dimensions_and_the_bytes_they_take(
    path: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    text = " ".join(_help(path, capsys).split())
    found = re.search(
        r"--code-dims <int range> Dimensions of the descriptor code kept per "
        r"feature .* so (\d+) take (\d+) bytes .*\[default: (\d+);",
        text,
    )
    assert found, text
    dims, num_bytes, default = map(int, found.groups())
    assert dims == default
    # What a build with the default keeps: the width of the code trained with `dims`.
    options = build_options(10, 6, 3000, 1024, 1, 200, 0, default).descriptor_code
    descriptors = np.random.default_rng(0).random((200, 128), np.float32)
    assert train_descriptor_code(descriptors, options).width == num_bytes


def test_bench_ranking_code_dims_says_bytes(capsys: pytest.CaptureFixture[str]) -> None:
    text = " ".join(_help(("bench", "ranking"), capsys).split())
    assert "--code-dims <int range> Bytes of random descriptor code stored per feature" in text
