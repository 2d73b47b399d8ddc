"""The commands on a PostgreSQL index: they work, and no output ever shows the password of
the index's URL (the throwaway server's URLs all carry one)."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import make_url
from synthetic_scenes import write_scenes
from typer.testing import CliRunner

from viewfinder.service.cli import app
from viewfinder.storage.database import masked_url

BUILD_FLAGS = ["--branching", "4", "--depth", "3", "--workers", "1", "--quiet"]


def _run(*args: str):  # noqa: ANN202 — click's Result
    return CliRunner().invoke(app, list(args), catch_exceptions=False)


def _assert_secret_kept(output: str, url: str) -> None:
    password = make_url(url).password
    assert password and password not in output, output
    assert "Traceback" not in output


def test_build_query_and_prepare_on_postgresql_never_print_the_password(
    postgres_url: str, tmp_path: Path, isolated_environment: None
) -> None:
    folder = tmp_path / "images"
    paths = write_scenes(folder, range(6))
    built = _run("build", str(folder), "--index", postgres_url, *BUILD_FLAGS)
    assert built.exit_code == 0, built.output
    assert "indexed 6" in built.output and masked_url(postgres_url) in built.output
    _assert_secret_kept(built.output, postgres_url)
    again = _run("build", str(folder), "--index", postgres_url, *BUILD_FLAGS)
    assert "already indexed 6" in again.output
    _assert_secret_kept(again.output, postgres_url)
    found = _run("query", str(paths[2]), "--index", postgres_url)
    assert found.exit_code == 0, found.output and "scene02.png" in found.output
    _assert_secret_kept(found.output, postgres_url)
    prepared = _run("prepare", "--index", postgres_url)
    assert (
        prepared.exit_code == 0
        and "prepared" in prepared.output
        and masked_url(postgres_url) in prepared.output
    )
    _assert_secret_kept(prepared.output, postgres_url)


@pytest.mark.parametrize("command", [["prepare"], ["serve"], ["query", "{image}"]])
def test_a_server_that_refuses_is_one_line_of_error_without_the_password(
    postgres_url: str, command: list[str], tmp_path: Path, isolated_environment: None
) -> None:
    image = write_scenes(tmp_path, [0])[0]
    command = [part.format(image=image) for part in command]
    parsed = make_url(postgres_url)
    for url in (
        parsed.set(password="wrong-secret"),
        parsed.set(port=1),
    ):  # refused login, no server
        text = url.render_as_string(hide_password=False)
        result = CliRunner().invoke(app, [*command, "--index", text])
        assert result.exit_code == 2, result.output
        assert (
            "error: cannot open the index at" in result.output and masked_url(text) in result.output
        )
        assert url.password not in result.output and "Traceback" not in result.output


def test_an_unusable_url_is_one_line_of_error_without_the_password(
    isolated_environment: None,
) -> None:
    for text in (
        "postgresql+psycopg://user:hunter2@db:notaport/vf",
        "nosuchdb://user:hunter2@db/vf",
    ):
        result = CliRunner().invoke(app, ["prepare", "--index", text])
        assert result.exit_code == 2 and "error:" in result.output, result.output
        assert "hunter2" not in result.output and "Traceback" not in result.output


def test_demo_prints_the_index_url_masked(
    postgres_url: str, tmp_path: Path, isolated_environment: None
) -> None:
    folder = tmp_path / "images"
    write_scenes(folder, range(4))
    result = _run(
        "demo",
        "--images",
        str(folder),
        "--workdir",
        str(tmp_path / "work"),
        "--index",
        postgres_url,
        "--branching",
        "4",
        "--depth",
        "2",
        "--workers",
        "1",
        "--no-serve",
    )
    assert result.exit_code == 0, result.output
    assert f"index: {masked_url(postgres_url)}" in result.output
    _assert_secret_kept(result.output, postgres_url)


def test_a_url_without_password_takes_it_from_libpq_environment(
    postgres_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, isolated_environment: None
) -> None:
    """So that no password need appear on a command line (which `ps` shows to every user)."""
    parsed = make_url(postgres_url)
    monkeypatch.setenv("PGPASSWORD", parsed.password)
    bare = parsed.set(password=None).render_as_string(hide_password=False)
    write_scenes(tmp_path / "images", range(4))
    built = _run("build", str(tmp_path / "images"), "--index", bare, *BUILD_FLAGS)
    assert built.exit_code == 0 and "indexed 4" in built.output, built.output
    _assert_secret_kept(built.output, postgres_url)
