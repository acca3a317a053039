"""Driver of one job: connect to Ray, import the scene, submit the task graph, follow it.

`run_job` is what `patchflow run`, `patchflow demo` and the REST API (service/server/api.py) call; it
returns a `RunResult` whether the job finished or was cancelled (`to_summary()` is the dict
`patchflow run --json` prints and the REST API stores).
Local mode starts an in-process Ray instance (no dashboard) whose session files (sockets,
logs) live in a private temp dir (`service.cluster.local_ray_temp_dir`: /tmp/pfr*, or under
$PATCHFLOW_RAY_TMPDIR), never Ray's shared /tmp/ray, removed when the run ends (a driver that
dies leaves it for its logs); cluster mode connects to an address. The driver alone sets the store's state attribute (running / done / failed /
cancelled); tasks only write their own arrays. A job stopped from outside ends 'cancelled'
like one whose cancel_event is set: SIGTERM (what `patchflow cancel`, i.e. Ray's job stop,
sends; Ray's driver turns it into SystemExit) and Ctrl-C. Progress is one tqdm bar per stage,
updated as tasks finish. One job at a time writes a store: the driver holds the store's writer
lease (storage/lease.py) from before the store is touched until the end of the run.
"""
from __future__ import annotations

import logging
import os
import shutil
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

from tqdm import tqdm

from patchflow.pipeline import networks
from patchflow.service import cluster
from patchflow.service.job import dag, steps
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.fusion_step import cloud_warnings, write_ply
from patchflow.service.job.mesh_step import mesh_step
from patchflow.service.job.plan import JobPlan
from patchflow.service.job.spec import JobSpec, LocalCompute, spec_hash
from patchflow.storage.lease import StoreLease
from patchflow.storage.store import JobStore

# Ray is imported inside the functions that use it: planning and the steps work without Ray,
# and importing this module loads no Ray.

log = logging.getLogger(__name__)

__all__ = ["run_job", "RunResult", "JobCancelled", "open_or_create_store"]

_INIT_LOCK = threading.Lock()


class JobCancelled(Exception):
    """Raised inside the driver loop when `cancel_event` is set (caught by run_job)."""


def open_or_create_store(spec: JobSpec):
    """The job's store, created on first use (StoreMismatchError when it holds another job)."""
    return JobStore.create(spec.output.store, spec.model_dump_json(), spec_hash=spec_hash(spec))


def _ray_init(spec: JobSpec, address: str | None) -> tuple[bool, str | None]:
    """Connect to Ray. Returns (whether this call started the connection and must stop it,
    the private temp dir of a local Ray it started, to remove after shutdown, or None)."""
    import ray

    from patchflow.service.cluster import local_ray_temp_dir

    with _INIT_LOCK:
        if ray.is_initialized():
            return False, None
        kwargs: dict[str, Any] = dict(
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=True,
        )
        if address is None and spec.compute.mode == "ray":
            address = spec.compute.address
        if address is None or address == "local":
            local_cpus = spec.compute.num_cpus if isinstance(spec.compute, LocalCompute) else None
            num_cpus = local_cpus or os.cpu_count() or 1
            temp_dir = local_ray_temp_dir()  # not /tmp/ray, where another Ray may live
            try:
                ray.init(address="local", num_cpus=int(num_cpus), _temp_dir=temp_dir, **kwargs)
            except BaseException:
                shutil.rmtree(temp_dir, ignore_errors=True)
                raise
            log.info("local Ray session files in %s (removed at the end of the run)", temp_dir)
            return True, temp_dir
        kwargs.pop("include_dashboard")
        ray.init(address=address, **kwargs)
        return True, None


class _Progress:
    """One tqdm bar per group (features, stage0.., fusion) on a terminal; on a pipe or log
    file one line per quarter of each group instead; nothing when disabled."""

    def __init__(self, totals: dict[str, int], skipped: dict[str, int], enabled: bool):
        self.bars: dict[str, Any] = {}
        self.totals = dict(totals)
        self.done = {k: skipped.get(k, 0) for k in totals}
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()
        if not self.tty:
            return
        for pos, (name, total) in enumerate(totals.items()):
            bar = tqdm(total=total, desc=f"{name:>8}", unit="task", position=pos, leave=True,
                       dynamic_ncols=True)
            bar.update(skipped.get(name, 0))
            self.bars[name] = bar

    def update(self, name: str) -> None:
        if name not in self.done:
            return
        self.done[name] += 1
        bar = self.bars.get(name)
        if bar is not None:
            bar.update(1)
        elif self.enabled:
            n, total = self.done[name], self.totals[name]
            if n == total or n * 4 // total != (n - 1) * 4 // total:
                print(f"{name}: {n}/{total} tasks done ({time.perf_counter() - self.t0:.1f} s)",
                      file=sys.stderr, flush=True)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


