"""Settings of the HTTP service, read from `VIEWFINDER_*` environment variables (and flags).

Every field can be set as `VIEWFINDER_<FIELD>` (for example `VIEWFINDER_INDEX`,
`VIEWFINDER_API_KEYS=key1,key2`, `VIEWFINDER_PUBLIC_SEARCH=false`); `viewfinder serve`
maps its flags onto the same fields. Engine defaults (pixel limit, shortlist…) are not
repeated here: they come from the engine's options dataclasses.
"""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.search.query import SearchOptions

#: Prefix of the environment variables read by `Settings`.
ENV_PREFIX = "VIEWFINDER_"


class Settings(BaseSettings):
    """How one server process runs: which index, where it listens, who may write."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", frozen=True)

    # Index file (SQLite path) or SQLAlchemy URL; it must already hold a vocabulary. Kept
    # out of the settings' repr (a URL may carry a password), as are the API keys.
    index: str = Field("", repr=False)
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
    # Largest accepted upload, bytes (checked while the body is read).
    max_upload_bytes: int = Field(20 * 1024 * 1024, ge=1)
    # Largest accepted image, pixels (width × height, read from the header before decoding).
    max_pixels: int = Field(DecodeOptions().max_pixels, ge=1)
    # Largest `top_k` a search may ask for, hits.
    max_top_k: int = Field(100, ge=1)
    # Candidates verified per search (see `SearchOptions.shortlist`).
    shortlist: int = Field(SearchOptions().shortlist, ge=1)
    # Images decoded and searched at once per process; 0 = one per CPU core.
    max_parallel_jobs: int = Field(0, ge=0)
    # Largest page of `GET /v1/images`, records.
    max_page_size: int = Field(500, ge=1)
    # Log level of the server (uvicorn's names: critical, error, warning, info, debug).
    log_level: str = "info"

    @field_validator("api_keys")
    @classmethod
    def _strip_keys(cls, value: str) -> str:
        return ",".join(k.strip() for k in value.split(",") if k.strip())

    @property
    def key_list(self) -> tuple[str, ...]:
        """The configured API keys (empty when access is open)."""
        return tuple(k for k in self.api_keys.split(",") if k)

    @property
    def auth_enabled(self) -> bool:
        return bool(self.key_list)
