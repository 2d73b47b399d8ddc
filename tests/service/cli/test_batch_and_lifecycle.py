"""Batch queries (folders, lists, table / JSON lines / TSV, a bad file among good ones)
and the index lifecycle from the command line: add, delete, stats, export, build's
failure record and its clean-up after a failed build, the version."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from demo_index import BuiltIndex, copy_index
from typer.testing import CliRunner, Result

from viewfinder.service.cli import app, package_version

TOP_K = 3


def _run(*args: str) -> Result:
    return CliRunner().invoke(app, [str(a) for a in args], terminal_width=200)


def _no_reprs(result: Result) -> None:
    assert "object at 0x" not in result.output and "Traceback" not in result.output, result.output


@pytest.fixture
def writable_index(built_index: BuiltIndex, tmp_path: Path) -> Path:
    return copy_index(built_index.path, tmp_path / "index")


def _queries(built_index: BuiltIndex, n: int = 3) -> list[Path]:
    return [q.path for q in built_index.collection.queries[:n]]


def test_a_folder_is_every_image_under_it_in_a_table(built_index: BuiltIndex) -> None:
    collection = built_index.collection
    result = _run("query", collection.queries_dir, "--index", built_index.path, "--top-k", TOP_K)
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert lines[0].split() == ["query", "rank", "score", "inliers", "verified", "image_id"]
    rows = [line.split() for line in lines[1:]]
    assert {row[0] for row in rows} == {str(q.path) for q in collection.queries}
    best = {row[0]: row[-1] for row in rows if row[1] == "1"}
    assert all(best[str(q.path)] == q.image_id for q in collection.queries)


@pytest.fixture(scope="module")
def unindexed_photo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A photo of the demo collection that the test index does not hold."""
    import cv2

    from viewfinder.service.evaluation.demo_collection import load_photo

    path = tmp_path_factory.mktemp("unindexed") / "clock.jpg"
    cv2.imwrite(str(path), load_photo("clock"))
    return path


def test_the_table_marks_verified_hits_and_says_when_there_is_none(
    built_index: BuiltIndex, unindexed_photo: Path
) -> None:
    match = built_index.collection.queries[0]
    result = _run("query", match.path, unindexed_photo, "--index", built_index.path, "--top-k", 3)
    assert result.exit_code == 0, result.output
    header, *rows = result.stdout.splitlines()
    column = header.index("verified")
    marks = {(row.split()[0], row.split()[1]): row[column : column + 8].strip() for row in rows}
    assert marks[(str(match.path), "1")] == "✓" and rows[0].endswith(f"  {match.image_id}")
    width = header.index("rank") - 2  # of the query column
    assert [row for row in rows if "no verified match" in row] == [
        f"{str(unindexed_photo):<{width}}  {'-':>4}  no verified match"
    ]
    unmatched = [row for row in rows if row.startswith(str(unindexed_photo))]
    assert len(unmatched) == 4 and unmatched[-1].endswith("  no verified match")
    assert all(row[column : column + 8].strip() == "" for row in unmatched[:-1])
    assert not any("no verified match" in row for row in rows if row.startswith(str(match.path)))


def test_json_says_verified_false_on_every_hit_of_a_photo_without_a_match(
    built_index: BuiltIndex, unindexed_photo: Path
) -> None:
    result = _run("query", unindexed_photo, "--index", built_index.path, "--top-k", 3, "--json")
    assert result.exit_code == 0, result.output
    hits = json.loads(result.stdout)["results"]
    assert len(hits) == 3 and [hit["verified"] for hit in hits] == [False] * 3
    assert "no verified match" not in result.stdout


def test_without_verification_the_table_marks_nothing_and_says_nothing(
    built_index: BuiltIndex,
) -> None:
    photo = built_index.collection.queries[0].path
    result = _run("query", photo, "--index", built_index.path, "--top-k", 2, "--verify", "none")
    assert result.exit_code == 0, result.output
    assert "✓" not in result.stdout and "no verified match" not in result.stdout