@dataclass(frozen=True)
class RunResult:
    """What `run_job` returns, for a finished and for a cancelled run alike.

    state: 'done' or 'cancelled' (a failed run raises instead). timings: seconds per group
    (when its last task ended, from the start of the task graph), 'import' and 'total', and
    task-seconds summed over the tasks this run computed (concurrent tasks add up):
    'engine_task_seconds' (inside run_stage and feature extraction) and 'stage_task_seconds'
    (those tasks end to end, store reads and writes included).
    computed / skipped / counts: tasks per group. ray: units, window and max_in_flight of the
    windowed submission (empty when no task ran in Ray). warnings: a fused cloud with no
    points or under 1 % of the reconstructed pixels, with the likely reason. A cancelled run
    reports only state, name, run_id, store and its total time (mesh, num_views, ref_views
    are None, the counts empty).
    """

    state: str
    name: str
    run_id: str
    store: str
    ply: str | None = None
    mesh: str | None = None
    num_views: int | None = None
    ref_views: list[int] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    computed: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    ray: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.state == "done"

    def to_summary(self) -> dict:
        """The summary dict `patchflow run --json` prints and the REST API stores (a cancelled
        run's has no mesh, num_views, ref_views or ray keys)."""
        head = {"state": self.state, "name": self.name, "run_id": self.run_id, "store": self.store,
                "ply": self.ply}
        counts = {"computed": dict(self.computed), "skipped": dict(self.skipped), "counts": dict(self.counts)}
        if self.state == "cancelled":
            return {**head, "timings": dict(self.timings), **counts, "warnings": list(self.warnings)}
        return {**head, "mesh": self.mesh, "num_views": self.num_views, "ref_views": list(self.ref_views or ()),
                "timings": dict(self.timings), **counts, "ray": dict(self.ray), "warnings": list(self.warnings)}


class _RayLifetime:
    """Ray connection of one run: started on first need, shut down at the end only when this
    run started it (a connection found open is reused and left open)."""

    def __init__(self, spec: JobSpec, address: str | None):
        self.spec = spec
        self.address = address
        self.started = False
        self.temp_dir: str | None = None  # a local Ray's own session folder

    def connect(self) -> None:
        started, temp_dir = _ray_init(self.spec, self.address)
        self.started = started or self.started
        self.temp_dir = temp_dir or self.temp_dir

    def close(self) -> None:
        if self.started:
            import ray

            ray.shutdown()
            self.started = False
        if self.temp_dir:
            shutil.rmtree(self.temp_dir, ignore_errors=True)
            self.temp_dir = None


class _Tally:
    """Progress of the task graph: tasks done, computed and skipped per group, when each
    group's last task ended, the PLY task's result; forwards each finished task to on_event."""

    def __init__(self, plan: JobPlan, on_event: Callable[[dict], None] | None):
        self.plan = plan
        self.totals = plan.totals()
        self.skipped: dict[str, int] = {}
        for tid in plan.complete:
            g = plan.group_name(tid)
            self.skipped[g] = self.skipped.get(g, 0) + 1
        self.done = dict(self.skipped)
        self.computed: dict[str, int] = {}
        self.group_end: dict[str, float] = {}
        self.ply: dict | None = None
        self.on_event = on_event
        self.t_graph = time.perf_counter()
        self.units: dict[str, int] = {}
        self.engine_seconds = 0.0  # run_stage / feature extraction inside the tasks, summed
        self.task_seconds = 0.0  # the same tasks end to end (store reads and writes included)

    def finished(self, tid: dag.TaskId, res: Any, bars: _Progress) -> None:
        g = self.plan.group_name(tid)
        self.group_end[g] = time.perf_counter()
        self.done[g] = self.done.get(g, 0) + 1
        if isinstance(res, dict) and (res.get("skipped") or res.get("computed") is False):
            self.skipped[g] = self.skipped.get(g, 0) + 1
        else:
            self.computed[g] = self.computed.get(g, 0) + 1
            if isinstance(res, dict):
                self.engine_seconds += float(res.get("engine_seconds", 0.0))
                self.task_seconds += float(res.get("task_seconds", 0.0))
        if tid.kind == "ply":
            self.ply = res
        bars.update(g)
        if self.on_event is not None:
            self.on_event({"task": tid.label(), "group": g, "done": self.done[g],
                           "total": self.totals.get(g, 0)})


