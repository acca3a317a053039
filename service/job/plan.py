"""The job plan: what one job computes, worked out once from its spec and its scene's cameras.

`job_plan(spec, meta)` returns a frozen `JobPlan`: the views each PatchMatch stage computes,
the source views of every view, the finest stage at which each view gets maps, the views each
reference is fused against, the fused parts (groups of reference views) and the scene's
partitions with the parts this run builds. It is a pure function (no store, no Ray, no I/O), so
the DAG (`dag.py`: which tasks exist and what each waits for), the stage step and the fusion
step (`fusion_step.py`: which maps a reference is fused against) read the same plan and
cannot disagree. Which of the planned tasks are already complete in a store is not part of
the plan's computation: the DAG fills in `complete` from the store's done index.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from patchflow.pipeline.fusion import fusion_views
from patchflow.pipeline.options import FusionOptions
from patchflow.pipeline.partition import Partition
from patchflow.service.job.partition import fusion_layout, scene_partitions, selected_partitions
from patchflow.service.job.spec import JobSpec

__all__ = ["TaskId", "JobPlan", "job_plan", "fusion_options", "final_stage"]


@dataclass(frozen=True, order=True)
class TaskId:
    """One task of the graph. kind: features | stage | fusion | ply; index: view or part."""

    kind: str
    stage: int = -1
    index: int = -1

    def label(self) -> str:
        if self.kind == "stage":
            return f"stage{self.stage}/view{self.index}"
        if self.kind in ("features", "fusion"):
            return f"{self.kind}/{self.index}"
        return self.kind


@dataclass(frozen=True)
class JobPlan:
    """All tasks of one job (its lists and dicts are read-only by convention: share, never edit).

    stage_views[k]: sorted views stage k computes; feature_views: views whose features the
    learned scorer needs (empty for ncc); sources[v]: pair sources of every view the job
    touches; fusion_groups[p]: reference views of fused part p over the whole job;
    fusion_sources[ref]: views `ref` is fused against (empty = its pair sources at the finest
    stage); finest_stage[v]: the finest stage at which v gets maps in the whole job;
    fusion_part_ids: parts this run builds (some partitions only), None = every group;
    partitions: the scene's partitions; complete: tasks already complete in the store (set by
    the DAG from the store, empty from `job_plan`).
    """

    feature_views: list[int]
    stage_views: list[list[int]]
    fusion_groups: list[list[int]]
    sources: dict[int, list[int]]
    geometric_consistency: bool
    fusion_sources: dict[int, list[int]] = field(default_factory=dict)
    finest_stage: dict[int, int] = field(default_factory=dict)
    fusion_part_ids: list[int] | None = None
    partitions: tuple[Partition, ...] = ()
    complete: frozenset[TaskId] = frozenset()

    def part_ids(self) -> list[int]:
        """Fused parts this run builds: indices into fusion_groups."""
        if self.fusion_part_ids is None:
            return list(range(len(self.fusion_groups)))
        return list(self.fusion_part_ids)

    def all_tasks(self) -> list[TaskId]:
        out = [TaskId("features", -1, v) for v in self.feature_views]
        for k, views in enumerate(self.stage_views):
            out += [TaskId("stage", k, v) for v in views]
        out += [TaskId("fusion", -1, p) for p in self.part_ids()]
        out.append(TaskId("ply"))
        return out

    def group_name(self, tid: TaskId) -> str:
        """Progress-bar group of a task: 'features', 'stage0'.., 'fusion'."""
        if tid.kind == "stage":
            return f"stage{tid.stage}"
        return "fusion" if tid.kind in ("fusion", "ply") else tid.kind

    def totals(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for t in self.all_tasks():
            out[self.group_name(t)] = out.get(self.group_name(t), 0) + 1
        return out


def final_stage(spec) -> int:
    return len(spec.patchmatch.scales) - 1


def fusion_options(spec: JobSpec) -> FusionOptions:
    """The fusion options of `spec` (a typed field with defaults)."""
    return spec.fusion


def job_plan(spec: JobSpec, meta, fusion_refs: Sequence[int] | None = None) -> JobPlan:
    """The plan of `spec` over the scene `meta` (cameras, pairs, reference views; no store).

    fusion_refs: the reference views whose fusion sources to work out (a fusion task asks for
    its own views only, so a job's fusion costs O(views), not O(views^2)); default every
    reference view of the job. A view's fusion sources do not depend on which others are
    asked for.
    """
    whole = _stage_views(meta, spec)
    finest: dict[int, int] = {}
    for k, views in enumerate(whole):
        for v in views:
            finest[int(v)] = k
    fopts = fusion_options(spec)
    found: dict[int, list[int]] = {}

    def fused_against(r: int) -> list[int]:
        if r not in found:
            found[r] = fusion_views(meta, r, finest, fopts.max_fusion_views, fopts.min_view_overlap)
        return found[r]

    refs = whole[-1] if fusion_refs is None else fusion_refs
    fusion_sources = {int(r): fused_against(int(r)) for r in refs}

    learned = spec.patchmatch.scorer == "learned"
    used: set[int] = set()
    for views in whole:
        for v in views:
            used.add(v)
            used.update(meta.sources(v))
    sources = {v: meta.sources(v) for v in sorted(used)}
    partitions = tuple(scene_partitions(spec, meta))
    groups, owner = fusion_layout(spec, meta, list(whole[-1]), partitions)
    stage_views, part_ids = whole, None
    if spec.partition.only is not None:  # some partitions only: their fused parts and the maps these need
        chosen = set(selected_partitions(spec, list(partitions)))
        part_ids = [p for p, o in enumerate(owner) if o in chosen]
        mine = sorted({v for p in part_ids for v in groups[p]})
        stage_views = _partition_stage_views(spec, meta, whole, mine, finest,
                                             {r: fused_against(r) for r in mine})
        used = {v for views in stage_views for v in views}
        used |= {j for v in used for j in meta.sources(v)}
    return JobPlan(
        feature_views=sorted(used) if learned else [],
        stage_views=stage_views,
        fusion_groups=groups,
        sources=sources,
        geometric_consistency=bool(spec.patchmatch.geometric_consistency),
        fusion_sources=fusion_sources,
        finest_stage=finest,
        fusion_part_ids=part_ids,
        partitions=partitions,
    )


def _stage_views(meta, spec: JobSpec) -> list[list[int]]:
    """Views computed at each stage of the whole job (list over stages of sorted view indices).

    The finest stage computes the reference views. With geometric consistency a stage-k task
    reads the stage-(k-1) maps of all its source views, so stage k-1 covers the closure:
    needed[k-1] = needed[k] + sources of needed[k], less the views that have no source view
    themselves (e.g. a zero-source row of an MVSNet pair.txt): those cannot be reconstructed,
    serve as photometric sources only, and geometric consistency skips them.
    """
    opts = spec.patchmatch
    num_stages = len(opts.scales)
    need: list[set[int]] = [set() for _ in range(num_stages)]
    need[-1] = {int(v) for v in meta.ref_views if meta.sources(int(v))}
    for k in range(num_stages - 1, 0, -1):
        below = set(need[k])
        if opts.geometric_consistency:
            for v in need[k]:
                below.update(j for j in meta.sources(v) if meta.sources(j))
        need[k - 1] = below
    return [sorted(s) for s in need]


def _partition_stage_views(spec: JobSpec, meta, full: list[list[int]], refs: list[int],
                           finest: dict[int, int], fusion_sources: dict[int, list[int]]) -> list[list[int]]:
    """Views each stage computes when only reference views `refs` are fused: the closure (own
    and, with geometric consistency, source maps one stage down) of `refs` at the finest stage
    and of every view they are fused against at that view's finest stage in the whole job.
    Every map is the one the whole job computes (same inputs, same seed)."""
    num = len(full)
    need = [set() for _ in range(num)]
    for r in refs:
        need[num - 1].add(int(r))
        for j in fusion_sources.get(int(r), []):
            need[finest.get(int(j), num - 1)].add(int(j))
    gc = spec.patchmatch.geometric_consistency
    for k in range(num - 1, 0, -1):
        below = set(need[k])
        if gc:
            for v in need[k]:
                below.update(meta.sources(v))
        need[k - 1] |= below
    return [sorted(s & set(full[k])) for k, s in enumerate(need)]
