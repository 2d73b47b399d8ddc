"""`viewfinder query`: search an index with photos from the command line.

The index is opened once for all the photos of a call (a folder stands for every image
under it, `--list` for the paths a file names), so a batch costs one start-up and one
search per photo. A photo that cannot be read or decoded is reported on stderr and the
others go on; the exit status is then 1.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import typer
from tqdm import tqdm

from viewfinder.indexer.image_files import find_images
from viewfinder.service.api.search_params import MAX_ASSIGNMENT, SearchParams
from viewfinder.service.cli.command import CommandApp
from viewfinder.service.cli.hit_drawing import drawing_path, write_drawing
from viewfinder.service.cli.options import IndexOption, QuietOption, fail, reported_errors
from viewfinder.service.search.edge_verification import ChamferMode
from viewfinder.service.search.index_location import AnyIndex, open_index
from viewfinder.service.search.query import MatchingMode, SearchOptions, SearchResult
from viewfinder.service.search.region import Roi, RoiError, parse_roi
from viewfinder.service.search.scoring import Norm, RankingMode
from viewfinder.service.search.verification import VerifyMode

app = CommandApp()

_S = SearchOptions()
_P = SearchParams()
# Flags shared by `query` and `eval`; their defaults and help are the HTTP API's.
VerifyOption = typer.Option(_P.verify, help=SearchParams.help("verify"))
ShortlistOption = typer.Option(_S.shortlist, min=1, help="Bag-of-words candidates verified.")
MinInliersOption = typer.Option(_P.min_inliers, min=4, help=SearchParams.help("min_inliers"))
MatchingOption = typer.Option(_P.matching, help=SearchParams.help("matching"))
NormOption = typer.Option(_S.scoring.norm, help="Bag-of-words norm.")
RankingOption = typer.Option(_P.ranking, "--ranking", help=SearchParams.help("ranking"))
AssignmentOption = typer.Option(
    _P.assignment, "--assignment", min=1, max=MAX_ASSIGNMENT, help=SearchParams.help("assignment")
)
ExpandOption = typer.Option(_P.expand, "--expand", help=SearchParams.help("expand"))
ChamferOption = typer.Option(_P.chamfer, "--chamfer", help=SearchParams.help("chamfer"))


def _roi(value: str | None) -> Roi | None:
    try:
        return parse_roi(value)
    except RoiError as exc:
        raise typer.BadParameter(str(exc)) from exc


class OutputFormat(str, Enum):
    """How `query` prints its hits."""

    TABLE = "table"  # aligned columns: query, rank, score, inliers, verified, image_id
    JSON = "json"  # one JSON object per query, shaped as the HTTP search response
    TSV = "tsv"  # query<TAB>rank<TAB>image_id<TAB>score<TAB>inliers, one hit a line


def read_list(path: Path) -> list[Path]:
    """The paths `path` names, one a line; blank lines and `#` comments are skipped."""
    paths = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            paths.append(Path(line))
    return paths


@dataclass(frozen=True)
class QueryInput:
    """One photo to search with, or why a named input gave none."""

    name: str  # how the output names it: the path as given, or found under a folder
    path: Path | None = None
    problem: str = ""


def expand_inputs(paths: list[Path]) -> list[QueryInput]:
    """Each path, with a folder replaced by every image under it (`find_images`)."""
    inputs = []
    for path in paths:
        if path.is_dir():
            found = find_images(path)
            inputs += [QueryInput(str(image), image) for _, image in found]
            if not found:
                inputs.append(QueryInput(str(path), problem="no images in this folder"))
        else:
            inputs.append(QueryInput(str(path), path))
    return inputs


def failure_reason(exc: Exception) -> str:
    """One line saying why a photo could not be searched (no exception repr)."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror[0].lower() + exc.strerror[1:]
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def search_response(result: SearchResult, name: str) -> dict[str, Any]:
    """The JSON of the HTTP search response (`viewfinder.service.api.schemas.search_response`)
    for `result`, with the query's `path` and without `thumbnail_url`, which no server
    serves here."""
    from viewfinder.service.api.schemas import (
        search_response as http_response,
    )  # pydantic: only for --json

    response = http_response(result, lambda _: "")
    body = response.model_dump(mode="json", exclude={"results": {"__all__": {"thumbnail_url"}}})
    body["query"] = {"path": name, **body["query"]}
    return body


#: How the table marks a hit that spatial verification confirmed.
VERIFIED_MARK = "✓"
#: The line after a photo's rows when verification confirmed none of its hits.
NO_VERIFIED_MATCH = "no verified match"


def table_header(width: int) -> str:
    """The table's header, its query column `width` wide."""
    return f"{'query':<{width}}  {'rank':>4}  {'score':>10}  {'inliers':>7}  verified  image_id"


def _table_rows(result: SearchResult, name: str, width: int, verifying: bool) -> Iterator[str]:
    """A photo's rows; then, when `verifying` and no hit is verified, a last row saying so
    (the rows above are the bag-of-words ranking alone)."""
    if not result.hits:
        yield f"{name:<{width}}  {'-':>4}  (no hits)"
        return
    for rank, h in enumerate(result.hits, start=1):
        mark = VERIFIED_MARK if h.verified else ""
        yield (
            f"{name:<{width}}  {rank:>4}  {h.score:10.4f}  {h.num_inliers:7d}  {mark:^8}  "
            f"{h.image_id}"
        )
    if verifying and not any(h.verified for h in result.hits):
        yield f"{name:<{width}}  {'-':>4}  {NO_VERIFIED_MATCH}"