def run_job(
    spec: JobSpec,
    *,
    address: str | None = None,
    progress: bool = True,
    cancel_event: threading.Event | None = None,
    overwrite: bool = False,
    on_event: Callable[[dict], None] | None = None,
    on_plan: Callable[[dict], None] | None = None,
    job_id: str | None = None,
) -> RunResult:
    """Run `spec` to completion (or until cancelled) and return its RunResult.

    address: None = the spec's compute mode (local: in-process Ray; ray: its address);
        'local' forces local mode; anything else is a Ray address ('auto', 'ray://h:10001').
    progress: show progress on stderr (tqdm bars on a terminal, lines otherwise).
    cancel_event: when set, tasks not yet started skip their work (a marker beside the store,
        `dag.request_cancel`), running ones finish their step, and the result is 'cancelled'.
    overwrite: recompute outputs that are already complete.
    on_event: called with {'task', 'group', 'done', 'total'} after each finished task (the
        REST API uses it for per-stage progress).
    on_plan: called once the scene is imported and the task graph planned, before Ray starts
        any task, with {'counts': tasks per group, 'skipped': complete ones per group} (the
        REST API shows them while the job is 'starting').
    job_id: who holds the store's writer lease (storage/lease.py) while the job runs: the
        REST job id; default the Ray submission id of a submitted job, else 'run-<run_id>'.

    The writer lease is taken before the store is created or touched and released at the
    end, whatever the outcome; StoreLeaseError (a StoreError) when another job holds it, and
    when this job loses it while running (the job then stops, its state 'failed').
    Raises PatchflowInputError for bad input; task failures re-raise the task's exception
    after setting the store state to 'failed'.
    """
    t_start = time.perf_counter()
    run_id = uuid.uuid4().hex[:12]
    lease = _take_lease(spec, job_id or cluster.ray_submission_id() or f"run-{run_id}")
    try:
        store = open_or_create_store(spec)
        store.set_state("running")
    except BaseException:
        lease.release()
        raise
    ray_life = _RayLifetime(spec, address)
    state = "failed"
    try:
        t0 = time.perf_counter()
        imported = steps.import_step(spec, store, overwrite=overwrite)
        t_import = time.perf_counter() - t0
        meta, plan = _plan(spec, store, overwrite)
        tally = _Tally(plan, on_event)
        if on_plan is not None:
            on_plan({"counts": dict(tally.totals), "skipped": dict(tally.skipped)})
        _run_graph(spec, store, meta, plan, tally, ray_life, run_id=run_id, progress=progress,
                   cancel_event=cancel_event, overwrite=overwrite, lease=lease)
        mesh = _mesh(spec, store, tally, overwrite)
        lease.check(verify=True)  # a job that lost its store must not report it done
        state = "done"
        return _done_result(spec, store, run_id, imported, plan, tally, mesh, t_import, t_start)
    except JobCancelled:
        state = "cancelled"
        return RunResult(state=state, name=spec.name, run_id=run_id, store=str(spec.output.store),
                         timings={"total": round(time.perf_counter() - t_start, 3)})
    except (SystemExit, KeyboardInterrupt):
        state = "cancelled"  # stopped from outside (SIGTERM, Ctrl-C): not a failure of the job
        raise
    finally:
        if not lease.lost.is_set():  # a lost store belongs to its new writer
            _set_state(store, state)
        ray_life.close()
        lease.release()


def _take_lease(spec: JobSpec, job_id: str) -> StoreLease:
    """The store's writer lease for this job, held (heartbeat running) until released."""
    return StoreLease(spec.output.store, job_id).acquire()


