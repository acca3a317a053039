"""Job stores on S3: a real S3-compatible HTTP server (moto's server mode, a subprocess on
127.0.0.1) and real s3fs/zarr FsspecStore; the same store API as on disk, the done index as
one LIST, and a `patchflow run` on an s3:// store that is killed and resumes without
recomputing finished maps. Only processes this module started are stopped."""
from __future__ import annotations

import pickle
import time

import numpy as np
import pytest
import torch

from patchflow.pipeline.types import SceneMeta, StageMaps
from patchflow.storage.store import JobStore, StoreError, StoreMismatchError, inspect_store

from tests.conftest import S3_BUCKET as BUCKET


def _meta(n: int = 6) -> SceneMeta:
    return SceneMeta(
        names=[f"im{i}.png" for i in range(n)], K=np.tile(np.eye(3), (n, 1, 1)),
        cam_T_world=np.tile(np.eye(4), (n, 1, 1)), sizes=np.tile([12, 16], (n, 1)),
        original_sizes=np.tile([12, 16], (n, 1)), depth_ranges=np.tile([1.0, 2.0], (n, 1)),
        pairs=(np.arange(n)[:, None] + np.array([1, 2])[None]) % n, pair_scores=np.ones((n, 2)),
        ref_views=list(range(n)), points3d=np.zeros((3, 3)),
    )


def test_store_on_s3_round_trips_and_lists_done_views(s3_env):
    url = f"s3://{BUCKET}/unit/a.zarr"
    store = JobStore.create(url, '{"name": "a"}')
    assert store.remote and store.url == url
    meta = _meta()
    store.write_scene(meta)
    g = torch.Generator().manual_seed(0)
    maps = StageMaps(depth=torch.rand(12, 16, generator=g), normal=torch.rand(3, 12, 16, generator=g),
                     visibility=torch.rand(2, 12, 16, generator=g), score=torch.rand(12, 16, generator=g))
    for v in (0, 2, 3):
        assert store.write_maps(1, v, maps, attrs={"who": v})
    again = pickle.loads(pickle.dumps(JobStore.open(url)))  # what a Ray task gets
    assert again.done_indices("maps", 1) == [0, 2, 3] and again.done_indices("maps", 0) == []
    assert again.maps_done(1, 2) and not again.maps_done(1, 1)
    torch.testing.assert_close(again.read_maps(1, 3).depth, maps.depth)
    assert again.marker("maps", 1, 2)["who"] == 2
    np.testing.assert_array_equal(again.read_scene().pairs, meta.pairs)
    assert not again.write_maps(1, 2, maps)  # complete: kept
    assert again.write_maps(1, 2, maps, attrs={"who": 9}, overwrite=True)
    assert again.marker("maps", 1, 2)["who"] == 9 and again.done_indices("maps", 1) == [0, 2, 3]
    text = inspect_store(url)
    assert "6 views" in text and "stage1    3/6 reference views  [0,2-3]" in text
    assert JobStore.create(url, '{"name": "a"}').url == url  # same job: reopened
    with pytest.raises(StoreMismatchError, match="different job"):
        JobStore.create(url, '{"name": "b"}')
    with pytest.raises(StoreError, match="no such store"):
        JobStore.open(f"s3://{BUCKET}/unit/missing.zarr")
    with pytest.raises(StoreError, match="read-only"):
        JobStore.open(url, read_only=True).write_maps(1, 4, maps)


def test_job_on_s3_is_killed_and_resumes_without_recomputing(s3_env, tmp_path):
    from tests.test_dag_local import tiny_spec, write_tiny_scene
    from tests.test_faults import _kill_tree, _start, _write

    scene = write_tiny_scene(tmp_path)
    url = f"s3://{BUCKET}/jobs/tiny.zarr"
    spec = tiny_spec(scene, tmp_path / "unused.zarr", output={"store": url})
    assert spec.output.store == url
    job = _write(spec, tmp_path / "job.yaml")
    n, stages = 4, 3
    proc = _start(job, PATCHFLOW_TASK_DELAY_S="1.0")
    store = JobStore(url)

    def markers():
        return {(k, v): store.marker("maps", k, v) for k in range(stages) for v in range(n)}

    try:
        deadline = time.monotonic() + 240
        while True:
            assert proc.poll() is None, "the job ended before it could be interrupted: " + proc.stdout.read()
            assert time.monotonic() < deadline, "no stage maps appeared on S3"
            try:
                done = sum(len(JobStore.open(url).done_indices("maps", k)) for k in range(stages))
            except StoreError:
                done = 0
            if done >= 3:
                break
            time.sleep(0.2)
    finally:
        _kill_tree(proc)
    store = JobStore.open(url)
    before = {k: m for k, m in markers().items() if m is not None}
    assert 3 <= len(before) < stages * n, f"{len(before)} maps complete at kill"
    assert store.get_state() == "running"

    proc = _start(job)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    after = markers()
    for key, m in before.items():
        assert after[key] == m, f"{key} was recomputed"
    assert all(m is not None for m in after.values())
    assert store.get_state() == "done" and store.fused_count() > 0
    import s3fs

    fs = s3fs.S3FileSystem(endpoint_url=s3_env["AWS_ENDPOINT_URL"])
    ply = f"{BUCKET}/jobs/tiny.ply"
    assert fs.exists(ply)
    head = fs.cat_file(ply, start=0, end=300).decode("latin-1")
    assert f"element vertex {store.fused_count()}" in head
    assert not [p for p in fs.ls(f"{BUCKET}/jobs") if ".cancel-" in p]
