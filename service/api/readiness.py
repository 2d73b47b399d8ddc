"""Readiness: the service's index, opened once it can be searched.

A server may start before its index exists: a new volume, a PostgreSQL database the
build has not filled yet, a build still training the vocabulary. It then stays up, answers
`GET /readyz` with 503 and the reason, and every endpoint that needs the index with a 503
`index_not_ready` error that says how to build it; liveness (`/healthz`) is unaffected.
`IndexGate` tries to open the index again at most every `recheck_seconds`, when a request
asks for it, and publishes it (one reference assignment) as soon as it holds a vocabulary:
no restart is needed after a build.

Opening to check writes nothing: a missing SQLite file is never created (a build creates
it), and an empty one is not even opened.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, Field
from sqlalchemy.exc import ProgrammingError

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.api.errors import ApiError
from viewfinder.service.search.index_location import AnyIndex, ShardServing, open_index
from viewfinder.service.search.sharded_index import ShardedIndex
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.database import database_url, masked_url, sqlite_file
from viewfinder.storage.index_store import IndexStoreError
from viewfinder.storage.shard_layout import ShardLayoutError

logger = logging.getLogger("viewfinder.service")


class Readiness(BaseModel):
    """Answer to `GET /readyz`: 200 when ready, 503 otherwise."""

    ready: bool = Field(
        description="Whether the index is open, holds a vocabulary and can be read."
    )
    reason: str | None = Field(None, description="Why not, and what to do (null when ready).")
    shards: dict[str, bool] | None = Field(
        None,
        description="A sharded index: whether each shard answers, by name. It is ready "
        "while every shard answers, or, with partial results allowed, while one does.",
    )


@dataclass(frozen=True)
class IndexStatus:
    """The outcome of one attempt to open the index."""

    ready: bool
    reason: str | None  # why it is not ready (None when ready)
    absent: bool  # not ready only because no index is there yet: a build makes one


class IndexNotReadyError(ApiError):
    """An endpoint needs the index, which cannot be searched yet: 503 `index_not_ready`, the
    message saying why and how to build it, `Retry-After` the time until the next attempt."""

    def __init__(self, message: str, retry_after_seconds: float) -> None:
        super().__init__(
            503,
            "index_not_ready",
            message,
            {"Retry-After": str(max(1, math.ceil(retry_after_seconds)))},
        )


def default_build_command(location: str) -> str:
    """The command that builds the index at `location` (its password masked)."""
    return f"viewfinder build IMAGES_DIR --index {masked_url(location)}"


def _sqlite_path(location: str) -> Path | None:
    try:
        return sqlite_file(database_url(location))
    except Exception:  # noqa: BLE001 — an unusable URL: opening it reports why
        return None


def _absent_database(exc: IndexStoreError) -> bool:
    """Whether a database server answered but holds none of the index's tables (an empty
    database, which a build fills), as opposed to refusing the connection or the login."""
    return isinstance(exc.__cause__, ProgrammingError)


def try_open(
    location: str,
    limits: DecodeOptions = DecodeOptions(),
    serving: ShardServing = ShardServing(),
    resident_postings: bool | None = None,
) -> tuple[AnyIndex | None, IndexStatus]:
    """Open the index at `location` for searching, if it can be searched: an open index
    holding a vocabulary and a ready status, or None and why not."""
    path = _sqlite_path(location)
    if path is not None and not path.exists():
        return None, IndexStatus(False, f"there is no index at {location} yet", absent=True)
    if path is not None and path.stat().st_size == 0:
        return None, IndexStatus(False, f"the index file {location} is empty", absent=True)
    try:
        index = open_index(
            location, limits, False, serving=serving, resident_postings=resident_postings
        )
    except ShardLayoutError as exc:
        return None, IndexStatus(False, str(exc), absent=False)
    except IndexStoreError as exc:
        if path is None and _absent_database(exc):
            return None, IndexStatus(
                False, f"the database {masked_url(location)} holds no index yet", absent=True
            )
        return None, IndexStatus(False, str(exc), absent=False)
    except Exception as exc:  # noqa: BLE001 — a readiness check must never take the server down
        logger.warning("cannot open the index at %s", masked_url(location), exc_info=exc)
        return None, IndexStatus(
            False,
            f"the index at {masked_url(location)} cannot be opened ({type(exc).__name__})",
            absent=False,
        )
    if index.tree is None:
        index.close()
        return None, IndexStatus(False, "the index has no vocabulary yet", absent=True)
    return index, IndexStatus(True, None, absent=False)


def _warm(index: VisualIndex) -> None:
    """Load what the index's searches hold in memory (its inverted file, keypoints and
    codes, its scoring arrays) now, in the background, rather than in the first search; a
    search that comes meanwhile waits for the load. A failure is logged: the first search
    tries again."""
    try:
        index.warm()
    except Exception as exc:  # noqa: BLE001 — a background load must never take the server down
        logger.warning("could not load the index into memory ahead of the searches", exc_info=exc)


def _sharded_readiness(index: ShardedIndex) -> Readiness:
    health = index.shard_health()
    down = [name for name, up in health.items() if not up]
    ready = not down or (index.partial_results and len(down) < len(health))
    reason = f"shards not answering: {', '.join(down)}" if down else None
    if down:
        logger.warning("the index at %s: %s", masked_url(index.layout.path), reason)
    return Readiness(ready=ready, reason=reason, shards=health)


class IndexGate:
    """Holds the server's index: open when it can be searched, re-tried until then.

    Thread-safe: request threads call `index` and `readiness`; one of them at a time makes
    an attempt, the others answer with the last known reason."""

    def __init__(
        self,
        location: str,
        limits: DecodeOptions = DecodeOptions(),
        recheck_seconds: float = 2.0,
        build_command: str = "",
        index: AnyIndex | None = None,
        serving: ShardServing = ShardServing(),
        resident_postings: bool | None = None,
    ) -> None:
        """`index`, an already open index (for embedding), is used as it is and not closed;
        otherwise the index at `location` is opened by `check` and later attempts."""
        self.location = location
        self.limits = limits
        self.serving = serving
        self.resident_postings = resident_postings
        self.recheck_seconds = recheck_seconds
        self.build_command = build_command or default_build_command(location)
        self._owned = index is None
        self._index = index if index is not None and index.tree is not None else None
        self._status = (
            IndexStatus(True, None, absent=False)
            if self._index is not None
            else IndexStatus(False, "the index has no vocabulary yet", absent=index is None)
        )
        self._next_attempt = 0.0
        self._attempt_lock = threading.Lock()

    @property
    def ready(self) -> bool:
        return self._index is not None

    def reason(self) -> str | None:
        """Why the index is not ready and, when there is none yet, the command that builds
        it (None when ready)."""
        status = self._status  # one consistent value: another thread may replace it
        if status.reason is not None and status.absent:
            return f"{status.reason}; build it first: {self.build_command}"
        return status.reason

    def not_ready_message(self) -> str:
        """What a client or the log is told while the index is not ready."""
        return f"the index is not ready: {self.reason()}"

    def check(self) -> IndexStatus:
        """Try to open the index now (once ready, report ready); log a change of state."""
        with self._attempt_lock:
            return self._attempt()

    def _attempt(self) -> IndexStatus:
        if self._index is not None or not self._owned:
            return self._status
        if not self.location:
            self._status = IndexStatus(
                False, "no index is configured (--index or VIEWFINDER_INDEX)", absent=False
            )
            return self._status
        index, status = try_open(self.location, self.limits, self.serving, self.resident_postings)
        self._next_attempt = time.monotonic() + self.recheck_seconds
        changed = status != self._status
        if index is not None:
            self._index = index  # before the status: a reader that sees no index sees a reason
            self._status = status
            logger.info("the index at %s is ready", masked_url(self.location))
            if isinstance(index, VisualIndex) and index.resident_postings:
                threading.Thread(
                    target=_warm, args=(index,), name="viewfinder-warm", daemon=True
                ).start()
            return status
        self._status = status
        if changed:
            logger.warning("%s (the service answers 503 until then)", self.not_ready_message())
        return status

    def _maybe_attempt(self) -> None:
        """Another attempt, unless one was made less than `recheck_seconds` ago or is running."""
        if self._index is not None or time.monotonic() < self._next_attempt:
            return
        if self._attempt_lock.acquire(blocking=False):
            try:
                self._attempt()
            finally:
                self._attempt_lock.release()

    def index(self) -> AnyIndex:
        """The open index; raises `IndexNotReadyError` while it cannot be searched."""
        self._maybe_attempt()
        index = self._index
        if index is None:
            raise IndexNotReadyError(self.not_ready_message(), self.recheck_seconds)
        return index

    def readiness(self) -> Readiness:
        """Ready when the index is open, holds a vocabulary and answers a read."""
        self._maybe_attempt()
        index = self._index
        if index is None:
            return Readiness(ready=False, reason=self.reason())
        if isinstance(index, ShardedIndex):
            return _sharded_readiness(index)
        try:
            index.ping()
        except Exception as exc:  # noqa: BLE001 — any failure to read the index means not ready
            first_line = next(iter(str(exc).splitlines()), "")
            logger.warning(
                "the index at %s cannot be read: %s: %s",
                masked_url(self.location),
                type(exc).__name__,
                first_line,
            )
            return Readiness(ready=False, reason=f"the index cannot be read ({type(exc).__name__})")
        return Readiness(ready=True)

    def close(self) -> None:
        index, self._index = self._index, None
        if index is not None and self._owned:
            index.close()
