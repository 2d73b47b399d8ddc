"""`viewfinder add`, `delete` and `export`: the images of an index, one at a time."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import typer
from pydantic import TypeAdapter

from viewfinder.service.cli.command import CommandApp
from viewfinder.service.cli.options import IndexOption, reported_errors
from viewfinder.service.cli.query import failure_reason
from viewfinder.service.search.index_location import open_index
from viewfinder.storage.catalogue import (
    ImageRecord,
    MetadataError,
    image_id_problem,
    metadata_from_json,
)

app = CommandApp()

#: Records read per page by `export`.
EXPORT_PAGE = 1000


def _metadata(value: str | None) -> dict[str, Any]:
    """--metadata: a JSON object within the catalogue's limits (`metadata_from_json`)."""
    if value is None or not value.strip():
        return {}
    try:
        return metadata_from_json(value)
    except MetadataError as exc:
        raise typer.BadParameter(str(exc), param_hint="--metadata") from exc


@app.command()
def add(
    files: list[Path] = typer.Argument(..., help="Images to index."),
    index: str = IndexOption,
    image_id: str | None = typer.Option(
        None, "--id", help="Id to store the image under (one file only; default: its file name)."
    ),
    metadata: str | None = typer.Option(
        None, metavar="JSON", help="A JSON object kept with every image added."
    ),
) -> None:
    """Index image files, replacing images of the same ids.

    Each is searchable as soon as it is added; scores use the weighting of the last
    prepare until `viewfinder prepare` runs again. A file that cannot be read or decoded is
    reported and the others are still added; the exit status is then 1."""
    if image_id is not None and len(files) != 1:
        raise typer.BadParameter("--id names one image: give exactly one file", param_hint="--id")
    meta = _metadata(metadata)
    ids = [image_id] if image_id is not None else [f.name for f in files]
    for candidate in ids:
        if problem := image_id_problem(candidate):
            raise typer.BadParameter(
                f"{candidate!r} cannot be an image id: {problem}",
                param_hint="--id" if image_id is not None else "FILES",
            )
    failures = 0
    with reported_errors():
        with open_index(index) as visual_index:
            for path, new_id in zip(files, ids, strict=True):
                try:
                    outcome = visual_index.add(
                        new_id, path.read_bytes(), meta, source_path=str(path)
                    )
                except (OSError, ValueError) as exc:
                    failures += 1
                    typer.echo(f"error: {path}: {failure_reason(exc)}", err=True)
                    continue
                typer.echo(
                    f"{'replaced' if outcome.replaced else 'added'} {outcome.image_id} "
                    f"({outcome.num_features} features)"
                )
    if failures:
        typer.echo(f"{failures} of {len(files)} images could not be added", err=True)
        raise typer.Exit(1)


@app.command()
def delete(
    image_ids: list[str] = typer.Argument(..., metavar="ID", help="Ids of the images to remove."),
    index: str = IndexOption,
) -> None:
    """Remove images from the index: they never appear in a result again.

    Their space is reclaimed by the next `viewfinder prepare`. An id that is not indexed is
    reported; the exit status is then 1."""
    missing = 0
    with reported_errors():
        with open_index(index) as visual_index:
            for image_id in image_ids:
                if visual_index.delete(image_id):
                    typer.echo(f"deleted {image_id}")
                else:
                    missing += 1
                    typer.echo(f"error: {image_id}: no such image in the index", err=True)
    if missing:
        raise typer.Exit(1)


#: How `export` writes a time: as the HTTP API does (pydantic), RFC 3339 in UTC with `Z`.
_TIME = TypeAdapter(datetime)


def export_record(record: ImageRecord) -> dict[str, Any]:
    """One line of `export`: the image's id, size, metadata and when it was added, as
    `GET /v1/images/{image_id}` gives them (`2026-12-21T00:42:05.824189Z`)."""
    added_at = (
        record.added_at if record.added_at.tzinfo else record.added_at.replace(tzinfo=timezone.utc)
    )
    return {
        "image_id": record.image_id,
        "width": record.width,
        "height": record.height,
        "metadata": record.metadata,
        "added_at": _TIME.dump_python(added_at.astimezone(timezone.utc), mode="json"),
    }


@app.command()
def export(
    index: str = IndexOption,
    out: Path = typer.Option(
        ..., "--out", "-o", help="JSON-lines file to write ('-' for standard output)."
    ),
) -> None:
    """Write one JSON line per image of the index: image_id, width, height, metadata, added_at.

    Images come in the order they were added."""
    with reported_errors():
        with open_index(index, require_vocabulary=False) as visual_index:
            to_stdout = str(out) == "-"
            stream = (
                typer.get_text_stream("stdout") if to_stdout else out.open("w", encoding="utf-8")
            )
            try:
                offset = 0
                while True:
                    records, _ = visual_index.page(offset, EXPORT_PAGE)
                    if not records:
                        break
                    for record in records:
                        stream.write(json.dumps(export_record(record), ensure_ascii=False) + "\n")
                    offset += len(records)
            finally:
                if not to_stdout:
                    stream.close()
    if not to_stdout:
        typer.echo(f"exported {offset} images to {out}")
