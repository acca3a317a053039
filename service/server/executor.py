"""Job execution of the REST server: a bounded pool of long-lived worker processes.

Each slot is a thread driving one `service.server.job_worker` process (own session, a warm Ray
connection), which runs one job at a time through `service.job.runner.run_job`. The executor
claims queued jobs from the SQLite job database (`service/server/jobs_db.py`), never two on the same
store at once, records what its workers report (plan, progress, result, error), forwards
cancellations (then kills a worker that does not stop within the grace period) and re-queues
a job whose run was cut short by something outside it (its worker dying, its Ray failing);
such interruptions are bounded by `max_interruptions`. HTTP is `service/server/routes.py`'s.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from patchflow.service.server.jobs_db import FINAL_STATES, JobsDB

if TYPE_CHECKING:
    from patchflow.service.server.settings import ServerSettings

log = logging.getLogger("patchflow.api")

__all__ = ["Executor"]


class _Worker:
    """One `service.server.job_worker` process (own session, so its Ray dies with its group)."""

    def __init__(self, slot: int, settings: ServerSettings):
        self.slot = slot
        r, w = os.pipe()
        log_dir = settings.state_dir / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"worker-{slot}.log"
        cmd = [sys.executable, "-m", "patchflow.service.server.job_worker", "--event-fd", str(w)]
        if settings.ray_address:
            cmd += ["--address", settings.ray_address]
        cpus = settings.job_cpus or max(1, (os.cpu_count() or 1) // settings.workers)
        cmd += ["--num-cpus", str(cpus)]
        with open(self.log_path, "ab") as logf:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.PIPE,
                stdout=logf,
                stderr=subprocess.STDOUT,
                pass_fds=(w,),
                start_new_session=True,
                cwd=str(Path(__file__).resolve().parents[2]),
            )
        os.close(w)
        self.events = os.fdopen(r, "r")
        (log_dir / f"worker-{slot}.pid").write_text(str(self.proc.pid))
        self._wlock = threading.Lock()
        self.ready = False

    def send(self, **cmd) -> bool:
        with self._wlock:
            try:
                self.proc.stdin.write((json.dumps(cmd) + "\n").encode())
                self.proc.stdin.flush()
                return True
            except (BrokenPipeError, OSError, ValueError):
                return False

    def wait_ready(self, timeout: float, stopping) -> tuple[bool, str]:
        """Wait for the worker's 'ready' event (Ray started and warm)."""
        import select

        deadline = time.time() + timeout
        while time.time() < deadline:
            if stopping():
                return False, "server stopping"
            readable, _, _ = select.select([self.events], [], [], 0.5)
            if not readable:
                if not self.alive():
                    return False, f"exited with code {self.proc.returncode}"
                continue
            ev = self.read()
            if ev is None:
                return False, "exited before it was ready"
            if ev.get("event") == "ready":
                self.ready = True
                return True, ""
            if ev.get("event") == "fatal":
                return False, str(ev.get("message"))
        return False, f"not ready after {timeout:.0f} s"

    def read(self) -> dict | None:
        """Next event, or None when the worker is gone."""
        while True:
            try:
                line = self.events.readline()
            except (ValueError, OSError):  # closed by kill() from another thread
                return None
            if not line:
                return None
            try:
                return json.loads(line)
            except ValueError:
                continue

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """Stop the worker's whole process group (its Ray included): TERM, then KILL."""
        try:
            pgid = os.getpgid(self.proc.pid)
        except ProcessLookupError:
            pgid = None
        for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            if pgid is not None:
                try:
                    os.killpg(pgid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
            try:
                self.proc.wait(timeout=wait_s)
                if sig == signal.SIGKILL or pgid is None:
                    break
            except subprocess.TimeoutExpired:
                continue
        # a SIGKILL also for stragglers of the group (gcs_server may ignore SIGTERM)
        if pgid is not None:
            try:
                os.killpg(pgid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        for f in (self.proc.stdin, self.events):
            try:
                f.close()
            except Exception:  # noqa: BLE001
                pass

    def stop(self, timeout: float = 10.0) -> None:
        self.send(op="stop")
        try:
            self.proc.stdin.close()
        except Exception:  # noqa: BLE001
            pass
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
        self.kill()


class Executor:
    """Bounded pool: `settings.workers` slots, each a thread driving one worker process."""

    def __init__(self, db: JobsDB, settings: ServerSettings):
        self.db = db
        self.settings = settings
        self._cond = threading.Condition()
        self._stopping = False
        self._running: dict[int, dict] = {}  # slot -> {"id", "store"} of the job it runs
        self._workers: dict[int, _Worker | None] = {i: None for i in range(settings.workers)}
        self._threads: list[threading.Thread] = []
        self._start_lock = threading.Lock()

    def start(self) -> None:
        for i in range(self.settings.workers):
            t = threading.Thread(target=self._slot_loop, args=(i,), name=f"patchflow-slot-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            running = dict(self._running)
            self._cond.notify_all()
        for slot, info in running.items():
            self.db.requeue(info["id"], "re-queued: the server shut down during the run")
        for w in list(self._workers.values()):
            if w is not None:
                w.stop(timeout=5.0)
        for t in self._threads:
            t.join(timeout=5.0)

    def busy(self) -> int:
        with self._cond:
            return len(self._running)

    def ready(self) -> int:
        return sum(1 for w in list(self._workers.values()) if w is not None and w.ready and w.alive())

    def cancel(self, job_id: str) -> None:
        """Ask the worker running `job_id` to stop; kill it after the grace period."""
        with self._cond:
            slot = next((s for s, info in self._running.items() if info["id"] == job_id), None)
            worker = self._workers.get(slot) if slot is not None else None
        if worker is None:
            return
        worker.send(op="cancel", job_id=job_id)

        def force() -> None:
            with self._cond:
                still = self._running.get(slot, {}).get("id") == job_id
            if still:
                log.warning("job %s did not stop within %.0f s; killing its worker", job_id,
                            self.settings.cancel_grace_s)
                worker.kill()

        timer = threading.Timer(self.settings.cancel_grace_s, force)
        timer.daemon = True
        timer.start()

    def _claim(self, slot: int) -> dict | None:
        with self._cond:
            while not self._stopping:
                busy = {info["store"] for info in self._running.values()}
                job = self.db.claim_next(busy)
                if job is not None:
                    self._running[slot] = {"id": job["id"], "store": job["store"]}
                    return job
                self._cond.wait(timeout=1.0)
            return None

    def _ready_worker(self, slot: int) -> _Worker | None:
        """This slot's worker, started and warm (Ray up) before any job is handed to it.

        Starts are serialised across slots (concurrent Ray start-ups on a busy machine are
        slow), so a warm worker takes the queue while another one is still starting. Returns
        None when the executor stops first.
        """
        backoff = 2.0
        while True:
            w = self._workers.get(slot)
            if w is not None and w.alive():
                return w
            if w is not None:
                w.kill()
                self._workers[slot] = None
            with self._start_lock:
                with self._cond:
                    if self._stopping:
                        return None
                w = _Worker(slot, self.settings)
                self._workers[slot] = w
                ok, why = w.wait_ready(self.settings.worker_start_timeout_s, lambda: self._stopping)
            if ok:
                return w
            log.error("slot %d: worker did not start (%s); see %s", slot, why, w.log_path)
            w.kill()
            self._workers[slot] = None
            with self._cond:
                if self._stopping:
                    return None
                self._cond.wait(timeout=backoff)
            backoff = min(60.0, backoff * 2)

    def _slot_loop(self, slot: int) -> None:
        while True:
            if self._ready_worker(slot) is None:
                return
            job = self._claim(slot)
            if job is None:
                return
            try:
                self._run(slot, job)
            except Exception as err:  # noqa: BLE001 - never lose a job to a server bug
                log.exception("slot %d: job %s", slot, job["id"])
                self.db.finish(job["id"], "failed", error=f"server error: {type(err).__name__}: {err}")
            finally:
                with self._cond:
                    self._running.pop(slot, None)
                    self._cond.notify_all()

    def _run(self, slot: int, job: dict) -> None:
        job_id = job["id"]
        worker = self._workers[slot]
        if job.get("cancel_requested") or self.db.row_field(job_id, "cancel_requested"):
            self.db.finish(job_id, "cancelled", error="cancelled before it started")
            return
        if not worker.send(op="run", job_id=job_id, spec=job["spec"]):
            ev = None
        else:
            ev = {}
        while ev is not None:
            ev = worker.read()
            if ev is None:
                break
            kind = ev.get("event")
            if kind == "ready":
                continue
            if kind == "fatal":  # the worker's Ray broke: not the job's fault
                self._interrupted(slot, worker, job_id, f"its worker failed: {ev.get('message')}")
                return
            if ev.get("job_id") != job_id:
                continue
            with self._cond:
                if self._stopping:
                    return  # stop() re-queued the job; a late result must not finish it
            if kind == "plan":
                self.db.set_plan(job_id, ev.get("counts") or {}, ev.get("skipped") or {})
            elif kind == "progress":
                self.db.set_progress(job_id, str(ev.get("group")), int(ev.get("done") or 0),
                                     int(ev.get("total") or 0))
            elif kind == "result":
                state = ev.get("state", "done")
                state = state if state in FINAL_STATES else "failed"
                self.db.finish(job_id, state, summary=ev.get("summary"),
                               error="cancelled" if state == "cancelled" else None)
                return
            elif kind == "error":
                if self.db.row_field(job_id, "cancel_requested"):
                    self.db.finish(job_id, "cancelled", error="cancelled")
                elif ev.get("kind") == "infra":
                    # Ray itself failed (worker process or raylet died, object lost, ...):
                    # a fresh worker gets the job again; its store keeps what was done
                    self._interrupted(slot, worker, job_id, f"its Ray failed: {ev.get('message')}",
                                      replace=not ev.get("ray_ok", False))
                else:
                    prefix = "" if ev.get("kind") == "input" else "job failed: "
                    self.db.finish(job_id, "failed", error=prefix + str(ev.get("message")))
                return
        # the worker died (crash, kill after cancel, or server shutdown)
        self._interrupted(slot, worker, job_id, f"its worker exited (see {worker.log_path})")

    def _interrupted(self, slot: int, worker: "_Worker", job_id: str, why: str,
                     replace: bool = True) -> None:
        """The run of `job_id` ended for a reason outside the job: replace the worker (unless
        its Ray is known to be fine), then re-queue the job (cancelled when asked; failed once
        it used its interruptions)."""
        if replace or not worker.alive():
            worker.kill()
            self._workers[slot] = None
        with self._cond:
            stopping = self._stopping
        if stopping:
            return  # stop() re-queued it
        if self.db.row_field(job_id, "cancel_requested"):
            self.db.finish(job_id, "cancelled", error=f"cancelled ({why})")
            return
        used = int(self.db.row_field(job_id, "interruptions") or 0) + 1
        if used < self.settings.max_interruptions:
            log.warning("job %s: %s; re-queued (%d of %d interruptions)", job_id, why, used,
                        self.settings.max_interruptions)
            self.db.requeue(job_id, f"re-queued: {why}", interrupted=True)
        else:
            self.db.finish(job_id, "failed", error=f"{why}; interrupted {used} times, the store "
                           "keeps completed work: resubmit the job to resume it")
