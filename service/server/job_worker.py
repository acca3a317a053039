"""Long-lived job worker process of the REST trigger: keeps one Ray connection warm and runs
the jobs the server sends it, one at a time, through `service.job.runner.run_job`.

Protocol (JSON lines). Commands arrive on stdin: {"op": "run", "job_id", "spec": {...}},
{"op": "cancel", "job_id"}, {"op": "stop"}. Events leave on the file descriptor given by
--event-fd (stdout/stderr carry Ray's logs and go to a log file): {"event": "ready"},
{"event": "plan", "job_id", "counts", "skipped"} (task graph planned, no task finished yet),
{"event": "progress", "job_id", "group", "done", "total"},
{"event": "result", "job_id", "state", "summary"} or
{"event": "error", "job_id", "kind": "input"|"internal"|"infra", "message", "traceback"}:
"input" and "internal" are the job's own errors (bad input, an exception raised by its code),
"infra" a failure of Ray itself (a worker process, the raylet or an object lost, often under
memory or CPU pressure; "ray_ok" says whether this worker's Ray still runs a probe task),
after which the server re-queues the job (on a fresh worker unless ray_ok).
A worker whose Ray cannot run its warm-up task reports "fatal" instead of "ready".
When stdin closes (the server died) the running job is cancelled and the worker exits. The
server runs it in its own session; without --address the worker starts its own one-node Ray
(`service.cluster.PrivateRay`, free ports, so it never collides with a Ray cluster started
on the same host), which dies with the worker.
"""
from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
import traceback

HARD_EXIT_S = 20.0


class _Events:
    def __init__(self, fd: int):
        self._f = os.fdopen(fd, "w", buffering=1)
        self._lock = threading.Lock()

    def send(self, **msg) -> None:
        line = json.dumps(msg, default=str)
        with self._lock:
            try:
                self._f.write(line + "\n")
                self._f.flush()
            except (BrokenPipeError, ValueError, OSError):
                pass  # server gone; stdin EOF will stop us


def _read_commands(cmds: queue.Queue) -> None:
    """Feed stdin lines to the main loop; at EOF (the server is gone) queue None and make sure
    the whole process group (this worker and its Ray) is gone within HARD_EXIT_S, even when
    the main thread is stuck in Ray start-up."""
    for line in sys.stdin:
        cmds.put(line)
    cmds.put(None)
    time.sleep(HARD_EXIT_S)
    os.killpg(os.getpgrp(), signal.SIGKILL)


def _ray_connect(address: str | None, num_cpus: int | None):
    """Connect to `address`, or start this worker's own one-node Ray (`PrivateRay`: free ports,
    own temp dir, so it cannot collide with a Ray cluster started separately on this host) and
    connect to it. Returns the PrivateRay (to stop at exit) or None."""
    import ray

    kwargs = dict(logging_level=logging.WARNING, log_to_driver=True)
    if address:
        ray.init(address=address, **kwargs)
        return None
    from patchflow.service.cluster import PrivateRay

    own = PrivateRay(num_cpus=num_cpus or os.cpu_count() or 1).start()
    os.environ.update(own.env)  # the driver's token for this Ray; tasks inherit it from the node
    os.environ.pop("RAY_ADDRESS", None)
    try:
        ray.init(address=own.address, **kwargs)
    except BaseException:
        own.stop()
        raise
    return own


def _infra_error(err: BaseException) -> bool:
    """True when `err` is Ray failing rather than the job: any RayError except a task's own
    exception (RayTaskError whose cause is an ordinary exception of the step code)."""
    try:
        import ray.exceptions as rx
    except Exception:  # noqa: BLE001
        return False
    if isinstance(err, rx.RayTaskError):
        cause = getattr(err, "cause", None)
        return isinstance(cause, rx.RayError) and not isinstance(cause, rx.RayTaskError)
    return isinstance(err, rx.RayError)


def _ray_healthy(timeout_s: float = 60.0) -> bool:
    """Whether this worker's Ray still runs a trivial task (asked after a job failed with an
    error that is not plainly the job's, e.g. a dead raylet surfacing as a RuntimeError)."""
    try:
        import ray

        return bool(ray.get(ray.remote(num_cpus=0)(_import_steps).remote(), timeout=timeout_s))
    except Exception:  # noqa: BLE001 - any failure means Ray is not usable
        return False


# what a task imports on first use (torch, the pipeline, zarr): the warm-up pays for it once
_TASK_MODULES = ("patchflow.service.job.steps", "patchflow.storage.store", "patchflow.service.job.importer", "patchflow.pipeline.patchmatch",
                 "patchflow.service.job.fusion_step")