def test_a_list_file_gives_json_lines_with_the_query_and_the_metadata(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    queries = _queries(built_index)
    listing = tmp_path / "queries.txt"
    listing.write_text("# queries\n\n" + "\n".join(str(q) for q in queries) + "\n   \n")
    result = _run(
        "query", "--list", listing, "--index", built_index.path, "--top-k", TOP_K, "--json"
    )
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["query"]["path"] for r in records] == [str(q) for q in queries]
    for record, truth in zip(records, built_index.collection.queries, strict=False):
        assert set(record) == {"results", "timing_ms", "query", "partial", "missing_shards"}
        assert record["query"]["num_features"] > 0 and record["query"]["width"] > 0
        assert 0 < len(record["results"]) <= TOP_K
        hit = record["results"][0]
        assert hit["image_id"] == truth.image_id
        assert {
            "image_id",
            "score",
            "bow_score",
            "num_inliers",
            "transform",
            "polygon",
            "metadata",
            "width",
            "height",
        } <= set(hit)
        assert isinstance(hit["metadata"], dict) and len(hit["transform"]) == 3
        assert record["timing_ms"] and all(v >= 0 for v in record["timing_ms"].values())


def test_expand_finds_the_same_first_hit_and_times_the_expansion(built_index: BuiltIndex) -> None:
    queries = _queries(built_index, 2)
    plain = _run("query", *queries, "--index", built_index.path, "--top-k", TOP_K, "--json")
    expanded = _run(
        "query", *queries, "--index", built_index.path, "--top-k", TOP_K, "--json", "--expand"
    )
    assert plain.exit_code == 0 and expanded.exit_code == 0, expanded.output
    for before, after in zip(
        map(json.loads, plain.stdout.splitlines()),
        map(json.loads, expanded.stdout.splitlines()),
        strict=False,
    ):
        assert after["results"][0]["image_id"] == before["results"][0]["image_id"]
        assert "expand" in after["timing_ms"] and "expand" not in before["timing_ms"]


def test_tsv_has_five_columns_and_no_header(built_index: BuiltIndex) -> None:
    queries = _queries(built_index, 2)
    result = _run("query", *queries, "--index", built_index.path, "--top-k", TOP_K, "--tsv")
    assert result.exit_code == 0, result.output
    rows = [line.split("\t") for line in result.stdout.splitlines()]
    assert rows and all(len(row) == 5 for row in rows)
    assert [row[0] for row in rows if row[1] == "1"] == [str(q) for q in queries]
    for row in rows:
        float(row[3]), int(row[4])
    assert rows[0][2] == built_index.collection.queries[0].image_id


def test_a_bad_file_among_good_ones_is_one_line_on_stderr_and_exit_1(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    good = _queries(built_index, 2)
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"this is not a JPEG")
    missing = tmp_path / "absent.jpg"
    result = _run("query", good[0], bad, missing, good[1], "--index", built_index.path, "--tsv")
    assert result.exit_code == 1, result.output
    assert {line.split("\t")[0] for line in result.stdout.splitlines()} == {str(g) for g in good}
    errors = result.stderr.strip().splitlines()
    assert errors == [
        f"error: {bad}: cannot decode image: not a known image format",
        f"error: {missing}: no such file or directory",
        "2 of 4 queries failed",
    ]
    _no_reprs(result)


def test_no_photos_is_a_usage_error(built_index: BuiltIndex) -> None:
    result = _run("query", "--index", built_index.path)
    assert result.exit_code == 2 and "no query photos" in result.stderr


