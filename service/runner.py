"""Driver of one job: connect to Ray, import the scene, submit the task graph, follow it.

`run_job` is what `patchflow run`, `patchflow demo` and the REST API (service/api.py) call.
Local mode starts an in-process Ray instance (no dashboard); cluster mode connects to an
address. The driver alone sets the store's state attribute (running / done / failed /
cancelled); tasks only write their own arrays. A job stopped from outside ends 'cancelled'
like one whose cancel_event is set: SIGTERM (what `patchflow cancel`, i.e. Ray's job stop,
sends; Ray's driver turns it into SystemExit) and Ctrl-C. Progress is one tqdm bar per stage,
updated as tasks finish.
"""
from __future__ import annotations

import logging
import os
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from service import dag, steps
from service.errors import PatchflowInputError
from service.spec import JobSpec

log = logging.getLogger(__name__)

__all__ = ["run_job", "JobCancelled", "open_or_create_store"]

_INIT_LOCK = threading.Lock()


class JobCancelled(Exception):
    """Raised inside the driver loop when `cancel_event` is set (caught by run_job)."""


def open_or_create_store(spec: JobSpec):
    """The job's store, created on first use (StoreMismatchError when it holds another job)."""
    from storage.store import JobStore

    from service.spec import spec_hash

    return JobStore.create(spec.output.store, spec.model_dump_json(), spec_hash=spec_hash(spec))


def _ray_init(spec: JobSpec, address: str | None) -> bool:
    """Connect to Ray; returns True when this call started the connection (and must stop it)."""
    import ray

    with _INIT_LOCK:
        if ray.is_initialized():
            return False
        kwargs: dict[str, Any] = dict(
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=True,
        )
        if address is None and spec.compute.mode == "ray":
            address = spec.compute.address
        if address is None or address == "local":
            num_cpus = getattr(spec.compute, "num_cpus", None) or os.cpu_count() or 1
            ray.init(address="local", num_cpus=int(num_cpus), **kwargs)
        else:
            kwargs.pop("include_dashboard")
            ray.init(address=address, **kwargs)
        return True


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
        from tqdm import tqdm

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


