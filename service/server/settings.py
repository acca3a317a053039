"""Settings of one REST server (`ServerSettings`, built by `patchflow serve`): token, the
scene and store roots requests are confined to, the state folder, the worker pool's size and
limits, and the S3 prefixes it accepts. A frozen pydantic model with no behaviour of its own;
`service/server/api.py` builds the app from it, the executor and the routes read it."""
from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

__all__ = ["ServerSettings"]


class ServerSettings(BaseModel):
    """Configuration of one server (built by `patchflow serve`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    token: str = Field(..., min_length=8, description="Bearer token clients must send.")
    scene_root: Path = Field(..., description="Scenes must lie under this folder.")
    store_root: Path = Field(..., description="Job stores must lie under this folder.")
    state_dir: Path = Field(..., description="Folder of the job database, worker logs, previews.")
    workers: int = Field(1, ge=1, le=64, description="Jobs run at the same time (one process each).")
    job_cpus: int | None = Field(None, ge=1, le=1024, description="CPUs of each worker's local Ray.")
    ray_address: str | None = Field(None, description="Run every job on this Ray cluster instead.")
    max_request_bytes: int = Field(1 << 20, ge=1024, description="Largest accepted request body.")
    cancel_grace_s: float = Field(15.0, gt=0, description="Wait for a cooperative cancel, then kill.")
    max_interruptions: int = Field(
        5, ge=1, le=100, description="Runs of a job cut short by its worker dying or its Ray "
        "failing (not by the job's own error) before it is failed; server restarts do not count.")
    worker_start_timeout_s: float = Field(600.0, gt=0, description="Time a worker gets to start Ray.")
    allow_s3: tuple[str, ...] = Field(
        (), description="S3 prefixes ('s3://bucket' or 's3://bucket/prefix') under which "
        "scene.path and output.store may lie, matched on whole path segments; other URLs are "
        "refused. Stored normalised (no trailing '/').")

    @field_validator("allow_s3")
    @classmethod
    def _s3_prefixes(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        from patchflow.service.server.s3_prefixes import normalise_s3_url

        return tuple(dict.fromkeys(normalise_s3_url(p) for p in v))