def test_add_stats_export_delete_round_trip(
    built_index: BuiltIndex, writable_index: Path, tmp_path: Path
) -> None:
    photo = built_index.collection.queries[0].path
    before = json.loads(_run("stats", "--index", writable_index, "--json").stdout)

    added = _run(
        "add", photo, "--index", writable_index, "--id", "extra/one", "--metadata", '{"shelf": 7}'
    )
    assert added.exit_code == 0, added.output
    assert added.stdout.startswith("added extra/one (")
    fresh = tmp_path / "fresh.jpg"
    shutil.copyfile(photo, fresh)
    second = _run("add", fresh, "--index", writable_index)
    assert second.exit_code == 0 and second.stdout.startswith("added fresh.jpg ("), second.output
    replaced = _run("add", fresh, "--index", writable_index)
    assert replaced.stdout.startswith("replaced fresh.jpg ("), replaced.output

    after = json.loads(_run("stats", "--index", writable_index, "--json").stdout)
    assert after["images"] == before["images"] + 2 and after["added_since_prepare"] == 3
    readable = _run("stats", "--index", writable_index)
    assert readable.exit_code == 0 and "{" not in readable.stdout
    assert readable.stdout.splitlines()[0].split() == ["images:", str(after["images"])]

    hits = json.loads(_run("query", photo, "--index", writable_index, "--json").stdout)["results"]
    assert {"extra/one", "fresh.jpg"} <= {h["image_id"] for h in hits}
    assert next(h for h in hits if h["image_id"] == "extra/one")["metadata"] == {"shelf": 7}

    out = tmp_path / "images.jsonl"
    exported = _run("export", "--index", writable_index, "--out", out)
    assert exported.exit_code == 0, exported.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == after["images"]
    assert all(
        set(line) == {"image_id", "width", "height", "metadata", "added_at"} for line in lines
    )
    assert lines[-2]["image_id"] == "extra/one" and lines[-2]["metadata"] == {"shelf": 7}
    assert lines[-1]["image_id"] == "fresh.jpg" and lines[-1]["metadata"] == {}
    assert lines[-2]["added_at"].endswith("Z")

    deleted = _run("delete", "extra/one", "nothing-here", "--index", writable_index)
    assert deleted.exit_code == 1
    assert deleted.stdout.strip() == "deleted extra/one"
    assert deleted.stderr.strip() == "error: nothing-here: no such image in the index"
    assert (
        json.loads(_run("stats", "--index", writable_index, "--json").stdout)["images"]
        == before["images"] + 1
    )


def test_add_refuses_an_id_for_several_files_and_reports_a_bad_file(
    built_index: BuiltIndex, writable_index: Path, tmp_path: Path
) -> None:
    photos = _queries(built_index, 2)
    refused = _run("add", *photos, "--index", writable_index, "--id", "x")
    assert refused.exit_code == 2 and "exactly one file" in refused.output
    not_an_object = _run("add", photos[0], "--index", writable_index, "--metadata", "[1, 2]")
    assert not_an_object.exit_code == 2 and "--metadata" in not_an_object.output
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG garbage")
    result = _run("add", bad, photos[0], "--index", writable_index)
    assert result.exit_code == 1
    assert result.stdout.startswith(f"replaced {photos[0].name} (")  # the query shows that image
    assert result.stderr.splitlines()[0].startswith(f"error: {bad}: cannot decode image")
    _no_reprs(result)


def test_version_comes_from_the_package_metadata() -> None:
    result = _run("--version")
    assert result.exit_code == 0 and result.stdout.strip() == f"viewfinder {package_version()}"
    assert package_version()[0].isdigit()


def test_completion_can_be_installed() -> None:
    assert "--install-completion" in _run("--help").stdout


@pytest.mark.parametrize("folder", ["missing", "empty"])
def test_a_failed_build_leaves_no_index_file(tmp_path: Path, folder: str) -> None:
    images = tmp_path / folder
    if folder == "empty":
        images.mkdir()
    index = tmp_path / "new.sqlite"
    result = _run("build", images, "--index", index, "-q", "--workers", "1")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
    assert not any(tmp_path.glob("new.sqlite*"))