def _lines(
    result: SearchResult, name: str, output: OutputFormat, width: int, verifying: bool
) -> Iterator[str]:
    if output is OutputFormat.JSON:
        yield json.dumps(search_response(result, name))
    elif output is OutputFormat.TSV:
        for rank, h in enumerate(result.hits, start=1):
            yield f"{name}\t{rank}\t{h.image_id}\t{h.score:.6g}\t{h.num_inliers}"
    else:
        yield from _table_rows(result, name, width, verifying)


def run_batch(
    visual_index: AnyIndex,
    inputs: list[QueryInput],
    options: SearchOptions,
    roi: Roi | None,
    output: OutputFormat,
    progress: bool,
    echo: Callable[[str], None],
    answered: Callable[[QueryInput, SearchResult], None] | None = None,
) -> int:
    """Search with every input and `echo` its lines as it is answered (then `answered` is
    given its result); failures go to stderr, one line each. Returns the number of inputs
    that failed."""
    width = max([len("query")] + [len(i.name) for i in inputs])
    verifying = options.verify is not VerifyMode.NONE
    if output is OutputFormat.TABLE:
        echo(table_header(width))
    failures = 0
    with tqdm(inputs, desc="queries", unit="img", file=sys.stderr, disable=not progress) as bar:
        write = bar.write if progress else echo
        for item in bar:
            try:
                if item.path is None:
                    raise ValueError(item.problem)
                result = visual_index.search(item.path.read_bytes(), options, roi)
            except (OSError, ValueError) as exc:  # this photo only: the index is fine
                failures += 1
                message = f"error: {item.name}: {failure_reason(exc)}"
                if progress:
                    bar.write(message, file=sys.stderr)
                else:
                    typer.echo(message, err=True)
                continue
            for line in _lines(result, item.name, output, width, verifying):
                write(line)
            if answered is not None:
                answered(item, result)
    return failures


@app.command()
def query(
    images: list[Path] | None = typer.Argument(
        None, help="Query photos, or folders of them (every image under a folder)."
    ),
    index: str = IndexOption,
    list_file: Path | None = typer.Option(
        None,
        "--list",
        metavar="FILE",
        help="Also the photos FILE names, one path a line (blank lines and # comments ignored).",
    ),
    top_k: int = typer.Option(_S.top_k, min=1, help="Hits to print per photo."),
    verify: VerifyMode = VerifyOption,
    shortlist: int = ShortlistOption,
    min_inliers: int = MinInliersOption,
    matching: MatchingMode = MatchingOption,
    norm: Norm = NormOption,
    ranking: RankingMode = RankingOption,
    assignment: int = AssignmentOption,
    expand: bool = ExpandOption,
    chamfer: ChamferMode = ChamferOption,
    roi: str | None = typer.Option(None, callback=_roi, help="Region x0,y0,x1,y1 (query pixels)."),
    as_json: bool = typer.Option(
        False,
        "--json",
        help="One JSON object per photo, shaped as the HTTP search "
        "response, with the photo's path in query.path.",
    ),
    as_tsv: bool = typer.Option(
        False,
        "--tsv",
        help="query, rank, image_id, score, inliers: tab-separated, one hit a line, no header.",
    ),
    quiet: bool = QuietOption,
    draw: Path | None = typer.Option(
        None,
        metavar="OUT.png",
        callback=drawing_path,
        help="Draw the photo and its top verified hit side by side, with the inlier matches "
        "and the hit's outline, into OUT.png (or .jpg); one photo only.",
    ),
) -> None:
    """Search the index with IMAGES and print the hits.

    The index is loaded once for all of them. A photo that cannot be read or decoded is
    reported on stderr and the others are still searched; the exit status is then 1."""
    if as_json and as_tsv:
        raise typer.BadParameter("choose one of --json and --tsv")
    output = OutputFormat.JSON if as_json else OutputFormat.TSV if as_tsv else OutputFormat.TABLE
    params = SearchParams(
        top_k=top_k,
        verify=verify,
        min_inliers=min_inliers,
        matching=matching,
        ranking=ranking,
        assignment=assignment,
        expand=expand,
        chamfer=chamfer,
        return_matches=draw is not None,
    )
    options = params.options(shortlist, norm)
    with reported_errors():
        paths = list(images or []) + (read_list(list_file) if list_file is not None else [])
        if not paths:
            fail("no query photos: name some, or a folder, or --list FILE")
        inputs = expand_inputs(paths)
        if draw is not None and len(inputs) != 1:
            fail(f"--draw draws one photo's top hit, not {len(inputs)} photos")
        answers: list[tuple[Path, SearchResult]] = []  # what --draw draws
        with open_index(index) as visual_index:
            failures = run_batch(
                visual_index,
                inputs,
                options,
                roi,  # type: ignore[arg-type] — parsed by _roi
                output,
                progress=not quiet and sys.stderr.isatty(),
                echo=typer.echo,
                answered=lambda item, result: answers.append((item.path or Path(), result)),
            )
            if draw is not None and answers:
                typer.echo(write_drawing(visual_index, *answers[0], draw), err=True)
    if failures:
        typer.echo(f"{failures} of {len(inputs)} queries failed", err=True)
        raise typer.Exit(1)
