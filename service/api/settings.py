"""Settings of the HTTP service, read from `VIEWFINDER_*` environment variables (and flags).

Every field can be set as `VIEWFINDER_<FIELD>` (for example `VIEWFINDER_INDEX`,
`VIEWFINDER_API_KEYS=key1,key2`, `VIEWFINDER_PUBLIC_SEARCH=false`); `viewfinder serve`
maps its flags onto the same fields. Engine defaults (pixel limit, shortlist…) are not
repeated here: they come from the engine's options dataclasses.
"""

from __future__ import annotations

import re
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.api.schemas import MAX_TOP_K
from viewfinder.service.search.query import SearchOptions

#: Prefix of the environment variables read by `Settings`.
ENV_PREFIX = "VIEWFINDER_"


class Settings(BaseSettings):
    """How one server process runs: which index, where it listens, who may write."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", frozen=True)

    # Index file (SQLite path) or SQLAlchemy URL. Kept out of the settings' repr (a URL may
    # carry a password), as are the API keys. Until it exists and holds a vocabulary the
    # server is up but not ready (see `viewfinder.service.api.readiness`).
    index: str = Field("", repr=False)
    # The Dask cluster whose actors serve a sharded index's shards (`index` a layout
    # file): `local:N` starts N worker processes here, `tcp://host:8786` uses a running
    # scheduler; empty: the shards are opened in the server's own process.
    cluster: str = ""
    # Seconds a shard has to answer one call of a search or a write.
    shard_deadline_seconds: float = Field(30.0, gt=0)
    # Whether a search that some shard did not answer returns the others' hits, marked
    # `"partial": true` (otherwise it answers 503 `shard_unavailable`).
    partial_results: bool = True
    # Whether searches rank from the inverted file held in memory (loaded in the background
    # once the index is ready, caught up with the index at every search) rather than
    # reading postings from the database: about 13 bytes per posting in each server
    # process (`ResidentPostings`; see docs/scaling.md), and verify from the keypoints and
    # codes held beside it (`ResidentFeatures`, about 36 bytes per feature). `false`
    # reads them from the database at every search, in less memory.
    resident_postings: bool = True
    # Least time between two attempts to open an index that is not ready yet, seconds.
    index_recheck_seconds: float = Field(2.0, gt=0)
    # The command quoted to build the index while it is not ready (default
    # `viewfinder build IMAGES_DIR --index <index>`, the password masked).
    build_command: str = ""
    # Interface to listen on.
    host: str = "127.0.0.1"
    # TCP port to listen on.
    port: int = Field(8000, ge=0, le=65535)
    # uvicorn worker processes; each opens the index and serves any request.
    workers: int = Field(1, ge=1)
    # Comma-separated API keys; when empty, writes need no key.
    api_keys: str = Field("", repr=False)
    # Whether searches and reads are allowed without a key when keys are configured.
    public_search: bool = True
    # Comma-separated web origins (`https://app.example.org`, `*` for any) allowed to call
    # the API from a browser (CORS) and to write; when empty, writes from web pages of
    # other origins are refused (403).
    cors_origins: str = ""
    # Largest accepted upload, bytes (checked while the body is read).
    max_upload_bytes: int = Field(20 * 1024 * 1024, ge=1)
    # Largest accepted image, pixels (width × height, read from the header before decoding).
    max_pixels: int = Field(DecodeOptions().max_pixels, ge=1)
    # Largest `top_k` a search may ask for, hits.
    max_top_k: int = Field(100, ge=1, le=MAX_TOP_K)
    # Candidates verified per search (see `SearchOptions.shortlist`).
    shortlist: int = Field(SearchOptions().shortlist, ge=1)
    # When no candidate verifies, the others of the first this many are verified too
    # (`PreverifyOptions.fallback`; 0: never). A search for an object the collection lacks
    # always pays for it.
    fallback: int = Field(SearchOptions().preverify.fallback, ge=0)
    # Images decoded and searched at once per process; 0 = one per CPU core.
    max_parallel_jobs: int = Field(0, ge=0)
    # Largest page of `GET /v1/images`, records.
    max_page_size: int = Field(500, ge=1)
    # Log level of the server (uvicorn's names: critical, error, warning, info, debug).
    log_level: str = "info"
    # Access log format: "json" writes one JSON line per request to stderr; "" none.
    access_log: Literal["", "json"] = ""

    @model_validator(mode="after")
    def _one_coordinator(self) -> Settings:
        if self.cluster.startswith("local:") and self.workers > 1:
            raise ValueError(
                f"{ENV_PREFIX}CLUSTER={self.cluster} starts its own shard workers: "
                "serve it with one worker process (--workers 1)"
            )
        return self

    @field_validator("api_keys")
    @classmethod
    def _strip_keys(cls, value: str) -> str:
        keys = ",".join(k.strip() for k in value.split(",") if k.strip())
        if value and not keys:  # " , ": meant to set keys, would leave writes open
            raise ValueError(
                f"{ENV_PREFIX}API_KEYS={value!r} holds no key: give comma-separated keys, "
                "or leave it empty to let anyone write"
            )
        return keys

    @field_validator("cors_origins")
    @classmethod
    def _check_origins(cls, value: str) -> str:
        origins = [o.strip().rstrip("/") for o in value.split(",") if o.strip()]
        for origin in origins:
            if origin != "*" and not re.fullmatch(r"https?://[^/?#\s]+", origin):
                raise ValueError(
                    f"{ENV_PREFIX}CORS_ORIGINS: {origin!r} is not an origin "
                    "(scheme://host[:port], or *)"
                )
        if value.strip() and not origins:
            raise ValueError(f"{ENV_PREFIX}CORS_ORIGINS={value!r} holds no origin")
        return ",".join(origins)

    @property
    def origin_list(self) -> tuple[str, ...]:
        """The web origins allowed to write and to call the API from a browser."""
        return tuple(o for o in self.cors_origins.split(",") if o)

    @property
    def key_list(self) -> tuple[str, ...]:
        """The configured API keys (empty when access is open)."""
        return tuple(k for k in self.api_keys.split(",") if k)

    @property
    def auth_enabled(self) -> bool:
        return bool(self.key_list)
