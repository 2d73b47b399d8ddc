"""A self-contained HTML page of an evaluation: `viewfinder eval --html REPORT.html`.

One file, no external resource (inline CSS, every image a `data:` URI), so it can be
mailed or attached to a CI run: the summary table and the timings, the precision-recall
plot, and for each benchmark its worst queries (lowest verified average precision) with
their top hits — the index's thumbnails framed green when relevant, red when wrong, grey
for junk — and the verified outline of each hit (its `polygon`, in query pixels) drawn on
the query image in the same colour; below them, the query and its best verified hit side
by side with their inlier matches and that outline (`match_drawing`, the picture of
`viewfinder query --draw`), the hit drawn from its thumbnail.
"""

from __future__ import annotations

import base64
import html
import io
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageOps

from viewfinder.service.evaluation.benchmark import Benchmark
from viewfinder.service.evaluation.evaluate import (
    MODES,
    HitMatches,
    QueryOutcome,
    query_average_precisions,
)
from viewfinder.service.evaluation.pr_plot import PrCurve, plot_curves
from viewfinder.service.evaluation.report_table import format_number, table_columns
from viewfinder.service.search.match_drawing import MatchDrawingOptions, draw_matches

NUM_WORST = 5  # worst queries shown per benchmark
NUM_HITS = 5  # hits shown per query
QUERY_SIDE = 360  # longer side of a query image on the page, px
QUERY_JPEG_QUALITY = 80
#: The picture of a query and its best hit: its height (px), the matches it draws at most
#: (more lines at this size hide the images), its JPEG quality.
PAIR_HEIGHT = 200
PAIR_LINES = 100
PAIR_JPEG_QUALITY = 75
#: Outline and frame colours of a hit: relevant, wrong, junk.
COLOURS = {"relevant": "#1a9850", "wrong": "#d73027", "junk": "#888888"}
ROI_COLOUR = "#f0b400"

_CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 24px; color: #222; max-width: 1150px; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 32px; }
h3 { font-size: 15px; margin: 4px 0; }
table.figures { border-collapse: collapse; margin: 8px 0 16px; }
table.figures th, table.figures td { padding: 3px 10px; border-bottom: 1px solid #ddd;
                                     text-align: right; }
