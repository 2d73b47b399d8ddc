"""A sharded index from the command line: `shards init` writes a layout, and every command
that takes `--index` takes it, answering as one index over the same images would."""

from __future__ import annotations

import json
from pathlib import Path

from demo_index import TEST_VOCABULARY, BuiltIndex
from typer.testing import CliRunner, Result

from viewfinder.service.cli import app
from viewfinder.storage.shard_layout import read_layout, shard_of


def _run(*args: object) -> Result:
    return CliRunner().invoke(app, [str(a) for a in args], terminal_width=200)


def _rows(result: Result) -> list[list[str]]:
    assert result.exit_code == 0, result.output
    return [line.split() for line in result.stdout.strip().splitlines()[1:]]


def test_init_writes_a_readable_layout_and_never_overwrites(tmp_path: Path) -> None:
    layout = tmp_path / "shards.toml"
    result = _run("shards", "init", layout, "--shards", 3, "--base", "parts")
    assert result.exit_code == 0, result.output
    text = layout.read_text()
    assert all(f'location = "parts/shard-{i}.sqlite"' in text for i in range(3))
    read = read_layout(layout)
    assert read.shards[1].location == str(tmp_path.resolve() / "parts" / "shard-1.sqlite")
    again = _run("shards", "init", layout, "--shards", 2, "--base", "parts")
    assert again.exit_code == 2 and "exists already" in again.output
    urls = _run(
        "shards", "init", tmp_path / "pg.toml", "--shards", 2, "--base", "postgresql://h/db"
    )
    assert urls.exit_code == 0, urls.output
    assert [s.location for s in read_layout(tmp_path / "pg.toml").shards] == [
        "postgresql://h/db_shard0",
        "postgresql://h/db_shard1",
    ]


def test_a_bad_layout_is_refused_with_its_reason(tmp_path: Path) -> None:
    layout = tmp_path / "bad.toml"
    layout.write_text("[[shard]]\nname = 'a'\n")
    result = _run("stats", "--index", layout)
    assert result.exit_code == 2 and "shard 0 has no location" in result.output
    missing = _run("stats", "--index", tmp_path / "none.toml")
    assert missing.exit_code == 2 and "viewfinder shards init" in missing.output


def test_every_command_takes_a_layout(built_index: BuiltIndex, tmp_path: Path) -> None:
    layout = tmp_path / "shards.toml"
    assert _run("shards", "init", layout, "--shards", 2, "--base", "parts").exit_code == 0
    images = built_index.collection.images_dir
    vocabulary = ["--branching", TEST_VOCABULARY.branching, "--depth", TEST_VOCABULARY.depth]
    built = _run("build", images, "--index", layout, "--quiet", "--workers", 1, *vocabulary)
    assert built.exit_code == 0, built.output
    assert "shards.toml (2 shards)" in built.output
    single = tmp_path / "one.sqlite"  # the same build, as one index: the same vocabulary
    assert (
        _run("build", images, "--index", single, "-q", "--workers", 1, *vocabulary).exit_code == 0
    )
    ids = sorted(p.name for p in images.iterdir())
    for i, shard in enumerate(read_layout(layout).shards):
        exported = _run("export", "--index", shard.location, "--out", "-")
        held = [json.loads(line)["image_id"] for line in exported.stdout.splitlines()]
        assert held and all(shard_of(image_id, 2) == i for image_id in held)
    exported = _run("export", "--index", layout, "--out", "-")
    assert sorted(json.loads(line)["image_id"] for line in exported.stdout.splitlines()) == ids
    query = built_index.collection.queries[0]
    sharded = _rows(_run("query", query.path, "--index", layout, "--top-k", 5))
    one = _rows(_run("query", query.path, "--index", single, "--top-k", 5))
    assert [r[1:] for r in sharded] == [r[1:] for r in one] and sharded[0][-1] == query.image_id
    removed = _run("delete", ids[0], "--index", layout)
    assert removed.exit_code == 0, removed.output
    added = _run("add", images / ids[0], "--index", layout)
    assert added.exit_code == 0, added.output
    prepared = _run("prepare", "--index", layout)
    assert prepared.exit_code == 0 and f"over {len(ids)} images" in prepared.output
    stats = _run("stats", "--index", layout, "--json")
    figures = json.loads(stats.stdout)
    assert figures["images"] == len(ids) and [s["name"] for s in figures["shards"]] == [
        "shard-0",
        "shard-1",
    ]