def run_job(
    spec: JobSpec,
    *,
    address: str | None = None,
    progress: bool = True,
    cancel_event: threading.Event | None = None,
    overwrite: bool = False,
    on_event: Callable[[dict], None] | None = None,
    on_plan: Callable[[dict], None] | None = None,
) -> dict:
    """Run `spec` to completion and return a summary dict.

    address: None = the spec's compute mode (local: in-process Ray; ray: its address);
        'local' forces local mode; anything else is a Ray address ('auto', 'ray://h:10001').
    progress: show progress on stderr (tqdm bars on a terminal, lines otherwise).
    cancel_event: when set, tasks not yet started skip their work (a marker beside the store,
        `dag.request_cancel`), running ones finish their step, and the summary says 'cancelled'.
    overwrite: recompute outputs that are already complete.
    on_event: called with {'task', 'group', 'done', 'total'} after each finished task (the
        REST API uses it for per-stage progress).
    on_plan: called once the scene is imported and the task graph planned, before Ray starts
        any task, with {'counts': tasks per group, 'skipped': complete ones per group} (the
        REST API shows them while the job is 'starting').

    Summary keys: state, store, ply, mesh (path, or None when spec.mesh.enabled is false), run_id, timings (seconds per group and total), computed
    and skipped (task counts per group), counts (totals per group), warnings (list of str: a
    fused cloud with no points or under 1 % of the reconstructed pixels, with the likely reason).
    Raises PatchflowInputError for bad input; task failures re-raise the task's exception
    after setting the store state to 'failed'.
    """
    import ray

    t_start = time.perf_counter()
    run_id = uuid.uuid4().hex[:12]
    store = open_or_create_store(spec)
    store_path = str(spec.output.store)
    store.set_state("running")
    started = False
    state = "failed"
    try:
        t0 = time.perf_counter()
        imported = steps.import_step(spec, store, overwrite=overwrite)
        t_import = time.perf_counter() - t0
        meta = store.read_scene()
        _check_weights(spec)
        if not meta.ref_views:
            raise PatchflowInputError("the job has no reference views to reconstruct", field="ref_views")
        plan = dag.plan_job(spec, meta, store, overwrite=overwrite)
        totals = plan.totals()
        skipped: dict[str, int] = {}
        for tid in plan.complete:
            g = plan.group_name(tid)
            skipped[g] = skipped.get(g, 0) + 1
        done_count = dict(skipped)
        if on_plan is not None:
            on_plan({"counts": dict(totals), "skipped": dict(skipped)})
        computed: dict[str, int] = {}
        group_end: dict[str, float] = {}
        results: dict[str, Any] = {}
        t_graph = time.perf_counter()
        units_info: dict[str, int] = {}

        def finished(tid: dag.TaskId, res: Any, bars: _Progress) -> None:
            g = plan.group_name(tid)
            group_end[g] = time.perf_counter()
            done_count[g] = done_count.get(g, 0) + 1
            if isinstance(res, dict) and (res.get("skipped") or res.get("computed") is False):
                skipped[g] = skipped.get(g, 0) + 1
            else:
                computed[g] = computed.get(g, 0) + 1
            if tid.kind == "ply":
                results["ply"] = res
            bars.update(g)
            if on_event is not None:
                on_event({"task": tid.label(), "group": g, "done": done_count[g],
                          "total": totals.get(g, 0)})

        todo = [t for t in plan.all_tasks() if t not in plan.complete and t.kind != "ply"]
        if not todo:
            # Everything is complete: no Ray needed, only (re)write the PLY if it is stale.
            from service.fusion_step import write_ply

            bars = _Progress(totals, skipped, False)
            finished(dag.TaskId("ply"), write_ply(spec, store, overwrite=overwrite), bars)
        else:
            if cancel_event is not None and cancel_event.is_set():
                raise JobCancelled()  # before any task exists: nothing to cancel in Ray
            started = _ray_init(spec, address)
            resources = ray.cluster_resources()
            opts = dag.task_options(spec, resources)
            dag.check_resources(opts, ray.nodes())
            t_graph = time.perf_counter()
            slots = dag.task_slots(opts, resources.get("CPU", 1.0))
            sub = dag.WindowedSubmitter(
                plan, spec, store_path, run_id=run_id, overwrite=overwrite, options=opts,
                batch_sizes=dag.stage_batch_sizes(spec, meta, plan, slots=slots))
            log.info("job %s run %s: %d tasks in %d Ray units (window %d), %d complete",
                     spec.name, run_id, len(todo) + 1, sub.num_units, sub.window,
                     len(plan.complete))
            bars = _Progress(totals, skipped, progress)
            drained = True
            try:
                while not sub.done():
                    if cancel_event is not None and cancel_event.is_set():
                        raise JobCancelled()
                    sub.fill()
                    pending = sub.pending()
                    ready, _ = ray.wait(pending, num_returns=1, timeout=0.25)
                    if ready:  # collect everything else that is ready too, without waiting
                        more, _ = ray.wait(pending, num_returns=len(pending), timeout=0)
                        ready = list({r: None for r in list(ready) + list(more)})
                    for r in ready:
                        for tid, res in sub.finish(r, _get(r)):  # _get re-raises task errors
                            finished(tid, res, bars)
                units_info.update(units=sub.num_units, window=sub.window,
                                  max_in_flight=sub.max_in_flight)
            except BaseException as exc:
                # Cooperative stop: a marker beside the store makes every task that has not
                # started return at once, and the running ones finish their step; then wait
                # for all of them (units not yet submitted never are). Ray's own ray.cancel is
                # not used: cancelling tasks that are completing at that moment trips a check
                # in Ray's driver ("Tried to complete task that was not pending", seen in CI
                # with Ray 2.60), which kills the whole driver process. Tasks that finish mark
                # their arrays done as usual (kept for a rerun); one killed half-way (Ctrl-C in
                # local mode: shutdown stops the workers) leaves its arrays without a
                # done-marker, so nothing is mistaken for a result.
                if isinstance(exc, _STOPS):
                    # Record it now: Ray's job stop SIGKILLs the driver a few seconds after
                    # its SIGTERM, possibly before the drain below has ended.
                    state = "cancelled"
                    _set_state(store, state)
                dag.request_cancel(store_path, run_id)
                interrupted = isinstance(exc, KeyboardInterrupt) and started  # shutdown stops them
                if not interrupted and not _drain(sub.pending(), DRAIN_TIMEOUT_S):
                    drained = False
                raise
            finally:
                bars.close()
                if drained:
                    dag.clear_cancel(store_path, run_id)
        if spec.mesh.enabled:  # the job ends with a mesh (service/mesh_step.py), in the driver
            from service.mesh_step import mesh_step

            t_mesh = time.perf_counter()
            results["mesh"] = mesh_step(store, spec.mesh, overwrite=overwrite)
            group_end["mesh"] = time.perf_counter()
            log.info("mesh written in %.1f s: %s", group_end["mesh"] - t_mesh, results["mesh"].get("mesh"))
        state = "done"
        ply = (results.get("ply") or {}).get("ply")
        timings = {g: round(group_end[g] - t_graph, 3) for g in group_end}
        timings["import"] = round(t_import, 3)
        timings["total"] = round(time.perf_counter() - t_start, 3)
        from service.fusion_step import cloud_warnings

        warnings = cloud_warnings(store)
        for w in warnings:
            log.warning("job %s: %s", spec.name, w)
        return {
            "state": state,
            "name": spec.name,
            "run_id": run_id,
            "store": store_path,
            "ply": ply,
            "mesh": (results.get("mesh") or {}).get("mesh"),
            "num_views": imported["num_views"],
            "ref_views": list(plan.stage_views[-1]),
            "timings": timings,
            "computed": computed,
            "skipped": skipped,
            "counts": totals,
            "ray": units_info,
            "warnings": warnings,
        }
    except JobCancelled:
        state = "cancelled"
        return {"state": state, "name": spec.name, "run_id": run_id, "store": store_path,
                "ply": None, "timings": {"total": round(time.perf_counter() - t_start, 3)},
                "computed": {}, "skipped": {}, "counts": {}, "warnings": []}
    except (SystemExit, KeyboardInterrupt):
        state = "cancelled"  # stopped from outside (SIGTERM, Ctrl-C): not a failure of the job
        raise
    finally:
        _set_state(store, state)
        if started:
            ray.shutdown()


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
    if getattr(spec, "learned_weights", None) is not None:
        steps.resolve_weights(spec)  # raises naming the missing file
        return
    from pipeline import networks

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
        from storage.store import StoreError

        types.append(StoreError)
    except Exception:  # noqa: BLE001
        pass
    return tuple(types)


def ply_path(summary: dict) -> Path | None:
    p = summary.get("ply")
    return Path(p) if p else None