def _plan(spec: JobSpec, store, overwrite: bool):
    """(scene meta, task plan) of an imported job; refuses a job without reference views or
    without the learned scorer's weights before any task starts."""
    meta = store.read_scene()
    _check_weights(spec)
    if not meta.ref_views:
        raise PatchflowInputError("the job has no reference views to reconstruct", field="ref_views")
    return meta, dag.plan_job(spec, meta, store, overwrite=overwrite)


def _run_graph(spec: JobSpec, store, meta, plan: JobPlan, tally: _Tally, ray_life: _RayLifetime, *,
               run_id: str, progress: bool, cancel_event: threading.Event | None, overwrite: bool,
               lease: StoreLease) -> None:
    """Run every task of `plan` not yet complete in Ray (windowed submission), or, when all
    are complete, only (re)write a stale PLY in the driver."""
    import ray

    todo = [t for t in plan.all_tasks() if t not in plan.complete and t.kind != "ply"]
    if not todo:
        # Everything is complete: no Ray needed, only (re)write the PLY if it is stale.
        bars = _Progress(tally.totals, tally.skipped, False)
        tally.finished(dag.TaskId("ply"), write_ply(store, overwrite=overwrite), bars)
        return
    if cancel_event is not None and cancel_event.is_set():
        raise JobCancelled()  # before any task exists: nothing to cancel in Ray
    ray_life.connect()
    resources = ray.cluster_resources()
    opts = dag.task_options(spec, resources)
    dag.check_resources(opts, ray.nodes())
    tally.t_graph = time.perf_counter()
    slots = dag.task_slots(opts, resources.get("CPU", 1.0))
    store_path = str(spec.output.store)
    sub = dag.WindowedSubmitter(
        plan, spec, store_path, run_id=run_id, overwrite=overwrite, options=opts,
        batch_sizes=dag.stage_batch_sizes(spec, meta, plan, slots=slots))
    log.info("job %s run %s: %d tasks in %d Ray units (window %d), %d complete",
             spec.name, run_id, len(todo) + 1, sub.num_units, sub.window, len(plan.complete))
    bars = _Progress(tally.totals, tally.skipped, progress)
    drained = True
    try:
        _follow(sub, tally, bars, cancel_event, lease)
        tally.units.update(units=sub.num_units, window=sub.window, max_in_flight=sub.max_in_flight)
    except BaseException as exc:
        drained = _stop_tasks(exc, store, sub, run_id, interrupted=isinstance(exc, KeyboardInterrupt) and ray_life.started)
        raise
    finally:
        bars.close()
        if drained:
            dag.clear_cancel(store_path, run_id)


def _follow(sub: dag.WindowedSubmitter, tally: _Tally, bars: _Progress,
            cancel_event: threading.Event | None, lease: StoreLease) -> None:
    """Keep the submission window full and collect results until every unit has ended;
    JobCancelled as soon as the cancel event is set, StoreLeaseError once the lease is lost."""
    import ray

    while not sub.done():
        if cancel_event is not None and cancel_event.is_set():
            raise JobCancelled()
        lease.check()
        sub.fill()
        pending = sub.pending()
        ready, _ = ray.wait(pending, num_returns=1, timeout=0.25)
        if ready:  # collect everything else that is ready too, without waiting
            more, _ = ray.wait(pending, num_returns=len(pending), timeout=0)
            ready = list({r: None for r in list(ready) + list(more)})
        for r in ready:
            for tid, res in sub.finish(r, _get(r)):  # _get re-raises task errors
                tally.finished(tid, res, bars)


def _stop_tasks(exc: BaseException, store, sub: dag.WindowedSubmitter, run_id: str, interrupted: bool) -> bool:
    """After the driver loop ended by `exc`: stop the run's tasks cooperatively; returns False
    when some were still running after DRAIN_TIMEOUT_S (their cancel marker then stays).

    A marker beside the store makes every task that has not started return at once, and the
    running ones finish their step; then wait for all of them (units not yet submitted never
    are). Ray's own ray.cancel is not used: cancelling tasks that are completing at that moment
    trips a check in Ray's driver ("Tried to complete task that was not pending", seen in CI
    with Ray 2.60), which kills the whole driver process. Tasks that finish mark their arrays
    done as usual (kept for a rerun); one killed half-way (Ctrl-C in local mode: shutdown stops
    the workers, `interrupted`) leaves its arrays without a done-marker, so nothing is mistaken
    for a result.
    """
    if isinstance(exc, _STOPS):
        # Record it now: Ray's job stop SIGKILLs the driver a few seconds after its SIGTERM,
        # possibly before the drain below has ended.
        _set_state(store, "cancelled")
    dag.request_cancel(sub.store_path, run_id)
    return interrupted or _drain(sub.pending(), DRAIN_TIMEOUT_S)


