"""Ray wiring of one job: which tasks exist, what each waits for, what it may ask for.

Owns the task graph (features per image, one task per (stage, view), fusion parts, PLY) and
its submission with plain `f.remote(*refs)` chaining: a stage-k task of view i receives the
refs of stage k-1 of i and (geometric consistency) of i's sources as top-level arguments, so
Ray starts it as soon as exactly those are done (no barrier between stages). Refs carry
small dicts; arrays go through the store. Complete outputs are found from their done-markers
before submission and get no task. It never computes anything itself (see service/steps.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from service import steps
from service.errors import PatchflowInputError
from service.spec import JobSpec

__all__ = [
    "TaskId",
    "JobPlan",
    "FUSION_GROUP_SIZE",
    "plan_job",
    "task_options",
    "check_resources",
    "submit_plan",
]

FUSION_GROUP_SIZE = 4
"""Reference views fused per fusion task (fixed, so a restarted job finds the same parts)."""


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


@dataclass
class JobPlan:
    """All tasks of one job and which of them are already complete in the store."""

    feature_views: list[int]
    stage_views: list[list[int]]
    fusion_groups: list[list[int]]
    sources: dict[int, list[int]]
    geometric_consistency: bool
    complete: set[TaskId] = field(default_factory=set)

    def all_tasks(self) -> list[TaskId]:
        out = [TaskId("features", -1, v) for v in self.feature_views]
        for k, views in enumerate(self.stage_views):
            out += [TaskId("stage", k, v) for v in views]
        out += [TaskId("fusion", -1, p) for p in range(len(self.fusion_groups))]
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


def plan_job(spec: JobSpec, meta, store, overwrite: bool = False) -> JobPlan:
    """The task graph of `spec` over `meta`, with complete outputs marked (unless overwrite)."""
    stage_views = steps.needed_views(meta, spec)
    learned = spec.patchmatch.scorer == "learned"
    used: set[int] = set()
    for views in stage_views:
        for v in views:
            used.add(v)
            used.update(meta.sources(v))
    feature_views = sorted(used) if learned else []
    refs = list(stage_views[-1])
    groups = [refs[i:i + FUSION_GROUP_SIZE] for i in range(0, len(refs), FUSION_GROUP_SIZE)]
    plan = JobPlan(
        feature_views=feature_views,
        stage_views=stage_views,
        fusion_groups=groups,
        sources={v: meta.sources(v) for v in sorted(used)},
        geometric_consistency=bool(spec.patchmatch.geometric_consistency),
    )
    if overwrite:
        return plan
    for v in feature_views:
        if store.features_done(v):
            plan.complete.add(TaskId("features", -1, v))
    for k, views in enumerate(stage_views):
        for v in views:
            if store.maps_done(k, v):
                plan.complete.add(TaskId("stage", k, v))
    parts = set(int(p) for p in store.fused_parts())
    for p in range(len(groups)):
        if p in parts:
            plan.complete.add(TaskId("fusion", -1, p))
    return plan


# ----------------------------------------------------------------------------- resources
def task_options(spec: JobSpec, cluster_resources: dict[str, float]) -> dict[str, Any]:
    """Ray options of image tasks (features, stages) from the spec's compute section.

    Local mode uses one CPU per task and, when the machine has GPUs, shares them between as
    many tasks as there are CPUs. Cluster mode takes the spec's numbers as they are.
    """
    c = spec.compute
    if c.mode == "ray":
        return {
            "num_cpus": float(c.num_cpus_per_task),
            "num_gpus": float(c.num_gpus_per_task),
            "max_retries": int(c.max_retries),
        }
    gpus = float(cluster_resources.get("GPU", 0.0))
    cpus = max(1.0, float(cluster_resources.get("CPU", 1.0)))
    return {
        "num_cpus": 1.0,
        "num_gpus": min(1.0, gpus / cpus) if gpus > 0 else 0.0,
        "max_retries": 3,
    }


def check_resources(opts: dict[str, Any], nodes: list[dict]) -> None:
    """Fail clearly when no alive node can ever run an image task (Ray would wait forever).

    nodes: `ray.nodes()` entries (need 'Alive' and 'Resources').
    """
    alive = [n for n in nodes if n.get("Alive", True)]
    need_gpu = float(opts.get("num_gpus", 0.0))
    need_cpu = float(opts.get("num_cpus", 1.0))
    max_gpu = max((float(n.get("Resources", {}).get("GPU", 0.0)) for n in alive), default=0.0)
    max_cpu = max((float(n.get("Resources", {}).get("CPU", 0.0)) for n in alive), default=0.0)
    if need_gpu > 0 and max_gpu < need_gpu:
        raise PatchflowInputError(
            f"each task asks for {need_gpu:g} GPU but no node of the Ray cluster has that many "
            f"(largest: {max_gpu:g} GPU); set compute.num_gpus_per_task to 0 for a CPU cluster",
            field="compute.num_gpus_per_task",
        )
    if max_cpu < need_cpu:
        raise PatchflowInputError(
            f"each task asks for {need_cpu:g} CPU but the largest node of the Ray cluster has "
            f"{max_cpu:g}",
            field="compute.num_cpus_per_task",
        )


# ----------------------------------------------------------------------------- Ray tasks
def _open_store(path: str):
    from storage.store import JobStore

    return JobStore.open(path)


def _features_task(spec, store_path, view, overwrite, run_id, *deps):
    return steps.features_step(spec, _open_store(store_path), view, overwrite, run_id=run_id)


def _stage_task(spec, store_path, stage, view, overwrite, run_id, *deps):
    return steps.stage_step(spec, _open_store(store_path), stage, view, overwrite, run_id=run_id)


def _fusion_task(spec, store_path, part, views, overwrite, run_id, *deps):
    out = steps.fusion_step(spec, _open_store(store_path), part, views, overwrite=overwrite)
    return {"step": "fusion", "part": int(part), "views": list(views),
            **(out if isinstance(out, dict) else {})}


def _ply_task(spec, store_path, overwrite, run_id, *deps):
    from service import fusion_step as fs

    out = fs.write_ply(spec, _open_store(store_path), overwrite=overwrite)
    if not isinstance(out, dict):
        out = {"ply": str(out)}
    return {"step": "ply", **out}


_REMOTE: dict[str, Any] = {}


def _remote(name: str):
    import ray

    if name not in _REMOTE:
        fn = {"features": _features_task, "stage": _stage_task, "fusion": _fusion_task,
              "ply": _ply_task}[name]
        _REMOTE[name] = ray.remote(fn)
    return _REMOTE[name]


def submit_plan(
    plan: JobPlan,
    spec: JobSpec,
    store_path: str,
    *,
    run_id: str,
    overwrite: bool,
    options: dict[str, Any],
) -> dict[Any, TaskId]:
    """Submit every incomplete task; returns {ObjectRef: TaskId}. Call inside ray.init()."""
    import ray

    base = {"max_retries": int(options.get("max_retries", 3)), "retry_exceptions": [OSError]}
    image_opts = {**base, "num_cpus": options.get("num_cpus", 1.0),
                  "num_gpus": options.get("num_gpus", 0.0)}
    light_opts = {**base, "num_cpus": min(1.0, float(options.get("num_cpus", 1.0)))}
    spec_ref = ray.put(spec)  # one copy in the object store, resolved per task
    refs: dict[TaskId, Any] = {}
    submitted: dict[Any, TaskId] = {}

    def dep(tid: TaskId) -> list:
        r = refs.get(tid)
        return [] if r is None else [r]

    def go(tid: TaskId, fn: str, opts: dict, args: tuple, deps: list) -> None:
        if tid in plan.complete:
            return
        r = _remote(fn).options(name=tid.label(), **opts).remote(spec_ref, store_path, *args, *deps)
        refs[tid] = r
        submitted[r] = tid

    for v in plan.feature_views:
        go(TaskId("features", -1, v), "features", image_opts, (v, overwrite, run_id), [])
    for k, views in enumerate(plan.stage_views):
        for v in views:
            deps: list = []
            for j in [v] + plan.sources.get(v, []):
                deps += dep(TaskId("features", -1, j))
            if k > 0:
                deps += dep(TaskId("stage", k - 1, v))
                if plan.geometric_consistency:
                    for j in plan.sources.get(v, []):
                        deps += dep(TaskId("stage", k - 1, j))
            go(TaskId("stage", k, v), "stage", image_opts, (k, v, overwrite, run_id), deps)
    last = len(plan.stage_views) - 1
    finest = set(plan.stage_views[-1]) if plan.stage_views else set()
    fusion_refs: list = []
    for p, views in enumerate(plan.fusion_groups):
        deps = []
        needed = set(views)
        for v in views:
            needed.update(j for j in plan.sources.get(v, []) if j in finest)
        for j in sorted(needed):
            deps += dep(TaskId("stage", last, j))
        tid = TaskId("fusion", -1, p)
        go(tid, "fusion", light_opts, (p, list(views), overwrite, run_id), deps)
        fusion_refs += dep(tid)
    go(TaskId("ply"), "ply", light_opts, (overwrite, run_id), fusion_refs)
    return submitted


def stage_count(spec: JobSpec) -> int:
    return len(spec.patchmatch.scales)


def eta_seconds(done: int, total: int, elapsed: float) -> float:
    """Naive remaining time from the mean rate so far (inf before the first task ends)."""
    if done <= 0:
        return math.inf
    return elapsed / done * max(0, total - done)