table.figures th:first-child, table.figures td:first-child,
table.figures th:nth-child(2), table.figures td:nth-child(2) { text-align: left; }
.settings { color: #555; }
.plot { max-width: 840px; width: 100%; }
.query { display: flex; flex-wrap: wrap; gap: 16px; align-items: flex-start; margin: 14px 0;
         padding: 10px; border: 1px solid #e4e4e4; border-radius: 6px; }
.query figure { margin: 0; }
.query figcaption { font-size: 12px; color: #555; max-width: 360px; word-break: break-all; }
.hits { display: flex; flex-wrap: wrap; gap: 8px; flex: 1; }
.hit { width: 132px; font-size: 12px; text-align: center; }
.hit .id, .query .id { word-break: break-all; color: #555; }
.hit img { max-width: 124px; max-height: 124px; border: 4px solid; display: block;
           margin: 0 auto 2px; }
.relevant img { border-color: #1a9850; } .wrong img { border-color: #d73027; }
.junk img { border-color: #888; }
.nothumb { width: 124px; height: 80px; border: 4px solid; display: flex; align-items: center;
           justify-content: center; color: #888; margin: 0 auto 2px; }
.relevant .nothumb { border-color: #1a9850; } .wrong .nothumb { border-color: #d73027; }
.pair { flex-basis: 100%; margin: 0; }
.pair img { max-width: 100%; }
.legend span { display: inline-block; padding: 0 6px; margin-right: 8px; color: #fff;
                border-radius: 3px; }
"""


@dataclass(frozen=True)
class ShownHit:
    """One hit of a worst query as the page shows it."""

    rank: int  # 1-based, in the ranking the query is scored on
    image_id: str  # qualified image name
    score: float
    verdict: str  # "relevant", "wrong" or "junk"
    polygon: np.ndarray | None  # (4, 2) float64 outline in query pixels, when verified
    matches: HitMatches | None = None  # its inlier matches, when verified and kept


@dataclass(frozen=True)
class WorstQuery:
    """A query among a benchmark's lowest verified average precisions."""

    name: str
    image_path: Path
    average_precision: float
    roi: tuple[float, float, float, float] | None
    query_size: tuple[int, int]  # (width, height) of the pixels of the polygons
    hits: list[ShownHit]
    num_relevant: int


def worst_queries(
    benchmark: Benchmark,
    outcomes: list[QueryOutcome],
    count: int = NUM_WORST,
    num_hits: int = NUM_HITS,
) -> list[WorstQuery]:
    """The `count` queries of lowest verified average precision (ties broken by the lower
    bag-of-words average precision, then query order), each with its first `num_hits`
    verified hits; the query image itself is left out of its own hits when the benchmark
    indexes its queries, as it is when scored."""
    aps = query_average_precisions(benchmark, outcomes, "verified")
    bow_aps = query_average_precisions(benchmark, outcomes, "bow")
    order = sorted(range(len(aps)), key=lambda i: (aps[i], bow_aps[i], i))[:count]
    out = []
    for i in order:
        query, outcome = benchmark.queries[i], outcomes[i]
        relevant = {benchmark.qualify(r) for r in query.relevant}
        junk = {benchmark.qualify(j) for j in query.junk}
        own = benchmark.qualify(query.image) if benchmark.queries_in_database else None
        hits = []
        for image_id, score in zip(outcome.verified, outcome.scores, strict=True):
            if image_id == own:
                continue
            verdict = (
                "relevant" if image_id in relevant else "junk" if image_id in junk else "wrong"
            )
            polygon, matches = outcome.polygons.get(image_id), outcome.matches.get(image_id)
            hits.append(ShownHit(len(hits) + 1, image_id, score, verdict, polygon, matches))
            if len(hits) == num_hits:
                break
        out.append(
            WorstQuery(
                outcome.name,
                benchmark.image_path(query.image),
                aps[i],
                query.roi,
                outcome.query_size,
                hits,
                len(relevant),
            )
        )
    return out


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def query_picture(query: WorstQuery, side: int = QUERY_SIDE) -> bytes:
    """JPEG of the query image at most `side` px, with its region (amber) and the outline of
    each verified hit drawn in the hit's colour and numbered by its rank, the best hit last
    (on top)."""
    with Image.open(query.image_path) as opened:
        image = ImageOps.exif_transpose(opened).convert("RGB")
    width, height = image.size
    scale = min(1.0, side / max(width, height))
    image = image.resize(
        (max(1, round(width * scale)), max(1, round(height * scale))), Image.Resampling.LANCZOS
    )
    # Polygons are in the query's pixels as searched (EXIF applied): map them onto this image.
    qw, qh = query.query_size
    sx = image.width / qw if qw else scale
    sy = image.height / qh if qh else scale
    draw = ImageDraw.Draw(image)
    if query.roi is not None:
        x0, y0, x1, y1 = query.roi
        draw.rectangle([x0 * sx, y0 * sy, x1 * sx, y1 * sy], outline=ROI_COLOUR, width=2)
    for hit in reversed(query.hits):
        if hit.polygon is None:
            continue
        points = [(float(x) * sx, float(y) * sy) for x, y in np.asarray(hit.polygon, np.float64)]
        draw.line([*points, points[0]], fill=COLOURS[hit.verdict], width=3, joint="curve")
        # The rank at the outline's centre, kept inside the picture.
        cx = min(max(sum(x for x, _ in points) / 4, 8.0), image.width - 16.0)
        cy = min(max(sum(y for _, y in points) / 4, 8.0), image.height - 16.0)
        draw.rectangle([cx - 2, cy - 2, cx + 12, cy + 14], fill=COLOURS[hit.verdict])
        draw.text((cx + 1, cy), str(hit.rank), fill="white")
    out = io.BytesIO()
    image.save(out, "JPEG", quality=QUERY_JPEG_QUALITY, optimize=True)
    return out.getvalue()


def _bgr(hex_colour: str) -> tuple[int, int, int]:
    red, green, blue = (int(hex_colour[i : i + 2], 16) for i in (1, 3, 5))
    return blue, green, red


def pair_picture(
    query: WorstQuery, hit: ShownHit, thumbnail: bytes | None, height: int = PAIR_HEIGHT
) -> bytes:
    """JPEG of the query and `hit` side by side, `height` px high, with the hit's inlier
    matches (`PAIR_LINES` of them at most) and its outline in its verdict's colour
    (`match_drawing.draw_matches`); the hit drawn from its `thumbnail` (JPEG bytes; grey
    without one) stretched to its image's size. `hit.matches` must be given."""
    assert hit.matches is not None
    with Image.open(query.image_path) as opened:
        opened.draft("RGB", (4 * height, 4 * height))  # a large JPEG decodes shrunk
        image = ImageOps.exif_transpose(opened).convert("RGB")
    image.thumbnail((8 * height, 2 * height))
    query_bgr = cv2.cvtColor(np.asarray(image), cv2.COLOR_RGB2BGR)
    db_bgr = np.full((1, 1, 3), 200, np.uint8)
    if thumbnail:
        decoded = cv2.imdecode(np.frombuffer(thumbnail, np.uint8), cv2.IMREAD_COLOR)
        db_bgr = decoded if decoded is not None else db_bgr
    size = query.query_size if all(query.query_size) else image.size
    colour = _bgr(COLOURS[hit.verdict])
    options = MatchDrawingOptions(max_height=height, outline_colour=colour, max_lines=PAIR_LINES)
    drawing = draw_matches(
        query_bgr, size, db_bgr, hit.matches.size, hit.matches.matches, hit.polygon, options
    )
    ok, encoded = cv2.imencode(".jpg", drawing, [cv2.IMWRITE_JPEG_QUALITY, PAIR_JPEG_QUALITY])
    assert ok
    return encoded.tobytes()


def plot_png(curves: Sequence[PrCurve]) -> bytes:
    """The precision-recall plot of `curves` as PNG bytes."""
    with tempfile.TemporaryDirectory(prefix="viewfinder-plot-") as folder:
        return plot_curves(curves, Path(folder) / "pr.png").read_bytes()


def _figures_table(benchmarks: Mapping[str, Any]) -> str:
    columns = table_columns(benchmarks)
    head = "".join(f"<th>{html.escape(c.title)}</th>" for c in columns)
    rows = []
    for name, entry in benchmarks.items():
        for mode in MODES:
            metrics = entry.get(mode)
            if metrics is None:
                continue
            cells = "".join(
                f"<td>{format_number(metrics.get(c.key), c.digits)}</td>" for c in columns
            )
            rows.append(
                f"<tr><td>{html.escape(name) if mode == MODES[0] else ''}</td><td>{mode}</td>"
                f"<td>{metrics.get('num_queries', '')}</td>{cells}</tr>"
            )
    return (
        f'<table class="figures"><tr><th>benchmark</th><th>mode</th><th>queries</th>{head}</tr>'
        + "".join(rows)
        + "</table>"
    )


def _timings_table(timing_ms: Mapping[str, Mapping[str, float]]) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(stage)}</td><td></td><td>{format_number(v.get('p50'), 1)}</td>"
        f"<td>{format_number(v.get('p95'), 1)}</td></tr>"
        for stage, v in timing_ms.items()
    )
    return (
        '<table class="figures"><tr><th>stage</th><th></th><th>p50 ms</th><th>p95 ms</th></tr>'
        f"{rows}</table>"
    )


def _settings_line(report: Mapping[str, Any]) -> str:
    s, index = report.get("settings", {}), report.get("index", {})
    parts = [f"{index['images']} images indexed ({index.get('backend')})"] if index else []
    parts += [f"{k.replace('_', ' ')} {v}" for k, v in s.items()]
    return html.escape(", ".join(parts))


def _shown_name(image_id: str, folder: str) -> str:
    """An image's name without its benchmark's folder (the section names the benchmark)."""
    return image_id[len(folder) + 1 :] if image_id.startswith(folder + "/") else image_id


def _hit_html(hit: ShownHit, thumbnail: Callable[[str], bytes | None], folder: str) -> str:
    jpeg = thumbnail(hit.image_id)
    picture = (
        f'<img alt="" src="{_data_uri(jpeg, "image/jpeg")}">'
        if jpeg
        else '<div class="nothumb">no thumbnail</div>'
    )
    # A verified hit's score is its inliers plus its bag-of-words score; an unverified one's is
    # below 1.
    how = (
        f"verified · {hit.score:.1f}"
        if hit.polygon is not None
        else f"not verified · {hit.score:.3f}"
    )
    return (
        f'<div class="hit {hit.verdict}">{picture}<b>#{hit.rank} {hit.verdict}</b><br>{how}<br>'
        f'<span class="id">{html.escape(_shown_name(hit.image_id, folder))}</span></div>'
    )


def _pair_html(query: WorstQuery, thumbnail: Callable[[str], bytes | None], folder: str) -> str:
    """The picture of the query and its best verified hit with their matches, or a line
    saying there is none."""
    best = next((h for h in query.hits if h.matches is not None), None)
    if best is None:
        return '<p class="pair">no verified hit: no matches to draw</p>'
    assert best.matches is not None
    jpeg = pair_picture(query, best, thumbnail(best.image_id))
    kept = len(best.matches.matches)
    return (
        f'<figure class="pair"><img alt="matches" src="{_data_uri(jpeg, "image/jpeg")}">'
        f"<figcaption>#{best.rank} {best.verdict}, "
        f"{html.escape(_shown_name(best.image_id, folder))}: {min(kept, PAIR_LINES)} of its "
        f"{kept} inlier matches drawn, its outline on the query</figcaption></figure>"
    )


def _query_html(query: WorstQuery, thumbnail: Callable[[str], bytes | None], folder: str) -> str:
    hits = "".join(_hit_html(h, thumbnail, folder) for h in query.hits) or "<p>no hit</p>"
    found = sum(h.verdict == "relevant" for h in query.hits)
    return (
        '<div class="query"><figure>'
        f'<img alt="" src="{_data_uri(query_picture(query), "image/jpeg")}">'
        f"<figcaption><b>AP {query.average_precision:.3f}</b> · {found} of "
        f"{query.num_relevant} relevant in the top {len(query.hits)}<br>"
        f'<span class="id">{html.escape(_shown_name(query.name, folder))}</span>'
        "</figcaption></figure>"
        f'<div class="hits">{hits}</div>{_pair_html(query, thumbnail, folder)}</div>'
    )


def render_html(
    report: Mapping[str, Any],
    benchmarks: Sequence[Benchmark],
    outcomes: Mapping[str, list[QueryOutcome]],
    curves: Sequence[PrCurve],
    thumbnail: Callable[[str], bytes | None],
    num_worst: int = NUM_WORST,
) -> str:
    """The page of an evaluation: `report` as `evaluate` returns it, the benchmarks and their
    outcomes, their curves, and `thumbnail(image_id)` (JPEG bytes or None, as
    `IndexStore.thumbnail`)."""
    legend = "".join(f'<span style="background:{c}">{k}</span>' for k, c in COLOURS.items())
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>Viewfinder evaluation</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>Viewfinder evaluation</h1>",
        f'<p class="settings">{_settings_line(report)}</p>',
        _figures_table(report["benchmarks"]),
        "<h2>Time per query</h2>",
        _timings_table(report.get("timing_ms", {})),
        "<h2>Precision-recall</h2>",
        '<img class="plot" alt="precision-recall curves" '
        f'src="{_data_uri(plot_png(curves), "image/png")}">',
    ]
    for b in benchmarks:
        worst = worst_queries(b, list(outcomes[b.name]), num_worst)
        parts.append(f"<h2>{html.escape(b.name)}: the {len(worst)} worst queries</h2>")
        parts.append(
            f'<p class="legend">Lowest verified average precision first; top {NUM_HITS} hits, '
            f"the query itself left out. Frames and outlines: {legend} "
            f'<span style="background:{ROI_COLOUR}">'
            "query region</span></p>"
        )
        parts.extend(_query_html(q, thumbnail, b.folder_name) for q in worst)
    parts.append("</body></html>")
    return "\n".join(parts)


def write_html_report(
    path: Path,
    report: Mapping[str, Any],
    benchmarks: Sequence[Benchmark],
    outcomes: Mapping[str, list[QueryOutcome]],
    curves: Sequence[PrCurve],
    thumbnail: Callable[[str], bytes | None],
    num_worst: int = NUM_WORST,
) -> Path:
    """Write `render_html` to `path` (UTF-8); returns `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        render_html(report, benchmarks, outcomes, curves, thumbnail, num_worst), encoding="utf-8"
    )
    return path
