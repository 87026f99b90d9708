"""Service settings: one ``Settings`` object read from ``RDMP_*`` environment variables.

Unsafe defaults are refused outside development: in ``production`` an explicit token is required
(``RDMP_TOKEN``), which also rules out a ``0.0.0.0`` bind without a token. An empty or blank
``RDMP_TOKEN`` counts as not set. In development a missing token is generated at first start,
stored in ``<data_dir>/token`` with 0600 permissions and printed once to stdout (never logged
afterwards).
"""

from __future__ import annotations

import os
import secrets
import sys
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PROJECT_ROOT = Path(__file__).resolve().parents[1]
TOKEN_FILE = "token"
_WILDCARD_HOSTS = {"0.0.0.0", "::", ""}


class Settings(BaseSettings):
    """All service settings (env prefix ``RDMP_``, e.g. ``RDMP_DATA_DIR``, ``RDMP_TOKEN``)."""

    model_config = SettingsConfigDict(env_prefix="RDMP_", extra="ignore")

    environment: Literal["development", "production"] = "development"
    data_dir: Path = Field(default=PROJECT_ROOT / "data", description="database, artifacts and token live here")
    database_url: str | None = Field(default=None, description="sqlite:///path; default <data_dir>/rdmp.sqlite3")
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    scene_port: int = Field(default=8080, ge=0, le=65535)
    scene_enabled: bool = False
    token: SecretStr | None = None
    max_upload_bytes: int = Field(default=8 * 1024 * 1024, gt=0, description="per uploaded file")
    max_upload_files: int = Field(default=200, gt=0, description="per batch")
    max_request_bytes: int = Field(default=64 * 1024 * 1024, gt=0, description="any request body")
    max_zip_bytes: int = Field(default=2 * 1024 * 1024, gt=0, description="uncompressed total of a network zip")
    default_model_path: Path = Field(default=PROJECT_ROOT / "models" / "default.json")
    sim_rate_hz: float = Field(default=300.0, ge=10, le=2000)  # the DMP integrates at it: dt <= 0.1 s
    sim_realtime_priority: int | None = Field(
        default=50, ge=1, le=99,
        description="SCHED_FIFO priority of the loop thread (needs root or CAP_SYS_NICE, else the normal "
                    "scheduler is kept and /api/v1/sim says so); None = the normal scheduler")
    sim_enabled: bool = True
    sim_autostart: bool = False
    switch_interval_s: float | None = Field(
        default=0.0005, gt=0, le=0.1,
        description="sys.setswitchinterval while the loop runs: a shorter GIL slice lets the 300 Hz loop "
                    "thread preempt request threads sooner (None keeps Python's 5 ms)")
    max_ws_rate_hz: float = Field(default=60.0, gt=0, le=240)
    max_plan_scenes: int = Field(default=256, gt=0)
    plan_workers: int = Field(default=1, ge=0, le=16,
                              description="worker processes for rollouts (0 = in the server process)")
    plan_batch_window_ms: float = Field(
        default=0.0, ge=0, le=50,
        description="wait this long before running a batch; 0 = run at once (requests arriving while a "
                    "batch runs still join the next one)")
    training_max_epochs: int | None = Field(default=None, gt=0, description="cap on a job's epochs, None = library")

    @field_validator("token", mode="before")
    @classmethod
    def _blank_token_is_unset(cls, value: object) -> object:
        # RDMP_TOKEN= (empty or blank, as an unfilled template leaves it) would be a token no request can
        # send: every write refused. It means "not set": the token file is used, or one is generated.
        if isinstance(value, str) and not value.strip():
            return None
        if isinstance(value, SecretStr) and not value.get_secret_value().strip():
            return None
        return value

    @model_validator(mode="after")
    def _refuse_unsafe(self) -> Settings:
        if self.environment == "production":
            if self.token is None or not self.token.get_secret_value().strip():
                raise ValueError("RDMP_TOKEN must be set explicitly when RDMP_ENVIRONMENT=production")
            if len(self.token.get_secret_value()) < 16:
                raise ValueError("RDMP_TOKEN must be at least 16 characters in production")
        if self.host in _WILDCARD_HOSTS and self.environment == "production" and self.token is None:
            raise ValueError(f"refusing to bind {self.host!r} without an explicit RDMP_TOKEN")  # pragma: no cover
        if self.database_url is not None and not self.database_url.startswith("sqlite:///"):
            raise ValueError(f"database_url must be sqlite:///<path>, got {self.database_url!r}")
        return self

    @property
    def database_path(self) -> Path:
        """The SQLite file."""
        if self.database_url:
            return Path(self.database_url.removeprefix("sqlite:///"))
        return self.data_dir / "rdmp.sqlite3"

    @property
    def artifacts_dir(self) -> Path:
        return self.data_dir / "artifacts"

    def resolve_token(self, *, announce: bool = True) -> str:
        """The API token: the explicit one, else the stored one, else a new one (stored 0600, printed once)."""
        if self.token is not None:
            return self.token.get_secret_value()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        path = self.data_dir / TOKEN_FILE
        if path.is_file():
            value = path.read_text().strip()
            if value:
                return value
        value = secrets.token_urlsafe(32)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(value + "\n")
        os.chmod(path, 0o600)
        if announce:
            # Printed once, on generation, to stdout only (not through logging).
            print(f"[reactive-dmp] generated API token (stored in {path}): {value}", file=sys.stdout, flush=True)
        return value
