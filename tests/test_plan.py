"""The job plan (service/job/plan.py): a pure function of the spec and the scene's cameras.

Hand-checked stage closures on a small ring of cameras, the zero-source rule, the fusion
sources a fusion task plans for its own references, and the plan of a job that reconstructs
one partition (a subset of the whole job's maps, closed under what its tasks read)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from patchflow.pipeline.camera import look_at
from patchflow.pipeline.types import SceneMeta
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.plan import JobPlan, TaskId, job_plan
from patchflow.service.job.spec import spec_from_dict


def ring_meta(n: int, refs: list[int] | None = None, no_sources: tuple[int, ...] = ()) -> SceneMeta:
    """n cameras on a ring looking at the origin; view i's sources are i+1 and i-1."""
    T = np.stack([look_at(np.array([10 * np.cos(a), 10 * np.sin(a), 2.0]), np.zeros(3))
                  for a in 2 * np.pi * np.arange(n) / n])
    pairs = np.stack([(np.arange(n) + 1) % n, (np.arange(n) - 1) % n], axis=1).astype(np.int64)
    for v in no_sources:
        pairs[v] = -1
    H, W = 32, 48
    K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    return SceneMeta(
        names=[f"{i:03d}.png" for i in range(n)], K=np.repeat(K[None], n, 0), cam_T_world=T,
        sizes=np.tile([H, W], (n, 1)), original_sizes=np.tile([H, W], (n, 1)),
        depth_ranges=np.tile([5.0, 15.0], (n, 1)), pairs=pairs, pair_scores=np.ones(pairs.shape),
        ref_views=list(range(n)) if refs is None else refs)


def make_spec(tmp_path, **over):
    d = {"name": "plan", "scene": {"type": "colmap", "path": str(tmp_path / "scene")},
         "patchmatch": {"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [2, 1, 1], "scorer": "ncc"},
         "output": {"store": str(tmp_path / "job.zarr")}}
    for k, v in over.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) and isinstance(d.get(k), dict) else v
    return spec_from_dict(d, source="<test>")


def test_stage_closure_finest_stage_and_sources(tmp_path):
    meta = ring_meta(8, refs=[0])
    plan = job_plan(make_spec(tmp_path, patchmatch={"geometric_consistency": True}), meta)
    # the finest stage computes the reference; each coarser stage adds the sources' maps
    assert plan.stage_views == [[0, 1, 2, 6, 7], [0, 1, 7], [0]]
    assert plan.finest_stage == {0: 2, 1: 1, 7: 1, 2: 0, 6: 0}
    assert sorted(plan.sources) == [0, 1, 2, 3, 5, 6, 7]  # every view computed or read
    assert plan.sources[2] == [3, 1]
    assert plan.feature_views == [] and plan.geometric_consistency
    assert plan.fusion_groups == [[0]] and plan.part_ids() == [0] and plan.fusion_part_ids is None
    assert plan.fusion_sources[0][:2] == [1, 7]  # its pair sources first (they have maps)
    assert set(plan.fusion_sources[0]) <= set(plan.finest_stage)
    assert plan.complete == frozenset()
    assert plan.totals() == {"stage0": 5, "stage1": 3, "stage2": 1, "fusion": 2}


def test_without_geometric_consistency_every_stage_is_the_references(tmp_path):
    meta = ring_meta(8, refs=[0, 3])
    plan = job_plan(make_spec(tmp_path, patchmatch={"geometric_consistency": False}), meta)
    assert plan.stage_views == [[0, 3]] * 3
    assert plan.finest_stage == {0: 2, 3: 2}


def test_learned_scorer_needs_features_of_every_view_it_reads(tmp_path):
    meta = ring_meta(8, refs=[0])
    plan = job_plan(make_spec(tmp_path, patchmatch={"scorer": "learned", "geometric_consistency": True}), meta)
    assert plan.feature_views == [0, 1, 2, 3, 5, 6, 7]
    assert TaskId("features", -1, 3) in plan.all_tasks()


def test_view_without_sources_is_a_source_only(tmp_path):
    meta = ring_meta(8, refs=[0, 1], no_sources=(1,))
    plan = job_plan(make_spec(tmp_path, patchmatch={"geometric_consistency": True}), meta)
    assert plan.stage_views == [[0, 6, 7], [0, 7], [0]]
    assert 1 not in plan.finest_stage and plan.sources[1] == []


def test_a_fusion_task_plans_its_own_references_as_the_whole_job_does(tmp_path):
    spec = make_spec(tmp_path, patchmatch={"geometric_consistency": True})
    meta = ring_meta(12)
    whole = job_plan(spec, meta)
    part = job_plan(spec, meta, fusion_refs=[4, 5])
    assert part.fusion_sources == {4: whole.fusion_sources[4], 5: whole.fusion_sources[5]}
    assert part.finest_stage == whole.finest_stage and part.stage_views == whole.stage_views
    assert job_plan(spec, meta) == whole  # pure: same inputs, same plan


def test_plan_is_frozen(tmp_path):
    plan = job_plan(make_spec(tmp_path), ring_meta(6))
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.stage_views = []  # type: ignore[misc]
    assert isinstance(plan, JobPlan)


def test_one_partition_plans_a_closed_subset_of_the_whole_job(tmp_path):
    meta = ring_meta(24)
    gc = {"geometric_consistency": True}
    whole = job_plan(make_spec(tmp_path, patchmatch=gc, partition={"max_views": 6, "overlap_rings": 1}), meta)
    one = job_plan(make_spec(tmp_path, patchmatch=gc, partition={"max_views": 6, "overlap_rings": 1, "only": [1]}), meta)
    assert len(whole.partitions) == len(one.partitions) == 4
    assert one.fusion_groups == whole.fusion_groups  # part numbers are the whole job's
    core = set(one.partitions[1].core)
    mine = [v for p in one.part_ids() for v in one.fusion_groups[p]]
    assert one.part_ids() and sorted(mine) == sorted(core)
    refs = [v for g in whole.fusion_groups for v in g]
    assert sorted(refs) == list(range(24))  # every reference in exactly one fused part
    for k in range(3):
        assert set(one.stage_views[k]) <= set(whole.stage_views[k])
    assert len(one.stage_views[-1]) < len(whole.stage_views[-1])
    assert set(mine) <= set(one.stage_views[-1])
    for k in range(1, 3):  # what a planned stage task reads one stage down is planned too
        for v in one.stage_views[k]:
            assert v in one.stage_views[k - 1]
            assert {j for j in one.sources[v] if j in whole.stage_views[k - 1]} <= set(one.stage_views[k - 1])
    for r in mine:  # the maps fusion reads, at each view's finest stage
        for j in one.fusion_sources[r]:
            assert j in one.stage_views[one.finest_stage[j]]


def test_unknown_partition_is_an_input_error(tmp_path):
    spec = make_spec(tmp_path, partition={"max_views": 6, "only": [9]})
    with pytest.raises(PatchflowInputError, match="partition.only names partition 9"):
        job_plan(spec, ring_meta(24))
