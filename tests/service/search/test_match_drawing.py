"""The picture of a hit (`match_drawing.draw_matches`): its layout, each image in place at
its frame's aspect whatever its resolution, the lines from query points to database points,
and the outline clipped to the query."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.service.search.match_drawing import (
    MatchDrawingOptions,
    draw_matches,
    drawing_layout,
    match_colours,
)

QUERY_SIZE = (400, 300)  # (width, height) px
DB_SIZE = (200, 100)
OPTIONS = MatchDrawingOptions()


def _flat(size: tuple[int, int], value: int) -> np.ndarray:
    return np.full((size[1], size[0], 3), value, np.uint8)


def test_the_layout_puts_both_images_at_the_querys_height() -> None:
    layout = drawing_layout(QUERY_SIZE, DB_SIZE)
    assert (layout.height, layout.query_width, layout.db_width) == (300, 400, 600)
    assert layout.db_left == 400 + OPTIONS.gap and layout.width == 1008
    tall = drawing_layout((3000, 4000), (800, 600), MatchDrawingOptions(max_height=1000))
    assert (tall.height, tall.query_width, tall.db_width) == (1000, 750, 1333)


def test_the_images_fill_their_places_at_any_resolution() -> None:
    grey_query = np.full((150, 200), 40, np.uint8)  # half the frame's resolution, grey
    thumbnail = _flat((20, 10), 90)  # a tenth of the frame's
    picture = draw_matches(grey_query, QUERY_SIZE, thumbnail, DB_SIZE)
    assert picture.shape == (300, 1008, 3) and picture.dtype == np.uint8
    assert np.all(picture[:, :400] == 40) and np.all(picture[:, 408:] == 90)
    assert np.all(picture[:, 400:408] == 255)  # the gap: background


def test_each_match_is_a_line_from_its_query_point_to_its_database_point() -> None:
    matches = np.array([[100.0, 150.0, 50.0, 50.0], [300.0, 60.0, 150.0, 20.0]])
    picture = draw_matches(_flat(QUERY_SIZE, 0), QUERY_SIZE, _flat(DB_SIZE, 0), DB_SIZE, matches)
    colours = match_colours(OPTIONS.num_colours)
    # Database points scale by 3 (100 px frame → 300 px): (50, 50) lands at (408 + 151, 151).
    for (qx, qy, dx, dy), colour in zip(matches, colours, strict=False):
        ends = [(qx, qy), (408 + (dx + 0.5) * 3 - 0.5, (dy + 0.5) * 3 - 0.5)]
        for x, y in ends:  # a dot at each end
            assert np.abs(picture[round(y), round(x)].astype(int) - colour).max() < 30
        # Between them, the line (anti-aliased: at least half its colour where it passes).
        x, y = np.round(np.mean(ends, axis=0)).astype(int)
        line = picture[y - 2 : y + 3, x].astype(int).max(axis=0)
        assert np.all(line >= 0.5 * colour) and np.all(line <= colour.astype(int) + 30)
    assert np.count_nonzero(picture.any(axis=2)) < 0.02 * picture[..., 0].size  # only lines


def test_the_outline_is_drawn_on_the_query_only() -> None:
    polygon = np.array([[50.0, 40.0], [600.0, 40.0], [600.0, 250.0], [50.0, 250.0]])
    picture = draw_matches(
        _flat(QUERY_SIZE, 0), QUERY_SIZE, _flat(DB_SIZE, 0), DB_SIZE, polygon=polygon
    )
    amber = np.all(picture == OPTIONS.outline_colour, axis=2)
    assert amber[40, 50:400].mean() > 0.9 and amber[40:250, 50].mean() > 0.9
    assert np.all(picture[:, 400:408] == 255) and not picture[:, 408:].any()  # clipped


def test_no_matches_and_no_outline_draw_the_images_alone() -> None:
    query, db = _flat(QUERY_SIZE, 10), _flat(DB_SIZE, 20)
    plain = draw_matches(query, QUERY_SIZE, db, DB_SIZE)
    empty = draw_matches(query, QUERY_SIZE, db, DB_SIZE, np.zeros((0, 4)), None)
    np.testing.assert_array_equal(plain, empty)


def test_bad_options_are_refused() -> None:
    with pytest.raises(ValueError):
        MatchDrawingOptions(max_height=0)
    assert match_colours(8).shape == (8, 3) and len({tuple(c) for c in match_colours(8)}) == 8