def test_a_build_of_undecodable_files_only_leaves_no_index_file(tmp_path: Path) -> None:
    images = tmp_path / "photos"
    images.mkdir()
    (images / "a.jpg").write_bytes(b"not a photo")
    result = _run("build", images, "--index", tmp_path / "new.sqlite", "-q", "--workers", "1")
    assert result.exit_code == 2, result.output
    _no_reprs(result)
    assert not any(tmp_path.glob("new.sqlite*"))


def test_a_rerun_does_not_retry_earlier_failures_unless_asked(
    built_index: BuiltIndex, writable_index: Path, tmp_path: Path
) -> None:
    images = tmp_path / "photos"
    shutil.copytree(built_index.collection.images_dir, images)
    (images / "broken.jpg").write_bytes(b"not a photo")
    args = ("build", images, "--index", writable_index, "-q", "--workers", "1")

    first = _run(*args)
    assert first.exit_code == 0, first.output
    assert "failed 1 " in first.stdout and "failed: broken.jpg: cannot decode image" in first.stdout
    assert "{" not in first.stdout and "'url'" not in first.stdout
    _no_reprs(first)

    again = _run(*args)
    assert again.exit_code == 0, again.output
    assert "indexed 0," in again.stdout and "failed 0 " in again.stdout
    assert "not retried: 1 image that failed in an earlier build" in again.stdout
    assert "viewfinder stats --failed" in again.stdout and "--retry-failed" in again.stdout

    listed = _run("stats", "--failed", "--index", writable_index)
    assert listed.stdout.strip() == "broken.jpg: cannot decode image: not a known image format"
    assert (
        json.loads(_run("stats", "--json", "--index", writable_index).stdout)["build_failures"] == 1
    )

    (images / "broken.jpg").write_bytes(built_index.collection.queries[0].path.read_bytes())
    retried = _run(*args, "--retry-failed")
    assert retried.exit_code == 0, retried.output
    assert "indexed 1," in retried.stdout and "not retried" not in retried.stdout
    assert _run("stats", "--failed", "--index", writable_index).stdout == ""


def test_prepare_prints_a_readable_summary(writable_index: Path) -> None:
    result = _run("prepare", "--index", writable_index)
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("prepared: weighting frozen over ")
    assert "index: " in result.stdout and "{" not in result.stdout and "MB" in result.stdout


def test_prepare_measures_hubness_unless_the_sample_is_zero(writable_index: Path) -> None:
    from viewfinder.storage.index_store import IndexStore

    def factors():
        store = IndexStore(writable_index, create=False)
        try:
            return store.stored_weighting().hub_factors
        finally:
            store.close()

    assert _run("prepare", "--index", writable_index, "--hub-sample", "0", "-q").exit_code == 0
    assert factors() is None
    # 600 queries are more than a tenth of the small test collection: not surveyed.
    assert _run("prepare", "--index", writable_index, "-q").exit_code == 0
    assert factors() is None
    # One query is a small enough sample: surveyed, though one score per image cannot reach
    # the 5th best, so nothing is damped.
    assert _run("prepare", "--index", writable_index, "--hub-sample", "1", "-q").exit_code == 0
    measured = factors()
    assert measured is not None and (measured == 1).all()
    refused = _run("prepare", "--index", writable_index, "--hub-sample", "-1")
    assert refused.exit_code == 2 and "--hub-sample" in refused.output


def test_the_new_commands_show_their_choices_and_options() -> None:
    # Wide enough that no choice list is wrapped across lines.
    query_help = CliRunner().invoke(app, ["query", "--help"], terminal_width=200).stdout
    for option in ("--list", "--json", "--tsv", "none|ransac|hough"):
        assert option in query_help
    build_help = _run("build", "--help").stdout
    for option in ("--retry-failed", "auto|max", "sklearn|faiss"):
        assert option in build_help
