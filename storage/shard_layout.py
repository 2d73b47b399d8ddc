"""A sharded index's description: a small TOML file listing its shards, each an ordinary
index (a SQLite file or an SQLAlchemy URL), and the rule that puts every image on one.

The file (`shards.toml` by convention)::

    # A Viewfinder sharded index: every image is on the shard `shard_of(image_id, 3)`.
    [[shard]]
    name = "shard-0"
    location = "shards/shard-0.sqlite"
    ...

A relative SQLite location is relative to the file's folder. The order of the
`[[shard]]` tables is the shards' numbering, which `shard_of` refers to: reordering,
adding or removing shards moves images (resharding is not supported).
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

#: The file suffix that marks a location as a sharded index's description.
LAYOUT_SUFFIX = ".toml"


class ShardLayoutError(ValueError):
    """A shard layout file that cannot be read or describes no usable layout."""


def shard_of(image_id: str, num_shards: int) -> int:
    """The shard of `image_id` among `num_shards`: the first 8 bytes of the SHA-256 of its
    UTF-8 encoding, read as a big-endian unsigned integer, modulo `num_shards`. Stable
    across processes, machines and versions (unlike Python's `hash`)."""
    if num_shards < 1:
        raise ValueError(f"num_shards must be at least 1, got {num_shards}")
    digest = hashlib.sha256(image_id.encode("utf-8", "surrogatepass")).digest()
    return int.from_bytes(digest[:8], "big") % num_shards


def is_layout(location: str | Path) -> bool:
    """Whether `location` names a shard layout file (by its `.toml` suffix) rather than an
    index."""
    return str(location).lower().endswith(LAYOUT_SUFFIX) and "://" not in str(location)


@dataclass(frozen=True)
class Shard:
    """One shard: its `name` and `location` (a SQLite path, resolved, or an SQLAlchemy
    URL)."""

    name: str
    location: str


@dataclass(frozen=True)
class ShardLayout:
    """The shards of one sharded index, in their numbering order."""

    path: Path
    shards: tuple[Shard, ...]

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.shards]

    def shard_of(self, image_id: str) -> int:
        """The number of the shard that holds (or will hold) `image_id`."""
        return shard_of(image_id, len(self.shards))


def _resolved(location: str, folder: Path) -> str:
    if "://" in location:
        return location
    path = Path(location).expanduser()
    return str(path if path.is_absolute() else folder / path)


def read_layout(path: str | Path) -> ShardLayout:
    """The layout described by the TOML file `path`; `ShardLayoutError` names what is
    wrong with it."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text("utf-8"))
    except FileNotFoundError:
        raise ShardLayoutError(
            f"{path} does not exist: create it with `viewfinder shards init {path}`"
        ) from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ShardLayoutError(f"{path} is not a readable shard layout: {exc}") from None
    tables = data.get("shard")
    if not isinstance(tables, list) or not tables:
        raise ShardLayoutError(f"{path} lists no shards: it needs [[shard]] tables")
    shards = []
    for i, table in enumerate(tables):
        name, location = table.get("name", f"shard-{i}"), table.get("location")
        if not isinstance(location, str) or not location:
            raise ShardLayoutError(f"{path}: shard {i} has no location")
        if not isinstance(name, str) or not name:
            raise ShardLayoutError(f"{path}: shard {i} has no usable name")
        shards.append(Shard(name, _resolved(location, path.parent.resolve())))
    names = [s.name for s in shards]
    if len(set(names)) != len(names):
        raise ShardLayoutError(f"{path}: shard names repeat ({', '.join(names)})")
    locations = [s.location for s in shards]
    if len(set(locations)) != len(locations):
        raise ShardLayoutError(f"{path}: two shards share one location")
    return ShardLayout(path, tuple(shards))


def layout_text(shards: list[Shard]) -> str:
    """The TOML text of a layout of `shards` (strings written as JSON strings, which TOML
    basic strings read the same)."""
    lines = [
        "# A Viewfinder sharded index. Image `id` is on shard number",
        "# int.from_bytes(sha256(id.encode())[:8], 'big') % (number of shards),",
        "# counted in the order below: do not reorder, add or remove shards.",
    ]
    for shard in shards:
        lines += ["", "[[shard]]", f"name = {json.dumps(shard.name)}"]
        lines.append(f"location = {json.dumps(shard.location)}")
    return "\n".join(lines) + "\n"


def init_layout(path: str | Path, num_shards: int, base: str) -> ShardLayout:
    """Write a layout of `num_shards` shards at `path` and return it: SQLite files
    `shard-<i>.sqlite` under the folder `base` (relative to the file's folder when it is
    relative), or, when `base` is an SQLAlchemy URL, databases named `<database>_shard<i>`
    on its server. Refuses to overwrite an existing file."""
    path = Path(path)
    if num_shards < 1:
        raise ShardLayoutError(f"--shards must be at least 1, got {num_shards}")
    if path.exists():
        raise ShardLayoutError(f"{path} exists already: a layout is never rewritten")
    if "://" in base:
        from sqlalchemy.engine import make_url

        url = make_url(base)
        if not url.database:
            raise ShardLayoutError(f"{base} names no database to name the shards after")
        locations = [
            url.set(database=f"{url.database}_shard{i}").render_as_string(hide_password=False)
            for i in range(num_shards)
        ]
    else:
        locations = [str(Path(base) / f"shard-{i}.sqlite") for i in range(num_shards)]
    shards = [Shard(f"shard-{i}", loc) for i, loc in enumerate(locations)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(layout_text(shards), "utf-8")
    return read_layout(path)
