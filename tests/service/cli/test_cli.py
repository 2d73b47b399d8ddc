"""The command line's shape: a fast top-level help, listings that match the commands,
mode choices shown in `--help`."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from viewfinder.service.cli import COMMANDS, app, load_command

#: Modules that cost most of a second or more to import; `viewfinder --help` needs none.
HEAVY = (
    "cv2",
    "sqlalchemy",
    "sklearn",
    "fastapi",
    "matplotlib",
    "skimage",
    "scipy",
    "pydantic_settings",
)


def test_help_lists_every_command_without_importing_any() -> None:
    probe = (
        "import sys\nfrom viewfinder.service.cli import app\n"
        "try:\n    app(['--help'])\nexcept SystemExit:\n    pass\n"
        f"print('LOADED', sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    for name in COMMANDS:
        assert name in result.stdout
    assert "LOADED []" in result.stdout, result.stdout


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_the_listing_says_what_each_command_says_of_itself(name: str) -> None:
    command = load_command(name)
    assert command.name == name
    assert (command.help or "").strip().splitlines()[0] == COMMANDS[name][1]


def test_mode_choices_are_shown_in_help() -> None:
    result = CliRunner().invoke(app, ["query", "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    for choices in ("none|ransac|hough", "descriptors|words", "l1|l2", "off|rescue|confirm|all"):
        assert choices in result.output


def test_a_bad_mode_is_refused_with_the_choices() -> None:
    result = CliRunner().invoke(app, ["query", "x.jpg", "--index", "i.sqlite", "--verify", "magic"])
    assert result.exit_code == 2
    assert "magic" in result.output and "ransac" in result.output


#: The commands that search, with their required arguments.
_SEARCHING = [
    ["query", "x.jpg", "--index", "i.sqlite"],
    ["eval", "b.json", "--workdir", "w"],
    ["bench", "scale", "b.json", "--workdir", "w", "--report", "r.json", "--distractors", "1"],
]


@pytest.mark.parametrize("command", _SEARCHING)
@pytest.mark.parametrize(
    ("option", "value", "named"),
    [
        *(("--chamfer", v, ("--chamfer", "rescue")) for v in ("magic", "", "RESCUE")),
        *(("--assignment", v, ("--assignment",)) for v in ("0", "17", "two")),
    ],
)
def test_a_bad_search_setting_is_a_usage_error(
    command: list[str], option: str, value: str, named: tuple[str, ...]
) -> None:
    result = CliRunner().invoke(app, [*command, option, value])
    assert result.exit_code == 2, result.output
    assert all(word in result.output for word in named), result.output
    assert "Traceback" not in result.output and isinstance(result.exception, SystemExit)


def test_an_unknown_command_is_refused() -> None:
    result = CliRunner().invoke(app, ["frobnicate"])
    assert result.exit_code == 2 and "frobnicate" in result.output


def test_a_missing_index_is_one_line_of_error(tmp_path) -> None:
    image = tmp_path / "q.jpg"
    image.write_bytes(b"not an image")
    result = CliRunner().invoke(
        app, ["query", str(image), "--index", str(tmp_path / "absent.sqlite")]
    )
    assert result.exit_code == 2
    assert "error: no index at" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "absent.sqlite").exists()


@pytest.mark.parametrize("command", ["prepare", "build"])
def test_writing_to_a_read_only_index_is_one_line_of_error(
    tmp_path, command: str, built_index
) -> None:
    import shutil

    from mounts import read_only_view

    (tmp_path / "src").mkdir()
    shutil.copy(built_index.path, tmp_path / "src" / "index.sqlite")
    (tmp_path / "photos").mkdir()
    with read_only_view(tmp_path / "src", tmp_path / "ro") as folder:
        args = [command, "--index", str(folder / "index.sqlite")] + (
            [str(tmp_path / "photos")] if command == "build" else []
        )
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "cannot be written" in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
