"""A local run's embedded Ray keeps its session files (sockets, logs) in a private temp dir,
not in Ray's shared /tmp/ray beside another Ray of the user, and removes it at the end.

Its own module: the run must start its own Ray (a module's `shared_ray` would be reused)."""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

from patchflow.service.cluster import RAY_TMPDIR_ENV, local_ray_temp_dir
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.runner import run_job
from tests.test_dag_local import tiny_spec, write_tiny_scene


def _ray_sessions_of(pid: int) -> set[Path]:
    root = Path("/tmp/ray")
    return set(root.glob(f"session_*_{pid}")) if root.is_dir() else set()


def test_local_run_keeps_ray_out_of_tmp_ray(tmp_path, monkeypatch):
    import ray

    assert not ray.is_initialized()  # else run_job would reuse that Ray and prove nothing
    scene = write_tiny_scene(tmp_path, num_views=3, height=24, width=32)
    spec = tiny_spec(scene, tmp_path / "job.zarr", num_source_views=1, max_image_size_px=32)
    parent = Path(tempfile.mkdtemp(prefix="pft", dir="/tmp"))  # short: AF_UNIX path limit
    monkeypatch.setenv(RAY_TMPDIR_ENV, str(parent))
    before = _ray_sessions_of(os.getpid())
    seen: list[Path] = []

    def on_event(_ev: dict) -> None:  # called while Ray runs: where are its session files?
        seen.extend(parent.glob("pfr*/session_*"))

    try:
        result = run_job(spec, progress=False, on_event=on_event)
        assert result.done
        assert not ray.is_initialized()
        sessions = {p for p in seen if p.name.endswith(f"_{os.getpid()}")}
        assert sessions, f"no Ray session of this process under {parent}: {seen}"
        assert _ray_sessions_of(os.getpid()) == before  # nothing new in /tmp/ray
        assert list(parent.iterdir()) == []  # the run's temp dir is gone
    finally:
        shutil.rmtree(parent, ignore_errors=True)


def test_ray_temp_parent_must_be_short(monkeypatch):
    monkeypatch.setenv(RAY_TMPDIR_ENV, "/tmp/" + "x" * 60)
    with pytest.raises(PatchflowInputError, match="107 bytes") as e:
        local_ray_temp_dir()
    assert e.value.field == RAY_TMPDIR_ENV
    monkeypatch.setenv(RAY_TMPDIR_ENV, "relative/dir")
    with pytest.raises(PatchflowInputError, match="absolute"):
        local_ray_temp_dir()
