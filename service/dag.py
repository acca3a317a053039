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
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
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
    "task_deps",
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


def _task_context(label: str) -> dict:
    """Where this task runs (Ray node id) plus the optional fault-testing hooks.

    PATCHFLOW_TASK_PID_DIR: write '<dir>/<label>.pid' with this worker's pid at task start
    (tests kill that worker). PATCHFLOW_TASK_DELAY_S: sleep this long before working (widens
    the window in which a test can interrupt a task). Both unset in normal use.
    """
    import ray

    pid_dir = os.environ.get("PATCHFLOW_TASK_PID_DIR")
    if pid_dir:
        p = Path(pid_dir) / (label.replace("/", "_") + ".pid")
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(str(os.getpid()))
        os.replace(tmp, p)
    delay = float(os.environ.get("PATCHFLOW_TASK_DELAY_S", "0") or 0)
    if delay > 0:
        time.sleep(delay)
    try:
        return {"node_id": ray.get_runtime_context().get_node_id()}
    except Exception:  # noqa: BLE001 - not inside Ray
        return {}


def cancel_marker(store_path: str, run_id: str) -> Path:
    """The file that tells the tasks of run `run_id` to stop: beside the store (tasks can read
    it wherever they can read the store), not inside it (the store holds only Zarr data)."""
    p = Path(store_path)
    return p.with_name(f"{p.name}.cancel-{run_id}")


def request_cancel(store_path: str, run_id: str) -> None:
    """Ask every task of the run that has not started yet to return at once (cooperative
    cancellation; see service.runner for why Ray's own task cancel is not used)."""
    cancel_marker(store_path, run_id).write_text("cancelled\n")


def clear_cancel(store_path: str, run_id: str) -> None:
    cancel_marker(store_path, run_id).unlink(missing_ok=True)


def _cancelled(store_path: str, run_id: str, label: str) -> dict | None:
    """The result of a task that its run cancelled before it started, else None."""
    if cancel_marker(store_path, run_id).exists():
        return {"task": label, "cancelled": True, "skipped": True}
    return None


def _features_task(spec, store_path, view, overwrite, run_id, *deps):
    label = TaskId("features", -1, view).label()
    if (c := _cancelled(store_path, run_id, label)) is not None:
        return c
    extra = _task_context(label)
    return steps.features_step(spec, _open_store(store_path), view, overwrite, run_id=run_id,
                               extra=extra)


def _stage_task(spec, store_path, stage, view, overwrite, run_id, *deps):
    label = TaskId("stage", stage, view).label()
    if (c := _cancelled(store_path, run_id, label)) is not None:
        return c
    extra = _task_context(label)
    return steps.stage_step(spec, _open_store(store_path), stage, view, overwrite, run_id=run_id,
                            extra=extra)


def _fusion_task(spec, store_path, part, views, overwrite, run_id, *deps):
    if (c := _cancelled(store_path, run_id, TaskId("fusion", -1, part).label())) is not None:
        return c
    out = steps.fusion_step(spec, _open_store(store_path), views=list(views), part=int(part),
                            overwrite=overwrite, run_id=run_id)
    return {"step": "fusion", "part": int(part), "views": list(views),
            **(out if isinstance(out, dict) else {})}


def _ply_task(spec, store_path, overwrite, run_id, *deps):
    from service import fusion_step as fs

    if (c := _cancelled(store_path, run_id, TaskId("ply").label())) is not None:
        return c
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
        # max_calls=0 (no limit): a worker runs many tasks, so the learned model and the fused
        # kernel load once per worker process. Ray would default to one task per worker for
        # functions declared with num_gpus; here GPUs are requested per call via .options().
        _REMOTE[name] = ray.remote(max_calls=0)(fn)
    return _REMOTE[name]


def task_deps(plan: JobPlan) -> dict[TaskId, list[TaskId]]:
    """What each task waits for (over all tasks, complete ones included), in submission order.

    features(v): nothing (the scene is imported by the driver first).
    stage(k, v): features of v and its sources (learned scorer); stage(k-1, v); with
        geometric consistency also stage(k-1, j) for every source j of v.
    fusion(p): the finest-stage tasks of its views and of their sources that are computed.
    ply: every fusion part.
    """
    deps: dict[TaskId, list[TaskId]] = {}
    feats = set(plan.feature_views)
    for v in plan.feature_views:
        deps[TaskId("features", -1, v)] = []
    for k, views in enumerate(plan.stage_views):
        for v in views:
            d = [TaskId("features", -1, j) for j in [v] + plan.sources.get(v, []) if j in feats]
            if k > 0:
                d.append(TaskId("stage", k - 1, v))
                if plan.geometric_consistency:
                    d += [TaskId("stage", k - 1, j) for j in plan.sources.get(v, [])]
            deps[TaskId("stage", k, v)] = list(dict.fromkeys(d))
    last = len(plan.stage_views) - 1
    finest = set(plan.stage_views[-1]) if plan.stage_views else set()
    for p, views in enumerate(plan.fusion_groups):
        needed = set(views)
        for v in views:
            needed.update(j for j in plan.sources.get(v, []) if j in finest)
        deps[TaskId("fusion", -1, p)] = [TaskId("stage", last, j) for j in sorted(needed)]
    deps[TaskId("ply")] = [TaskId("fusion", -1, p) for p in range(len(plan.fusion_groups))]
    return deps


def submit_plan(
    plan: JobPlan,
    spec: JobSpec,
    store_path: str,
    *,
    run_id: str,
    overwrite: bool,
    options: dict[str, Any],
) -> dict[Any, TaskId]:
    """Submit every incomplete task; returns {ObjectRef: TaskId}. Call inside ray.init().

    A task gets the refs of its incomplete dependencies as top-level arguments (Ray resolves
    them before it starts); complete dependencies are simply read from the store.
    """
    import ray

    base = {"max_retries": int(options.get("max_retries", 3)), "retry_exceptions": [OSError]}
    image_opts = {**base, "num_cpus": options.get("num_cpus", 1.0),
                  "num_gpus": options.get("num_gpus", 0.0)}
    light_opts = {**base, "num_cpus": min(1.0, float(options.get("num_cpus", 1.0)))}
    spec_ref = ray.put(spec)  # one copy in the object store, resolved per task
    refs: dict[TaskId, Any] = {}
    submitted: dict[Any, TaskId] = {}
    for tid, deps in task_deps(plan).items():
        if tid in plan.complete:
            continue
        dep_refs = [refs[d] for d in deps if d in refs]
        if tid.kind == "features":
            fn, opts, args = "features", image_opts, (tid.index, overwrite, run_id)
        elif tid.kind == "stage":
            fn, opts, args = "stage", image_opts, (tid.stage, tid.index, overwrite, run_id)
        elif tid.kind == "fusion":
            fn, opts = "fusion", light_opts
            args = (tid.index, list(plan.fusion_groups[tid.index]), overwrite, run_id)
        else:
            fn, opts, args = "ply", light_opts, (overwrite, run_id)
        r = _remote(fn).options(name=tid.label(), **opts).remote(spec_ref, store_path, *args,
                                                                   *dep_refs)
        refs[tid] = r
        submitted[r] = tid
    return submitted


def stage_count(spec: JobSpec) -> int:
    return len(spec.patchmatch.scales)


def eta_seconds(done: int, total: int, elapsed: float) -> float:
    """Naive remaining time from the mean rate so far (inf before the first task ends)."""
    if done <= 0:
        return math.inf
    return elapsed / done * max(0, total - done)
