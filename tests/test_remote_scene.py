"""Scenes on S3 (`scene.path: s3://bucket/prefix`): a real S3-compatible server (moto's server
mode on 127.0.0.1, the fixture of test_s3_store), a real scene from ../shared/data uploaded to
it, read through the local mirror (service.scenes.remote) and run end to end with
`patchflow run`."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import boto3
import numpy as np
import pytest
import yaml

from patchflow.service.errors import PatchflowInputError
from patchflow.service.scenes.remote import MANIFEST, mirror_scene
from patchflow.service.job.spec import spec_from_dict
from patchflow.storage.store import JobStore
from tests.conftest import S3_BUCKET as BUCKET, require_scene

REPO = Path(__file__).resolve().parents[1]
TEMPLE = "middlebury_temple_sparse"


def _read_scene(spec):
    from patchflow.service.scenes import read_scene  # noqa: PLC0415 - after the fixture set the AWS variables

    return read_scene(spec)


def _upload(folder: Path, prefix: str, env: dict) -> None:
    s3 = boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"])
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            s3.upload_file(str(f), BUCKET, f"{prefix}/{f.relative_to(folder).as_posix()}")


def _spec(path: str, store: str, **over) -> dict:
    return {"name": "remote", "scene": {"type": "colmap", "path": path}, "output": {"store": store},
            **over}


@pytest.fixture(scope="module")
def temple_on_s3(s3_env, shared_data, tmp_path_factory):
    local = require_scene(shared_data, TEMPLE)
    os.environ["PATCHFLOW_SCENE_CACHE"] = str(tmp_path_factory.mktemp("scene_cache"))
    _upload(local, "scenes/temple", s3_env)
    try:
        yield local, f"s3://{BUCKET}/scenes/temple"
    finally:
        os.environ.pop("PATCHFLOW_SCENE_CACHE", None)


def test_scene_read_from_s3_equals_the_local_read(temple_on_s3, tmp_path):
    local, url = temple_on_s3
    remote = _read_scene(spec_from_dict(_spec(url, str(tmp_path / "a.zarr"))))
    here = _read_scene(spec_from_dict(_spec(str(local), str(tmp_path / "b.zarr"))))
    a, b = remote.meta, here.meta
    assert a.names == b.names and len(a.names) == 16
    for field in ("K", "cam_T_world", "sizes", "depth_ranges", "pairs", "pair_scores"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.ref_views == b.ref_views


def test_mirror_downloads_only_what_changed_and_drops_deleted_files(temple_on_s3, s3_env, tmp_path):
    _, url = temple_on_s3
    spec = spec_from_dict(_spec(url, str(tmp_path / "a.zarr")))
    root = Path(mirror_scene(spec).scene.path)
    assert root.is_dir() and not str(root).startswith("s3:")
    manifest = json.loads((root / MANIFEST).read_text())
    assert "images/templeSR0001.png" in manifest and not any(k.startswith("README") for k in manifest)
    kept, changed = root / "images/templeSR0002.png", root / "sparse/points3D.bin"
    if not changed.exists():
        changed = next((root / "sparse").iterdir())
    t_kept, t_changed = kept.stat().st_mtime_ns, changed.stat().st_mtime_ns

    s3 = boto3.client("s3", endpoint_url=s3_env["AWS_ENDPOINT_URL"])
    extra = "scenes/temple/images/zz_extra.png"
    s3.copy_object(Bucket=BUCKET, Key=extra, CopySource={"Bucket": BUCKET, "Key": "scenes/temple/images/templeSR0003.png"})
    key = f"scenes/temple/{changed.relative_to(root).as_posix()}"
    original = s3.get_object(Bucket=BUCKET, Key=key)["Body"].read()
    s3.put_object(Bucket=BUCKET, Key=key, Body=original + b"\0")  # other size and ETag
    try:
        root2 = Path(mirror_scene(spec).scene.path)
        assert root2 == root
        assert kept.stat().st_mtime_ns == t_kept  # unchanged: not downloaded again
        assert changed.stat().st_mtime_ns != t_changed and changed.read_bytes() == original + b"\0"
        assert (root / "images/zz_extra.png").is_file()
    finally:
        s3.put_object(Bucket=BUCKET, Key=key, Body=original)
        s3.delete_object(Bucket=BUCKET, Key=extra)
    mirror_scene(spec)
    assert not (root / "images/zz_extra.png").exists()  # gone from the prefix: gone here
    assert changed.read_bytes() == original


def test_bad_remote_scenes_name_the_field(temple_on_s3, tmp_path):
    _, url = temple_on_s3
    with pytest.raises(PatchflowInputError, match="no such scene prefix") as e:
        _read_scene(spec_from_dict(_spec(f"s3://{BUCKET}/scenes/nothing-here", str(tmp_path / "a.zarr"))))
    assert e.value.field == "scene.path"
    bad = _spec(url, str(tmp_path / "b.zarr"))
    bad["scene"]["images_dir"] = "../elsewhere"
    with pytest.raises(PatchflowInputError, match="inside the scene prefix") as e:
        _read_scene(spec_from_dict(bad))
    assert e.value.field == "scene.images_dir"
    bad["scene"]["images_dir"] = "no_such_images"
    with pytest.raises(PatchflowInputError, match="folder missing or empty") as e:
        _read_scene(spec_from_dict(bad))
    assert e.value.field == "scene.images_dir"


def test_job_with_its_scene_on_s3_runs(temple_on_s3, tmp_path):
    _, url = temple_on_s3
    doc = _spec(url, str(tmp_path / "job.zarr"), ref_views=["templeSR0001.png", "templeSR0002.png"], max_image_size_px=160,
                num_source_views=3)
    job = tmp_path / "job.yaml"
    job.write_text(yaml.safe_dump(doc))
    exe = REPO / ".venv" / "bin" / "patchflow"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "patchflow"]
    proc = subprocess.run(cmd + ["run", str(job), "--preset", "fast", "--no-progress"], cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    store = JobStore.open(tmp_path / "job.zarr", read_only=True)
    assert store.get_state() == "done"
    assert json.loads(store.job_json)["scene"]["path"] == url  # the job names the URL, not the mirror
    assert store.fused_count() > 0
