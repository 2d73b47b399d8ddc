"""The query region: the part of a query photo to search with.

One parser serves every way a region arrives: the CLI's and the HTTP API's `x0,y0,x1,y1`
text and a benchmark's `[x0, y0, x1, y1]` list.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

#: `(x0, y0, x1, y1)` in query pixels (EXIF orientation applied), x0 < x1 and y0 < y1.
Roi = tuple[float, float, float, float]

#: Largest absolute coordinate accepted, px.
MAX_COORDINATE = 1e9


class RoiError(ValueError):
    """A region that is not four finite numbers with x0 < x1 and y0 < y1."""


def parse_roi(value: str | Sequence[float] | None) -> Roi | None:
    """`x0,y0,x1,y1` (text) or a sequence of four numbers → a `Roi`; None or an empty
    text → None (the whole image). Raises `RoiError` with the reason otherwise."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    parts = value.split(",") if isinstance(value, str) else list(value)
    if len(parts) != 4:
        raise RoiError("a region must be x0,y0,x1,y1 (four numbers)")
    try:
        x0, y0, x1, y1 = (float(v) for v in parts)
    except (TypeError, ValueError) as exc:
        raise RoiError("a region must be x0,y0,x1,y1 (four numbers)") from exc
    if not all(math.isfinite(v) and abs(v) < MAX_COORDINATE for v in (x0, y0, x1, y1)):
        raise RoiError(f"region coordinates must be finite and below {MAX_COORDINATE:g} px")
    if not (x1 > x0 and y1 > y0):
        raise RoiError("a region must satisfy x0 < x1 and y0 < y1")
    return (x0, y0, x1, y1)
