"""A picture of why a hit matched: the query and the database image side by side, the
hit's inlier matches as lines between them and its outline drawn on the query, as hloc and
COLMAP show a verified pair. Pure: arrays in, a BGR image array out; reading the images
and writing the picture are the callers' (`viewfinder query --draw`, the evaluation's HTML
report).

Coordinates are those of `Hit.matches` and `Hit.polygon`: `(x, y)` pixels of each image's
own frame (the query as seen, EXIF orientation applied; the database image at its stored
`width × height`), with pixel centres at integers. Each image may be given at another
resolution than its frame (a thumbnail, a shrunk photo): it is stretched to its frame's
aspect, and the coordinates follow.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Fractional bits of the points given to OpenCV's drawing calls (sub-pixel positions).
_SHIFT = 4


@dataclass(frozen=True)
class MatchDrawingOptions:
    """Options of `draw_matches`; colours are BGR."""

    # Height of the picture, px: the query's frame height, or this when that is taller.
    max_height: int = 1200
    gap: int = 8  # blank columns between the two images, px
    line_width: int = 1  # of a match's line, px
    point_width: int = 4  # diameter of the dot at each end of a match, px
    outline_width: int = 3  # of the hit's outline on the query, px
    outline_colour: tuple[int, int, int] = (0, 180, 240)  # amber
    background: tuple[int, int, int] = (255, 255, 255)
    # Matches are drawn in this many hues, neighbours in the list in different ones.
    num_colours: int = 8
    # At most this many matches are drawn, at an even stride over the list (0: all of them).
    max_lines: int = 0

    def __post_init__(self) -> None:
        if self.max_height < 1 or self.num_colours < 1 or min(self.gap, self.max_lines) < 0:
            raise ValueError("max_height and num_colours must be at least 1, gap and max_lines 0")


@dataclass(frozen=True)
class DrawingLayout:
    """Where each image lands in the picture: `height` px high, the query `query_width` px
    wide at the left, the database image `db_width` px wide from column `db_left`."""

    height: int
    query_width: int
    db_left: int
    db_width: int

    @property
    def width(self) -> int:
        return self.db_left + self.db_width


def drawing_layout(
    query_size: tuple[int, int],
    db_size: tuple[int, int],
    options: MatchDrawingOptions = MatchDrawingOptions(),
) -> DrawingLayout:
    """The layout of `draw_matches` for a query frame and a database frame of these
    `(width, height)` px: both images scaled to one height, `min(query height,
    options.max_height)`, keeping their aspect."""
    height = max(1, min(int(query_size[1]), options.max_height))
    query_width = max(1, round(query_size[0] * height / query_size[1]))
    db_width = max(1, round(db_size[0] * height / db_size[1]))
    return DrawingLayout(height, query_width, query_width + options.gap, db_width)


def _bgr(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """`image` `(h, w)` or `(h, w, 3|4) uint8` as a BGR image of `size` `(width, height)`."""
    image = np.asarray(image, np.uint8)
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    shrinking = size[0] * size[1] < image.shape[0] * image.shape[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def _to_picture(
    points: np.ndarray, frame: tuple[int, int], size: tuple[int, int], left: int
) -> np.ndarray:
    """`(K, 2)` frame pixels → `(K, 2) int32` fixed-point picture pixels (`_SHIFT` bits), for
    an image of frame `(width, height)` drawn at `size` from column `left`."""
    scale = np.array([size[0] / frame[0], size[1] / frame[1]])
    mapped = (np.asarray(points, np.float64).reshape(-1, 2) + 0.5) * scale - 0.5
    mapped[:, 0] += left
    return np.round(mapped * (1 << _SHIFT)).astype(np.int32)


def match_colours(count: int) -> np.ndarray:
    """`(count, 3) uint8` BGR: fully saturated hues spread around the colour wheel."""
    hues = (np.arange(count) * 180 // max(count, 1)).astype(np.uint8)
    hsv = np.stack([hues, np.full(count, 255, np.uint8), np.full(count, 230, np.uint8)], -1)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]


def draw_matches(
    query_image: np.ndarray,
    query_size: tuple[int, int],
    db_image: np.ndarray,
    db_size: tuple[int, int],
    matches: np.ndarray | None = None,
    polygon: np.ndarray | None = None,
    options: MatchDrawingOptions = MatchDrawingOptions(),
) -> np.ndarray:
    """The query (left) and the database image (right) side by side, each match a line
    from its query point to its database point, and `polygon` closed on the query.

    `query_image` and `db_image` are `(h, w)` grey or `(h, w, 3)` BGR `uint8` arrays of any
    resolution, showing the frames of `query_size` and `db_size` `(width, height)` px;
    `matches` `(M, 4)` rows `[query_x, query_y, db_x, db_y]` and `polygon` `(4, 2)` (query
    pixels) are in those frames (`Hit.matches`, `Hit.polygon`); None or empty draws none.
    Returns the `(layout.height, layout.width, 3) uint8` BGR picture of `drawing_layout`.
    """
    layout = drawing_layout(query_size, db_size, options)
    picture = np.full((layout.height, layout.width, 3), options.background, np.uint8)
    query_at = (layout.query_width, layout.height)
    db_at = (layout.db_width, layout.height)
    picture[:, : layout.query_width] = _bgr(query_image, query_at)
    picture[:, layout.db_left :] = _bgr(db_image, db_at)
    if matches is not None and len(matches):
        pairs = np.asarray(matches, np.float64).reshape(-1, 4)
        if 0 < options.max_lines < len(pairs):
            pairs = pairs[np.linspace(0, len(pairs) - 1, options.max_lines).astype(np.int64)]
        _draw_lines(picture, pairs, layout, query_size, db_size, options)
    if polygon is not None and np.all(np.isfinite(polygon)):  # on top of the lines
        corners = _to_picture(polygon, query_size, query_at, 0)
        width = options.outline_width
        left = np.ascontiguousarray(picture[:, : layout.query_width])  # clipped to the query
        cv2.polylines(left, [corners], True, options.outline_colour, width, cv2.LINE_AA, _SHIFT)
        picture[:, : layout.query_width] = left
    return picture


def _draw_lines(
    picture: np.ndarray,
    matches: np.ndarray,
    layout: DrawingLayout,
    query_size: tuple[int, int],
    db_size: tuple[int, int],
    options: MatchDrawingOptions,
) -> None:
    """Draw each match `(M, 4)` into `picture` (in place): a line with a dot at each end,
    in one of `options.num_colours` hues by its position in the list."""
    query_points = _to_picture(matches[:, :2], query_size, (layout.query_width, layout.height), 0)
    db_at = (layout.db_width, layout.height)
    db_points = _to_picture(matches[:, 2:], db_size, db_at, layout.db_left)
    segments = np.stack([query_points, db_points], axis=1)  # (M, 2, 2)
    colours = match_colours(options.num_colours)
    for c in range(min(options.num_colours, len(segments))):
        mine = segments[c :: options.num_colours]
        colour = tuple(int(v) for v in colours[c])
        cv2.polylines(picture, list(mine), False, colour, options.line_width, cv2.LINE_AA, _SHIFT)
        # A closed one-point polyline is a round dot of the line's width.
        ends = list(mine.reshape(-1, 1, 2))
        cv2.polylines(picture, ends, True, colour, options.point_width, cv2.LINE_AA, _SHIFT)
