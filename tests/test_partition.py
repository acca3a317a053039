"""Scene partitions: bounded-size clusters with overlap (pipeline.partition), and jobs that
reconstruct one partition, then all, giving the same fused cloud as the unpartitioned job
(border rule: each reference view, so each fused point, belongs to exactly one partition)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from patchflow.pipeline.camera import look_at
from patchflow.pipeline.partition import camera_centres, partition_views
from patchflow.service.job import dag
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.runner import run_job
from patchflow.storage.store import JobStore
from tests.test_dag_local import tiny_spec


def _ring_cameras(n: int) -> tuple[np.ndarray, np.ndarray]:
    T = []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([10 * np.cos(a), 10 * np.sin(a), 1.0])
        T.append(look_at(c, np.zeros(3)))
    pairs = np.stack([(np.arange(n) + 1) % n, (np.arange(n) - 1) % n], axis=1)
    return np.stack(T), pairs


def test_partitions_are_bounded_disjoint_and_overlap_by_sources():
    T, pairs = _ring_cameras(50)
    parts = partition_views(T, pairs, max_views=8, overlap_rings=1)
    cores = [set(p.core) for p in parts]
    assert all(1 <= len(c) <= 8 for c in cores)
    assert set().union(*cores) == set(range(50)) and sum(map(len, cores)) == 50
    assert len(parts) == 7  # ceil(50 / 8): fewest clusters the bound allows
    for p in parts:
        srcs = {int(j) for v in p.core for j in pairs[v]} - set(p.core)
        assert set(p.overlap) == srcs  # one ring: exactly the sources outside the core
        # a core is a compact arc of the ring: its centres are close together
        c = camera_centres(T[list(p.core)])
        assert np.linalg.norm(c - c.mean(0), axis=1).max() < 10 * np.sin(np.pi * 8 / 50) + 1e-6
    again = partition_views(T, pairs, max_views=8, overlap_rings=1)
    assert [p.core for p in again] == [p.core for p in parts]
    assert all(p.overlap == () for p in partition_views(T, pairs, 8, overlap_rings=0))
    two = partition_views(T, pairs, 8, overlap_rings=2)
    assert all(set(a.overlap) <= set(b.overlap) for a, b in zip(parts, two))
    with pytest.raises(ValueError, match="max_views"):
        partition_views(T, pairs, 0)


@pytest.fixture(scope="module")
def scene8(tmp_path_factory) -> Path:
    from patchflow.pipeline.synthetic import make_scene
    from patchflow.service.scenes.demo import write_colmap_scene

    d = tmp_path_factory.mktemp("part") / "scene"
    write_colmap_scene(make_scene("demo", num_views=8, height=36, width=48, seed=1), d)
    return d


def _cloud(store: JobStore) -> np.ndarray:
    pts = [np.concatenate([p, n, c.astype(np.float32)], axis=1) for p, n, c in store.iter_fused()]
    a = np.concatenate(pts) if pts else np.zeros((0, 9), np.float32)
    return a[np.lexsort(a.T[::-1])]


def test_one_partition_then_all_equals_the_unpartitioned_job(scene8, tmp_path):
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        whole = tiny_spec(scene8, tmp_path / "whole.zarr")
        assert run_job(whole, progress=False).state == "done"
        A = JobStore.open(whole.output.store)

        part = {"max_views": 4, "overlap_rings": 1}
        one = tiny_spec(scene8, tmp_path / "parts.zarr", partition={**part, "only": [1]})
        meta = A.read_scene()
        plan = dag.plan_job(one, meta, A)
        from patchflow.service.job.partition import fusion_layout, scene_partitions

        parts = scene_partitions(one, meta)
        assert len(parts) == 2 and all(len(p.core) == 4 for p in parts)
        groups, owner = fusion_layout(one, meta, list(meta.ref_views))
        assert sorted(v for g in groups for v in g) == list(range(8))  # each view in one part
        assert plan.part_ids() == [p for p, o in enumerate(owner) if o == 1]

        s1 = run_job(one, progress=False)
        assert s1.state == "done"
        B = JobStore.open(one.output.store)
        mine = {v for p in plan.part_ids() for v in groups[p]}
        assert set(B.fused_parts()) == set(plan.part_ids())
        assert set(B.done_indices("maps", 2)) >= mine
        first = {p: B.marker("fused", p) for p in B.fused_parts()}

        everything = tiny_spec(scene8, tmp_path / "parts.zarr", partition=part)
        s2 = run_job(everything, progress=False)  # same store: `only` is not part of the job hash
        assert s2.state == "done"
        assert {p: B.marker("fused", p) for p in first} == first  # partition 1 kept
        assert sorted(B.fused_parts()) == list(range(len(groups)))
        a, b = _cloud(A), _cloud(B)
        assert len(a) > 0 and a.shape == b.shape
        np.testing.assert_array_equal(a, b)

        bad = tiny_spec(scene8, tmp_path / "bad.zarr", partition={**part, "only": [5]})
        with pytest.raises(PatchflowInputError, match="partition.only names partition 5"):
            run_job(bad, progress=False)
    finally:
        ray.shutdown()