def _mesh(spec: JobSpec, store, tally: _Tally, overwrite: bool) -> dict | None:
    """The job's closing mesh (service/job/mesh_step.py, in the driver) when spec.mesh.enabled."""
    if not spec.mesh.enabled:
        return None
    t_mesh = time.perf_counter()
    res = mesh_step(store, spec.mesh, overwrite=overwrite)
    tally.group_end["mesh"] = time.perf_counter()
    log.info("mesh written in %.1f s: %s", tally.group_end["mesh"] - t_mesh, res.get("mesh"))
    return res


def _done_result(spec: JobSpec, store, run_id: str, imported: dict, plan: JobPlan, tally: _Tally,
                 mesh: dict | None, t_import: float, t_start: float) -> RunResult:
    timings = {g: round(tally.group_end[g] - tally.t_graph, 3) for g in tally.group_end}
    timings["import"] = round(t_import, 3)
    timings["total"] = round(time.perf_counter() - t_start, 3)
    # task-seconds (summed over concurrent tasks): in the engine, and in engine tasks end to end
    timings["engine_task_seconds"] = round(tally.engine_seconds, 3)
    timings["stage_task_seconds"] = round(tally.task_seconds, 3)
    warnings = cloud_warnings(store)
    for w in warnings:
        log.warning("job %s: %s", spec.name, w)
    return RunResult(
        state="done", name=spec.name, run_id=run_id, store=str(spec.output.store),
        ply=(tally.ply or {}).get("ply"), mesh=(mesh or {}).get("mesh"), num_views=imported["num_views"],
        ref_views=list(plan.stage_views[-1]), timings=timings, computed=tally.computed,
        skipped=tally.skipped, counts=tally.totals, ray=tally.units, warnings=list(warnings))


DRAIN_TIMEOUT_S = 300.0

# Exceptions that mean "the job was stopped", not "the job failed": the cancel event, SIGTERM
# (SystemExit from Ray's driver handler or `patchflow run`'s own) and Ctrl-C.
_STOPS = (JobCancelled, SystemExit, KeyboardInterrupt)


def _set_state(store, state: str) -> None:
    try:
        store.set_state(state)
    except Exception:  # noqa: BLE001 - do not hide the real error
        log.exception("could not record job state %s", state)


def _drain(refs: list, timeout_s: float) -> bool:
    """Wait until every task in refs has ended (results and errors ignored); False when some
    are still running after timeout_s (they will stop at their next task start; the cancel
    marker stays so that they do)."""
    import ray

    if not refs:
        return True
    _, left = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
    if left:
        log.warning("%d tasks still running %.0f s after the job stopped; they skip their work "
                    "when they start", len(left), timeout_s)
    return not left


def _check_weights(spec: JobSpec) -> None:
    """The learned scorer needs the shipped weights; say so before any task starts."""
    if spec.patchmatch.scorer != "learned":
        return
    if spec.learned_weights is not None:
        steps.resolve_weights(spec)  # raises naming the missing file
        return
    path = networks.WEIGHTS_DIR / networks.DEFAULT_WEIGHTS
    if not path.is_file():
        raise PatchflowInputError(
            f"scorer 'learned' needs the model weights at {path}, which are missing; reinstall "
            "patchflow with its package data, train them (`patchflow train`), or use scorer 'ncc'",
            field="patchmatch.scorer",
        )


def _get(ref):
    """ray.get that re-raises user errors from tasks as themselves (clean CLI/REST message)."""
    import ray

    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, _user_errors()):
            raise cause from None
        raise


def _user_errors() -> tuple[type[BaseException], ...]:
    types: list[type[BaseException]] = [PatchflowInputError]
    try:
        from patchflow.storage.store import StoreError

        types.append(StoreError)
    except Exception:  # noqa: BLE001
        pass
    return tuple(types)


