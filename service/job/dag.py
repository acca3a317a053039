"""Ray wiring of one job: which tasks exist, what each waits for, what it may ask for.

Owns the task graph (features per image, one task per (stage, view), fusion parts, PLY) over the
job plan (`service/job/plan.py`: which views, sources and parts; this module adds which tasks
the store already holds) and its submission with plain `f.remote(*refs)` chaining: a stage-k
task of view i receives the refs of stage k-1 of i and (geometric consistency) of i's sources as
top-level arguments, so Ray starts it as soon as exactly those are done (no barrier between
stages). Refs carry small dicts; arrays go through the store. Complete outputs are found from
their done-markers before submission and get no task. It never computes anything itself (see
service/job/steps.py).

Scale: `WindowedSubmitter` keeps only a window of Ray tasks in flight (4 per task slot), in
topological order, so the driver holds a few dozen refs however many views the job has, and
a dependency that already ended is read from the store instead of passed as a ref. Cheap
(stage, view) tasks (coarse stages of small images) are batched several to one Ray task
(`stage_batch_sizes`) so Ray's per-task cost stays a small share of the work.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from patchflow.pipeline.camera import NETWORK_SCALES, scaled_size
from patchflow.service.job import steps
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.fusion_step import fusion_step, write_ply
from patchflow.service.job.partition import FUSION_GROUP_SIZE  # noqa: F401 - re-exported
from patchflow.service.job.plan import JobPlan, TaskId, job_plan
from patchflow.service.job.spec import JobSpec
from patchflow.storage.store import JobStore, fsspec_for, is_url

# Ray is imported inside the functions that use it: planning and the steps work without Ray,
# and importing this module loads no Ray.

__all__ = [
    "FUSION_GROUP_SIZE",
    "plan_job",
    "task_options",
    "check_resources",
    "task_deps",
    "submit_plan",
    "Unit",
    "plan_units",
    "stage_batch_sizes",
    "WindowedSubmitter",
    "default_window",
]

def plan_job(spec: JobSpec, meta, store, overwrite: bool = False) -> JobPlan:
    """The job plan of `spec` over `meta` (`plan.job_plan`), with the tasks already complete
    in `store` marked (unless overwrite)."""
    plan = job_plan(spec, meta)
    if overwrite:
        return plan
    complete: set[TaskId] = set()
    # One listing of the store's done index per kind and stage (not one read per view).
    if plan.feature_views:
        have = set(plan.feature_views)
        for kind in ("features", "coplanarity"):
            for s_idx in range(len(NETWORK_SCALES)):
                have &= set(store.done_indices(kind, s_idx))
        complete.update(TaskId("features", -1, v) for v in plan.feature_views if v in have)
    for k, views in enumerate(plan.stage_views):
        done = set(store.done_indices("maps", k))
        complete.update(TaskId("stage", k, v) for v in views if v in done)
    parts = set(int(p) for p in store.fused_parts())
    for p in plan.part_ids():
        if p in parts:
            complete.add(TaskId("fusion", -1, p))
    return replace(plan, complete=frozenset(complete))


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


def cancel_marker(store_path: str, run_id: str) -> str:
    """The file that tells the tasks of run `run_id` to stop: beside the store (tasks can read
    it wherever they can read the store, S3 included), not inside it (the store holds only
    Zarr data). A path for a local store, a URL for an object store."""
    if is_url(store_path):
        base, name = str(store_path).rstrip("/").rsplit("/", 1)
        return f"{base}/{name}.cancel-{run_id}"
    p = Path(store_path)
    return str(p.with_name(f"{p.name}.cancel-{run_id}"))


def _marker_fs(marker: str):
    return fsspec_for(marker)[0] if is_url(marker) else None


def request_cancel(store_path: str, run_id: str) -> None:
    """Ask every task of the run that has not started yet to return at once (cooperative
    cancellation; see service.job.runner for why Ray's own task cancel is not used)."""
    m = cancel_marker(store_path, run_id)
    fs = _marker_fs(m)
    if fs is None:
        Path(m).write_text("cancelled\n")
    else:
        fs.pipe_file(m, b"cancelled\n")


def clear_cancel(store_path: str, run_id: str) -> None:
    m = cancel_marker(store_path, run_id)
    fs = _marker_fs(m)
    if fs is None:
        Path(m).unlink(missing_ok=True)
        return
    try:
        fs.rm_file(m)
    except FileNotFoundError:
        pass


def _is_cancelled(store_path: str, run_id: str) -> bool:
    m = cancel_marker(store_path, run_id)
    fs = _marker_fs(m)
    if fs is None:
        return Path(m).exists()
    fs.invalidate_cache(m)
    return bool(fs.exists(m))


def _cancelled(store_path: str, run_id: str, label: str) -> dict | None:
    """The result of a task that its run cancelled before it started, else None."""
    if _is_cancelled(store_path, run_id):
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
    out = fusion_step(spec, _open_store(store_path), views=list(views), part=int(part),
                      overwrite=overwrite, run_id=run_id)
    return {"step": "fusion", "part": int(part), "views": list(views),
            **(out if isinstance(out, dict) else {})}


def _ply_task(spec, store_path, overwrite, run_id, *deps):
    if (c := _cancelled(store_path, run_id, TaskId("ply").label())) is not None:
        return c
    out = write_ply(_open_store(store_path), overwrite=overwrite)
    if not isinstance(out, dict):
        out = {"ply": str(out)}
    return {"step": "ply", **out}


_REMOTE: dict[str, Any] = {}


def _remote(name: str):
    import ray

    if name not in _REMOTE:
        fn = {"features": _features_task, "stage": _stage_task, "fusion": _fusion_task,
              "ply": _ply_task, "stagebatch": _stage_batch_task}[name]
        # max_calls=0 (no limit): a worker runs many tasks, so the learned model and the fused
        # kernel load once per worker process. Ray would default to one task per worker for
        # functions declared with num_gpus; here GPUs are requested per call via .options().
        _REMOTE[name] = ray.remote(max_calls=0)(fn)
    return _REMOTE[name]


def task_deps(plan: JobPlan) -> dict[TaskId, list[TaskId]]:
    """What each task waits for (over all tasks, complete ones included), in submission order.

    features(v): nothing (the scene is imported by the driver first).
    stage(k, v): features of v and its sources (learned scorer); stage(k-1, v); with
        geometric consistency also stage(k-1, j) for every source j of v that stage k-1
        computes (a view with no sources of its own has no maps).
    fusion(p): the finest-stage task of each of its views and of each view they are fused
        against (plan.fusion_sources; without it, their sources computed at the finest stage).
    ply: every fusion part.
    """
    deps: dict[TaskId, list[TaskId]] = {}
    feats = set(plan.feature_views)
    computed = [set(views) for views in plan.stage_views]
    for v in plan.feature_views:
        deps[TaskId("features", -1, v)] = []
    for k, views in enumerate(plan.stage_views):
        for v in views:
            d = [TaskId("features", -1, j) for j in [v] + plan.sources.get(v, []) if j in feats]
            if k > 0:
                d.append(TaskId("stage", k - 1, v))
                if plan.geometric_consistency:  # sources without maps (no sources) are skipped
                    d += [TaskId("stage", k - 1, j) for j in plan.sources.get(v, []) if j in computed[k - 1]]
            deps[TaskId("stage", k, v)] = list(dict.fromkeys(d))
    last = len(plan.stage_views) - 1
    finest = set(plan.stage_views[-1]) if plan.stage_views else set()
    for p in plan.part_ids():
        views = plan.fusion_groups[p]
        needed = set(views)
        if plan.fusion_sources:
            for v in views:
                needed.update(plan.fusion_sources.get(v, []))
            deps[TaskId("fusion", -1, p)] = [TaskId("stage", plan.finest_stage.get(j, last), j)
                                             for j in sorted(needed)]
            continue
        for v in views:
            needed.update(j for j in plan.sources.get(v, []) if j in finest)
        deps[TaskId("fusion", -1, p)] = [TaskId("stage", last, j) for j in sorted(needed)]
    deps[TaskId("ply")] = [TaskId("fusion", -1, p) for p in plan.part_ids()]
    return deps


# ----------------------------------------------------------------------------- submission
BATCH_TARGET_WORK = 400_000
"""Estimated work (map pixels x iterations x (sources + 1)) a stage task should reach before it
stands alone; cheaper (stage, view) tasks of one stage are batched into one Ray task so that
Ray's per-task cost (a few ms: scheduling, argument resolution, result) stays a small share.
Calibrated with benchmarks/large_scene.py (see docs/results.md)."""
MAX_STAGE_BATCH = 16
"""Most (stage, view) tasks run in one batched Ray task (bounds what a retry recomputes)."""
DEFAULT_WINDOW_PER_SLOT = 4
"""Ray tasks kept in flight per task slot of the cluster (slot = CPUs / CPUs per task)."""
MIN_WINDOW = 16


@dataclass(frozen=True)
class Unit:
    """What one Ray task runs: one TaskId, or several stage tasks of one stage (a batch)."""

    tasks: tuple[TaskId, ...]

    @property
    def kind(self) -> str:
        t = self.tasks[0]
        return "stagebatch" if len(self.tasks) > 1 else t.kind

    def label(self) -> str:
        if len(self.tasks) == 1:
            return self.tasks[0].label()
        views = [t.index for t in self.tasks]
        return f"stage{self.tasks[0].stage}/views{views[0]}-{views[-1]}x{len(views)}"


def stage_work(spec: JobSpec, meta, stage: int, view: int) -> float:
    """Estimated work of one (stage, view) task: map pixels x iterations x (sources + 1)."""
    opts = spec.patchmatch
    h, w = (int(x) for x in meta.sizes[view])
    sh, sw = scaled_size(h, w, float(opts.scales[stage]))
    return float(sh * sw) * float(opts.iterations_per_scale[stage]) * (len(meta.sources(view)) + 1)


def stage_batch_sizes(spec: JobSpec, meta, plan: JobPlan,
                      target: float | None = None, slots: float = 1.0) -> list[int]:
    """(stage, view) tasks per Ray task at each stage: 1 when a task is expensive enough, else
    enough of them to reach `target` (default BATCH_TARGET_WORK; at most MAX_STAGE_BATCH).
    Uses the median view of each stage. A batch never holds more than ceil(views / slots)
    tasks, so a stage still spreads over every task slot of the cluster (`slots` = CPUs / CPUs
    per task) instead of running on one node."""
    target = BATCH_TARGET_WORK if target is None else target
    out = []
    for k, views in enumerate(plan.stage_views):
        if not views or target <= 0:
            out.append(1)
            continue
        work = stage_work(spec, meta, k, views[len(views) // 2])
        per_slot = math.ceil(len(views) / max(1.0, float(slots)))
        out.append(int(min(MAX_STAGE_BATCH, per_slot, max(1, math.ceil(target / max(work, 1.0))))))
    return out


def task_slots(options: dict[str, Any], cluster_cpus: float) -> float:
    """How many tasks with `options` the cluster runs at once (CPUs / CPUs per task, >= 1)."""
    return max(1.0, float(cluster_cpus) / max(float(options.get("num_cpus", 1.0)), 1e-3))


def plan_units(plan: JobPlan, batch_sizes: list[int] | None = None) -> list[Unit]:
    """The incomplete tasks of `plan` as Ray units in submission (topological) order.

    Stage tasks of one stage are grouped `batch_sizes[k]` at a time in view order (views of a
    batch are neighbours in the scene's order, so they share sources); a batch never holds
    tasks of two stages, so no batch depends on itself.
    """
    deps = task_deps(plan)
    units: list[Unit] = []
    pending: list[TaskId] = []
    size = 1

    def flush() -> None:
        nonlocal pending
        for i in range(0, len(pending), max(1, size)):
            units.append(Unit(tuple(pending[i:i + max(1, size)])))
        pending = []

    for tid in deps:
        if tid in plan.complete:
            continue
        if tid.kind == "stage":
            b = batch_sizes[tid.stage] if batch_sizes else 1
            if pending and (pending[0].stage != tid.stage or b != size):
                flush()
            size = b
            pending.append(tid)
            continue
        flush()
        units.append(Unit((tid,)))
    flush()
    return units


def _stage_batch_task(spec, store_path, stage, views, overwrite, run_id, *deps):
    """Several (stage, view) tasks in one Ray task, one after the other; a list of results."""
    out = []
    for v in views:
        out.append(_stage_task(spec, store_path, stage, v, overwrite, run_id))
    return out


class WindowedSubmitter:
    """Submits a plan's units to Ray a window at a time, so the driver holds at most `window`
    ObjectRefs (not one per task of a 10 000-view job) and Ray's scheduler queue stays short.

    Units are submitted in topological order; a unit gets as arguments the refs of those of
    its dependencies that are still in flight (Ray starts it when they end), dependencies that
    already ended are read from the store. A unit whose dependency failed is never submitted
    (the driver re-raises that failure first). Call inside ray.init().
    """

    def __init__(self, plan: JobPlan, spec: JobSpec, store_path: str, *, run_id: str,
                 overwrite: bool, options: dict[str, Any], window: int | None = None,
                 batch_sizes: list[int] | None = None):
        import ray

        self.plan = plan
        self.spec_ref = ray.put(spec)  # one copy in the object store, resolved per task
        self.store_path = store_path
        self.run_id = run_id
        self.overwrite = overwrite
        base = {"max_retries": int(options.get("max_retries", 3)), "retry_exceptions": [OSError]}
        self.image_opts = {**base, "num_cpus": options.get("num_cpus", 1.0),
                           "num_gpus": options.get("num_gpus", 0.0)}
        self.light_opts = {**base, "num_cpus": min(1.0, float(options.get("num_cpus", 1.0)))}
        self.units = plan_units(plan, batch_sizes)
        self.deps = task_deps(plan)
        if window is None:
            window = default_window(options)
        self.window = max(1, int(window))
        self.next = 0
        self.in_flight: dict[Any, Unit] = {}
        self.ref_of: dict[TaskId, Any] = {}  # in-flight tasks only
        self.max_in_flight = 0
        self.submitted_units = 0

    @property
    def num_units(self) -> int:
        return len(self.units)

    def done(self) -> bool:
        return self.next >= len(self.units) and not self.in_flight

    def fill(self) -> int:
        """Submit units until the window is full; returns how many were submitted."""
        n = 0
        while self.next < len(self.units) and len(self.in_flight) < self.window:
            self._submit(self.units[self.next])
            self.next += 1
            n += 1
        self.max_in_flight = max(self.max_in_flight, len(self.in_flight))
        return n

    def _submit(self, unit: Unit) -> None:
        members = set(unit.tasks)
        dep_refs: list[Any] = []
        for t in unit.tasks:
            for d in self.deps.get(t, []):
                if d not in members and d in self.ref_of:
                    dep_refs.append(self.ref_of[d])
        dep_refs = list({id(r): r for r in dep_refs}.values())
        t = unit.tasks[0]
        ov, rid = self.overwrite, self.run_id
        if unit.kind == "stagebatch":
            fn, opts = "stagebatch", self.image_opts
            args = (t.stage, [x.index for x in unit.tasks], ov, rid)
        elif t.kind == "features":
            fn, opts, args = "features", self.image_opts, (t.index, ov, rid)
        elif t.kind == "stage":
            fn, opts, args = "stage", self.image_opts, (t.stage, t.index, ov, rid)
        elif t.kind == "fusion":
            fn, opts = "fusion", self.light_opts
            args = (t.index, list(self.plan.fusion_groups[t.index]), ov, rid)
        else:
            fn, opts, args = "ply", self.light_opts, (ov, rid)
        ref = _remote(fn).options(name=unit.label(), **opts).remote(
            self.spec_ref, self.store_path, *args, *dep_refs)
        self.in_flight[ref] = unit
        for x in unit.tasks:
            self.ref_of[x] = ref
        self.submitted_units += 1

    def pending(self) -> list:
        """Refs of the units in flight."""
        return list(self.in_flight)

    def finish(self, ref, result: Any) -> list[tuple[TaskId, Any]]:
        """Forget a finished unit's ref; its (TaskId, result) pairs (one per task of a batch)."""
        unit = self.in_flight.pop(ref)
        for x in unit.tasks:
            self.ref_of.pop(x, None)
        if unit.kind == "stagebatch":
            res = result if isinstance(result, list) else [result] * len(unit.tasks)
            return list(zip(unit.tasks, res))
        return [(unit.tasks[0], result)]


def default_window(options: dict[str, Any], cluster_cpus: float | None = None) -> int:
    """Units in flight: DEFAULT_WINDOW_PER_SLOT per task slot of the cluster, at least
    MIN_WINDOW; PATCHFLOW_TASK_WINDOW overrides."""
    env = os.environ.get("PATCHFLOW_TASK_WINDOW")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise PatchflowInputError(f"PATCHFLOW_TASK_WINDOW must be an integer, got {env!r}",
                                      field="PATCHFLOW_TASK_WINDOW") from None
    if cluster_cpus is None:
        try:
            import ray

            cluster_cpus = float(ray.cluster_resources().get("CPU", 1.0))
        except Exception:  # noqa: BLE001 - not connected
            cluster_cpus = 1.0
    return max(MIN_WINDOW, int(DEFAULT_WINDOW_PER_SLOT * task_slots(options, cluster_cpus)))


def submit_plan(plan: JobPlan, spec: JobSpec, store_path: str, *, run_id: str, overwrite: bool,
                options: dict[str, Any]) -> dict[Any, TaskId]:
    """Submit every incomplete task at once, one Ray task each (no window, no batching);
    returns {ObjectRef: TaskId}. Small jobs and tests; `run_job` uses WindowedSubmitter."""
    sub = WindowedSubmitter(plan, spec, store_path, run_id=run_id, overwrite=overwrite,
                            options=options, window=10**9)
    sub.fill()
    return {r: u.tasks[0] for r, u in sub.in_flight.items()}


def stage_count(spec: JobSpec) -> int:
    return len(spec.patchmatch.scales)


def eta_seconds(done: int, total: int, elapsed: float) -> float:
    """Naive remaining time from the mean rate so far (inf before the first task ends)."""
    if done <= 0:
        return math.inf
    return elapsed / done * max(0, total - done)
