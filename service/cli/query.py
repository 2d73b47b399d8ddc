"""`viewfinder query`: search an index with a photo from the command line."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer

from viewfinder.service.cli.options import IndexOption, reported_errors
from viewfinder.service.search.query import MatchingMode, SearchOptions, SearchResult, VerifyMode
from viewfinder.service.search.region import Roi, RoiError, parse_roi
from viewfinder.service.search.scoring import Norm, RankingMode
from viewfinder.service.search.visual_index import VisualIndex

app = typer.Typer()

_S = SearchOptions()
# Flags shared by `query` and `eval`.
VerifyOption = typer.Option(_S.verify, help="Spatial verification of the shortlist.")
ShortlistOption = typer.Option(_S.shortlist, min=1, help="Bag-of-words candidates verified.")
MinInliersOption = typer.Option(_S.min_inliers, min=4, help="Inliers a verified hit needs.")
MatchingOption = typer.Option(_S.matching, help="Tentative matches: descriptor codes (when the index keeps them) "
                                               "or shared visual words.")
NormOption = typer.Option(_S.scoring.norm, help="Bag-of-words norm.")
RankingOption = typer.Option(_S.scoring.ranking, "--ranking",
                             help="Bag-of-words ranking: Hamming embedding (when the index's postings carry "
                                  "signatures; l2 norm only) or plain tf-idf.")


def search_options(top_k: int, verify: VerifyMode, shortlist: int, min_inliers: int, matching: MatchingMode,
                   norm: Norm, ranking: RankingMode | None = None) -> SearchOptions:
    """Map the search flags onto `SearchOptions` (defaults live there)."""
    return SearchOptions(top_k=top_k, verify=verify, shortlist=shortlist, matching=matching,
                         scoring=replace(_S.scoring.with_ranking(ranking or _S.scoring.ranking), norm=norm),
                         verification=replace(_S.verification, min_inliers=min_inliers))


def _roi(value: Optional[str]) -> Optional[Roi]:
    try:
        return parse_roi(value)
    except RoiError as exc:
        raise typer.BadParameter(str(exc)) from exc


def result_json(result: SearchResult) -> dict:
    return {"results": [
        {"image_id": h.image_id, "score": h.score, "bow_score": h.bow_score, "num_inliers": h.num_inliers,
         "transform": h.query_from_db.tolist() if h.query_from_db is not None else None,
         "polygon": h.polygon.tolist() if h.polygon is not None else None} for h in result.hits],
        "timing_ms": result.timing_ms}


@app.command()
def query(
    image: Path = typer.Argument(..., help="Query photo."),
    index: str = IndexOption,
    top_k: int = typer.Option(_S.top_k, min=1, help="Hits to print."),
    verify: VerifyMode = VerifyOption,
    shortlist: int = ShortlistOption,
    min_inliers: int = MinInliersOption,
    matching: MatchingMode = MatchingOption,
    norm: Norm = NormOption,
    ranking: RankingMode = RankingOption,
    roi: Optional[str] = typer.Option(None, callback=_roi, help="Region x0,y0,x1,y1 (query pixels)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Search the index with IMAGE and print the hits."""
    options = search_options(top_k, verify, shortlist, min_inliers, matching, norm, ranking)
    with reported_errors():
        data = image.read_bytes()
        with VisualIndex.open(index) as visual_index:
            result = visual_index.search(data, options, roi)  # type: ignore[arg-type] — parsed by _roi
    if as_json:
        typer.echo(json.dumps(result_json(result), indent=2))
        return
    typer.echo(f"{result.num_query_features} query features; "
               + ", ".join(f"{k} {v:.1f} ms" for k, v in result.timing_ms.items()))
    for rank, h in enumerate(result.hits, start=1):
        polygon = (" outline " + " ".join(f"({x:.0f},{y:.0f})" for x, y in h.polygon)) if h.polygon is not None else ""
        typer.echo(f"{rank:3d}  {h.score:9.4f}  bow {h.bow_score:.4f}  inliers {h.num_inliers:4d}  {h.image_id}{polygon}")
