"""Deployment configuration from environment variables (pydantic-settings).

Every variable is documented in the README. The API, the workers and `regiontx serve` read
the same `Settings`; `get_settings()` caches one instance per process, tests build
`Settings(...)` directly.
"""

from __future__ import annotations

import os
import secrets
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from model.growth.options import DEFAULT_METHOD

GIB = 1024**3


class Settings(BaseSettings):
    """The service configuration; field `x` is read from `REGIONTX_X` unless noted."""

    model_config = SettingsConfigDict(env_prefix="REGIONTX_", extra="ignore")

    redis_url: str | None = Field(
        default=None,
        validation_alias="REDIS_URL",
        description="redis-py URL (redis://, rediss://, unix://); unset = embedded Redis",
    )
    data_dir: Path = Field(default=Path("./data"), description="local state directory")
    storage_url: str | None = Field(
        default=None,
        description="unset = local directory $REGIONTX_DATA_DIR/storage; s3://bucket/prefix = S3",
    )
    s3_endpoint_url: str | None = Field(
        default=None, description="S3-compatible endpoint (minio, moto); unset = AWS"
    )
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="comma-separated API keys; none = auth off"
    )
    api_keys_file: Path | None = Field(default=None, description="file with one API key a line")
    require_key_for_ops: bool = Field(
        default=False,
        description="with API keys set, /metrics, /openapi.json, /docs and /redoc need one too",
    )
    max_upload_bytes: int = Field(default=20 * GIB, gt=0)
    result_ttl: int = Field(default=7 * 24 * 3600, gt=0, description="seconds results are kept")
    webhook_secret: str | None = Field(
        default=None, description="HMAC key for webhooks; unset = generated in the data dir"
    )
    webhook_allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated host names, IP addresses or CIDR networks webhooks may "
        "reach although they are loopback, private or otherwise not public",
    )
    max_attempts: int = Field(default=3, ge=1)
    task_soft_time_limit: int = Field(default=6 * 3600, gt=0, description="seconds")
    task_time_limit: int = Field(default=6 * 3600 + 600, gt=0, description="seconds")
    read_time_limit: float = Field(
        default=900, ge=0, description="seconds a worker may spend reading one input; 0 = none"
    )
    visibility_timeout: int = Field(
        default=12 * 3600, gt=0, description="seconds; must exceed the hard time limit"
    )
    default_method: str = DEFAULT_METHOD  # the CLI's default too (model/growth/options.py)
    extra_methods: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated method names that workers register through plugins "
        "(REGIONTX_WORKER_PLUGINS); the API accepts them besides the built-in ones",
    )
    worker_concurrency: int = Field(default=1, ge=1)
    sweep_interval: int = Field(
        default=900, gt=0, description="seconds between expiry sweeps (Celery beat)"
    )
    device: str = Field(default="auto", description="auto | cpu | cuda | cuda:N")
    tile_above_points: int = Field(
        default=5_000_000,
        ge=0,
        description="inputs with more points are split into tiles, one task each; 0 = never",
    )
    tile_size: float = Field(default=20.0, gt=0, description="tile core width in metres")
    tile_overlap: float = Field(default=1.0, ge=0, description="metres added around each core")
    split_part_points: int = Field(
        default=4_000_000,
        ge=0,
        description="points per part task of a tiled job's split (LAS, LAZ, PLY inputs of at "
        "least two parts are read side by side, at most 32 parts); 0 = split in one task",
    )

    @field_validator("api_keys", "extra_methods", "webhook_allowed_hosts", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return [key.strip() for key in value.split(",") if key.strip()]
        return value

    @field_validator("redis_url", "storage_url", "s3_endpoint_url", "webhook_secret")
    @classmethod
    def _empty_is_unset(cls, value: str | None) -> str | None:
        return value or None

    @model_validator(mode="after")
    def _check_time_limits(self) -> Settings:
        if self.task_soft_time_limit > self.task_time_limit:
            raise ValueError(
                "REGIONTX_TASK_SOFT_TIME_LIMIT must not exceed REGIONTX_TASK_TIME_LIMIT"
            )
        if self.visibility_timeout <= self.task_time_limit:
            raise ValueError(
                "REGIONTX_VISIBILITY_TIMEOUT must be longer than REGIONTX_TASK_TIME_LIMIT, "
                "or Redis redelivers a running job to a second worker"
            )
        if self.tile_overlap >= self.tile_size:
            raise ValueError(
                "REGIONTX_TILE_OVERLAP must be smaller than REGIONTX_TILE_SIZE "
                f"(got {self.tile_overlap:g} and {self.tile_size:g} m)"
            )
        if self.storage_url and not self.storage_url.startswith("s3://"):
            raise ValueError(
                f"REGIONTX_STORAGE_URL must look like s3://bucket/prefix, got {self.storage_url!r}"
            )
        return self

    def all_api_keys(self) -> list[str]:
        """Return the configured keys: `api_keys` plus the non-comment lines of the keys file."""
        keys = list(self.api_keys)
        if self.api_keys_file is not None:
            try:
                text = Path(self.api_keys_file).read_text()
            except OSError as exc:
                raise ValueError(
                    f"cannot read REGIONTX_API_KEYS_FILE {self.api_keys_file}: {exc}"
                ) from exc
            for line in text.splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    keys.append(line)
        return keys

    @property
    def storage_dir(self) -> Path:
        """Return the local storage root used when `storage_url` is unset."""
        return Path(self.data_dir) / "storage"

    @property
    def tmp_dir(self) -> Path:
        """Return the directory for upload spool files (same filesystem as local storage)."""
        return Path(self.data_dir) / "tmp"

    def resolved_webhook_secret(self) -> str:
        """Return the webhook HMAC secret: the configured one, else one kept in the data dir.

        The generated secret is written once to `$REGIONTX_DATA_DIR/webhook_secret` (mode
        0600) so every process of one deployment signs with the same key.
        """
        if self.webhook_secret:
            return self.webhook_secret
        path = Path(self.data_dir) / "webhook_secret"
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            candidate = secrets.token_hex(32)
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            except FileExistsError:
                pass  # another process won the race; read its secret below
            else:
                with os.fdopen(fd, "w") as handle:
                    handle.write(candidate)
        return path.read_text().strip()


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Return the process-wide Settings read from the environment (cached)."""
    return Settings()


def celery_url(redis_url: str) -> str:
    """Return the kombu/Celery form of a redis-py URL.

    redis-py spells a unix socket `unix:///path/redis.sock`; kombu wants
    `redis+socket:///path/redis.sock`. TCP URLs (redis://, rediss://) are the same for both.
    """
    if redis_url.startswith("unix://"):
        return "redis+socket://" + redis_url[len("unix://") :]
    return redis_url