def _import_steps() -> bool:
    import importlib

    for name in _TASK_MODULES:  # a module that fails to import fails its tasks, not this
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    return True


def _warm_up(timeout_s: float = 300.0) -> None:
    """Import the driver modules here and the step modules in one Ray worker process, so the
    first job pays for neither (Ray keeps idle workers for reuse). Raises when Ray cannot run
    a task: such a worker must not be reported ready, or every job it gets would fail."""
    import ray

    import patchflow.service.job.runner  # noqa: F401 - torch, the DAG and the store, in the driver

    ray.get(ray.remote(num_cpus=0)(_import_steps).remote(), timeout=timeout_s)


def _run(events: _Events, job_id: str, spec_dict: dict, cancel: threading.Event) -> None:
    from patchflow.service.errors import PatchflowInputError
    from patchflow.service.job.runner import run_job
    from patchflow.service.job.spec import spec_from_dict

    user_errors: tuple[type[BaseException], ...] = (PatchflowInputError,)
    try:
        from patchflow.storage.store import StoreError

        user_errors += (StoreError,)
    except Exception:  # noqa: BLE001
        pass
    try:
        spec = spec_from_dict(spec_dict, source=f"<job {job_id}>")

        def on_event(ev: dict) -> None:
            events.send(event="progress", job_id=job_id, group=ev.get("group"),
                        done=ev.get("done"), total=ev.get("total"))

        def on_plan(plan: dict) -> None:
            events.send(event="plan", job_id=job_id, counts=plan.get("counts"),
                        skipped=plan.get("skipped"))

        result = run_job(spec, progress=False, cancel_event=cancel, on_event=on_event,
                         on_plan=on_plan, job_id=job_id)  # job_id: the store lease's holder
        events.send(event="result", job_id=job_id, state=result.state, summary=result.to_summary())
    except user_errors as err:
        events.send(event="error", job_id=job_id, kind="input", message=str(err), traceback="")
    except BaseException as err:  # noqa: BLE001 - report every failure to the server
        tb = traceback.format_exc()
        print(tb, file=sys.stderr, flush=True)
        ray_ok = _ray_healthy()
        infra = _infra_error(err) or not ray_ok
        events.send(event="error", job_id=job_id, kind="infra" if infra else "internal",
                    ray_ok=ray_ok, message=f"{type(err).__name__}: {err}", traceback=tb[-4000:])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m patchflow.service.server.job_worker")
    ap.add_argument("--event-fd", type=int, required=True)
    ap.add_argument("--address", default=None, help="Ray address (default: embedded local Ray)")
    ap.add_argument("--num-cpus", type=int, default=None)
    args = ap.parse_args(argv)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 PID`: stacks to the log
    events = _Events(args.event_fd)
    cmds: queue.Queue = queue.Queue()
    threading.Thread(target=_read_commands, args=(cmds,), name="stdin", daemon=True).start()
    try:
        own_ray = _ray_connect(args.address, args.num_cpus)
    except BaseException as err:  # noqa: BLE001
        events.send(event="fatal", message=f"could not start Ray: {type(err).__name__}: {err}")
        return 1
    try:
        _warm_up()
    except BaseException as err:  # noqa: BLE001
        events.send(event="fatal", message=f"Ray could not run a task: {type(err).__name__}: {err}")
        if own_ray is not None:
            own_ray.stop()
        return 1
    events.send(event="ready", pid=os.getpid())

    job: dict = {}
    while True:
        line = cmds.get()
        if line is None:
            break
        try:
            cmd = json.loads(line)
        except ValueError:
            continue
        op = cmd.get("op")
        if op == "run":
            prev = job.get("thread")
            if prev is not None:
                prev.join(timeout=60)  # it has sent its result and is returning
                if prev.is_alive():
                    events.send(event="error", job_id=cmd.get("job_id"), kind="infra",
                                message="worker is busy", traceback="")
                    continue
            cancel = threading.Event()
            t = threading.Thread(target=_run, args=(events, cmd["job_id"], cmd["spec"], cancel),
                                 name=f"job-{cmd['job_id']}", daemon=True)
            job = {"id": cmd["job_id"], "cancel": cancel, "thread": t}
            t.start()
        elif op == "cancel":
            if job.get("id") == cmd.get("job_id"):
                job["cancel"].set()
        elif op == "stop":
            break
    # stdin closed or stop: cancel the running job, give it a moment, then leave
    if job.get("thread") is not None and job["thread"].is_alive():
        job["cancel"].set()
        job["thread"].join(timeout=HARD_EXIT_S - 5)  # let it record its state; then leave
    try:
        import ray

        ray.shutdown()
    except Exception:  # noqa: BLE001
        pass
    if own_ray is not None:
        own_ray.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
