"""REST trigger of patchflow (FastAPI): submit job specs, follow them, cancel them, download
their artifacts. `patchflow serve` runs it under uvicorn.

Owns HTTP concerns (bearer-token auth, path confinement, request size limit, error bodies)
and the job queue: jobs live in a SQLite file (`service/jobs_db.py`), so a restart loses
none, and a bounded pool of long-lived worker processes (`service/job_worker.py`, each with a
warm Ray connection) runs them one job per worker through `service.runner.run_job`. Two jobs
never write the same store at once. A job is failed only for its own errors (bad input, an
exception of its code); a run cut short by a server restart, its worker dying or its Ray
failing is re-queued and resumes from its store (worker deaths and Ray failures are bounded
by `max_interruptions`). The algorithm and the store format are not its business.

Endpoints (all under bearer auth except /healthz and the OpenAPI pages /docs, /redoc,
/openapi.json; the pages' Swagger UI / ReDoc assets are served from the `fastapi-offline`
package under /docs-assets, so they render without network):
  POST   /jobs                       JobSpec JSON -> 202 {"id", "state", ...}; 422 field errors
  GET    /jobs                       newest first; ?state=&limit=&offset=
  GET    /jobs/{id}                  state (queued, starting, running, cancelling, done, failed,
                                     cancelled), per-stage progress, timings, error, warnings,
                                     summary
  DELETE /jobs/{id}                  cancel (queued: at once; running: the worker stops it)
  GET    /jobs/{id}/artifacts        PLY, mesh (mesh.ply, when the spec's mesh.enabled) and depth previews (PNG)
  GET    /jobs/{id}/artifacts/{name} download one
  GET    /schema                     the JobSpec JSON schema
"""
from __future__ import annotations

import hmac
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.openapi.utils import get_openapi
from fastapi_offline import FastAPIOffline
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.jobs_db import FINAL_STATES, JobsDB, new_job_id
from service.spec import _loc_to_field  # one rule for field paths: CLI and REST agree

log = logging.getLogger("patchflow.api")



class ErrorMessage(BaseModel):
    """Body of a 400/401/404/409/413 answer."""

    detail: str = Field(..., description="What was wrong, naming the field where there is one.")


class FieldError(BaseModel):
    field: str = Field(..., description="Dotted field path, e.g. 'patchmatch.scales'.")
    msg: str = Field(..., description="What is wrong with it.")
    type: str | None = Field(None, description="Pydantic error type.")
    loc: list[str | int] = Field(default_factory=list, description="Location as a list.")


class FieldErrors(BaseModel):
    """Body of a 422 answer: one entry per bad field."""

    detail: list[FieldError]


_AUTH = {401: {"model": ErrorMessage, "description": "Missing or invalid bearer token."}}
_NOT_FOUND = {404: {"model": ErrorMessage, "description": "No such job."}}
_SUBMIT_RESPONSES = {
    **_AUTH,
    400: {"model": ErrorMessage, "description": "A path outside the server's scene/store roots, "
          "a scene folder that does not exist, a store that is not a job store, or "
          "compute.mode 'ray' on a server without --ray-address."},
    409: {"model": ErrorMessage, "description": "output.store already holds a different job."},
    413: {"model": ErrorMessage, "description": "Request body over the server's --max-request-kb."},
    422: {"model": FieldErrors, "description": "Not a valid JobSpec: one entry per bad field."},
}


class ServerSettings(BaseModel):
    """Configuration of one server (built by `patchflow serve`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    token: str = Field(..., min_length=8, description="Bearer token clients must send.")
    scene_root: Path = Field(..., description="Scenes must lie under this folder.")
    store_root: Path = Field(..., description="Job stores must lie under this folder.")
    state_dir: Path = Field(..., description="Folder of the job database, worker logs, previews.")
    workers: int = Field(1, ge=1, le=64, description="Jobs run at the same time (one process each).")
    job_cpus: int | None = Field(None, ge=1, le=1024, description="CPUs of each worker's local Ray.")
    ray_address: str | None = Field(None, description="Run every job on this Ray cluster instead.")
    max_request_bytes: int = Field(1 << 20, ge=1024, description="Largest accepted request body.")
    cancel_grace_s: float = Field(15.0, gt=0, description="Wait for a cooperative cancel, then kill.")
    max_interruptions: int = Field(
        5, ge=1, le=100, description="Runs of a job cut short by its worker dying or its Ray "
        "failing (not by the job's own error) before it is failed; server restarts do not count.")
    worker_start_timeout_s: float = Field(600.0, gt=0, description="Time a worker gets to start Ray.")


# ----------------------------------------------------------------------------- executor
class _Worker:
    """One `service.job_worker` process (own session, so its Ray dies with its group)."""

    def __init__(self, slot: int, settings: ServerSettings):
        self.slot = slot
        r, w = os.pipe()
        log_dir = settings.state_dir / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"worker-{slot}.log"
        cmd = [sys.executable, "-m", "service.job_worker", "--event-fd", str(w)]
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
                cwd=str(Path(__file__).resolve().parents[1]),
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


# ----------------------------------------------------------------------------- helpers


def _field_errors(err: ValidationError) -> list[dict]:
    items = []
    for e in err.errors(include_url=False):
        msg = str(e.get("msg", "invalid value"))
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if e.get("type") == "extra_forbidden":
            msg = "unknown field (not part of the job spec; check the spelling)"
        items.append({"field": _loc_to_field(tuple(e.get("loc", ()))), "msg": msg,
                      "type": e.get("type"), "loc": list(e.get("loc", ()))})
    return items


def _confine(raw: Any, root: Path, what: str) -> str:
    """Absolute path of `raw` (relative to `root`) that must stay inside `root`; 400 if not."""
    from service.spec import path_problem

    if not isinstance(raw, str) or not raw.strip():
        raise HTTPException(422, detail=[{"field": what, "msg": "must be a non-empty path", "type": "value_error"}])
    problem = path_problem(raw)  # NUL bytes, over-long names...: a field error, not a 500
    if problem is not None:
        raise HTTPException(422, detail=[{"field": what, "msg": f"path {problem}", "type": "value_error"}])
    if "://" in raw:
        raise HTTPException(400, detail=f"{what}: URLs are not accepted by this server; give a path under {root}")
    p = Path(raw).expanduser()
    if not p.is_absolute():
        p = root / p
    resolved = p.resolve()
    if not resolved.is_relative_to(root):
        raise HTTPException(400, detail=f"{what}: {raw!r} is outside the allowed root {root}")
    return str(resolved)


class _BodyLimit:
    """ASGI middleware: 413 for bodies over `limit` bytes (declared or streamed)."""

    def __init__(self, app, limit: int):
        self.app = app
        self.limit = limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                return await JSONResponse({"detail": "bad Content-Length"}, status_code=400)(
                    scope, receive, send)
            if size > self.limit:
                return await JSONResponse(
                    {"detail": f"request body exceeds the limit of {self.limit} bytes"}, status_code=413
                )(scope, receive, send)
        seen = 0

        async def limited():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    # raised inside the route's body read: FastAPI turns it into the response
                    raise HTTPException(413, detail=f"request body exceeds the limit of {self.limit} bytes")
            return msg

        await self.app(scope, limited, send)


# ----------------------------------------------------------------------------- the app
def create_app(settings: ServerSettings) -> FastAPI:
    """The FastAPI application; the job executor starts and stops with it (lifespan)."""
    scene_root = settings.scene_root.resolve()
    store_root = settings.store_root.resolve()
    state_dir = settings.state_dir.resolve()
    state_dir.mkdir(parents=True, exist_ok=True)
    db = JobsDB(state_dir / "jobs.sqlite")
    executor = Executor(db, settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        rec = db.recover()
        if any(rec.values()):
            log.warning("recovered jobs after restart: %s", rec)
        executor.start()
        try:
            yield
        finally:
            executor.stop()

    app = FastAPIOffline(
        static_url="/docs-assets",
        swagger_ui_parameters={"validatorUrl": None},  # Swagger UI's online validator badge: off
        title="patchflow",
        version=_version(),
        description="REST trigger of patchflow, learned PatchMatch multi-view stereo as a batch "
        "service. Submit a JobSpec, poll its state, download the fused PLY and depth previews. "
        "Every /jobs route needs `Authorization: Bearer <token>`.",
        lifespan=lifespan,
    )
    app.state.db = db
    app.state.executor = executor
    app.state.settings = settings
    bearer = HTTPBearer(auto_error=False, description="The server's API token.")

    def auth(cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if cred is None or cred.scheme.lower() != "bearer" or not hmac.compare_digest(
            cred.credentials.encode(), settings.token.encode()
        ):
            raise HTTPException(401, detail="missing or invalid bearer token",
                                headers={"WWW-Authenticate": "Bearer"})

    def get_job(job_id: str) -> dict:
        job = db.get(job_id)
        if job is None:
            raise HTTPException(404, detail=f"no job {job_id!r}")
        return job

    def public(job: dict, full: bool = True) -> dict:
        state = job["state"]
        if state == "running" and job.get("cancel_requested"):
            state = "cancelling"
        elif state == "running" and job.get("phase") == "starting":
            state = "starting"  # claimed; scene import, Ray workers, kernels: no task done yet
        prog = {
            g: {**p, "fraction": round(p["done"] / p["total"], 4) if p.get("total") else None}
            for g, p in (job.get("progress") or {}).items()
        }
        out = {
            "id": job["id"], "name": job["name"], "state": state, "store": job["store"],
            "created_at": job["created_at"], "started_at": job["started_at"],
            "finished_at": job["finished_at"], "attempts": job["attempts"],
            "interruptions": job.get("interruptions", 0), "error": job["error"],
            "note": job.get("note"), "progress": prog,
            "links": {"self": f"/jobs/{job['id']}", "artifacts": f"/jobs/{job['id']}/artifacts"},
        }
        if full:
            summary = job.get("summary") or {}
            out["timings"] = summary.get("timings", {})
            # e.g. a PLY with no points or under 1 % of the reconstructed pixels, and why
            out["warnings"] = list(summary.get("warnings") or [])
            out["summary"] = summary or None
            out["spec"] = job.get("spec")
        return out

    @app.get("/healthz", tags=["server"])
    def healthz() -> dict:
        """Liveness (no auth): job counts per state and busy workers."""
        return {"status": "ok", "jobs": db.counts(), "workers": settings.workers,
                "ready_workers": executor.ready(), "busy_workers": executor.busy()}

    @app.get("/schema", tags=["jobs"], dependencies=[Depends(auth)],
             responses=_AUTH)
    def schema() -> dict:
        """JSON schema of the JobSpec body of POST /jobs."""
        from service.spec import json_schema

        return json_schema()

    spec_body = {
        "requestBody": {
            "required": True,
            "description": "A JobSpec (as `patchflow spec --schema`, also GET /schema). Relative "
            "scene.path resolves under the server's scene root, relative output.store under its "
            "store root; output may be left out (a store per job is chosen).",
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/JobSpec"}}},
        }
    }

    def openapi() -> dict:
        """FastAPI's OpenAPI document plus the JobSpec schema (and its parts) as components,
        since POST /jobs reads its body itself (path confinement comes before validation)."""
        if app.openapi_schema:
            return app.openapi_schema
        from service.spec import JobSpec

        doc = get_openapi(title=app.title, version=app.version, description=app.description,
                          routes=app.routes)
        spec_schema = JobSpec.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        schemas.update(spec_schema.pop("$defs", {}))
        # the server picks a store when output is left out
        spec_schema["required"] = [f for f in spec_schema.get("required", []) if f != "output"]
        schemas["JobSpec"] = spec_schema
        app.openapi_schema = doc
        return doc

    app.openapi = openapi

    @app.post("/jobs", status_code=202, tags=["jobs"], dependencies=[Depends(auth)],
              openapi_extra=spec_body, responses=_SUBMIT_RESPONSES)
    async def submit(request: Request) -> JSONResponse:
        """Queue a job. 202 with its id; 422 lists each bad field; 400 for paths outside the
        roots; 409 for a store that holds another job; 413 for an oversized body."""
        from service.spec import JobSpec, spec_hash

        raw = await request.body()
        try:
            body = json.loads(raw or b"null")
        except ValueError as err:
            raise HTTPException(422, detail=[{"field": "<body>", "msg": f"not valid JSON: {err}",
                                              "type": "json_invalid"}]) from None
        if not isinstance(body, dict):
            raise HTTPException(422, detail=[{"field": "<body>", "msg": "a job spec must be a JSON "
                                              "object", "type": "type_error"}])
        job_id = new_job_id()
        body = dict(body)
        scene = body.get("scene")
        if isinstance(scene, dict) and "path" in scene:
            body["scene"] = {**scene, "path": _confine(scene["path"], scene_root, "scene.path")}
        masks = body.get("masks")
        if isinstance(masks, dict) and "path" in masks:  # mask folders live with the scenes
            body["masks"] = {**masks, "path": _confine(masks["path"], scene_root, "masks.path")}
        output = body.get("output")
        if output is None:
            name = body.get("name") if isinstance(body.get("name"), str) else "job"
            body["output"] = {"store": str(store_root / f"{name}-{job_id}.zarr")}
        elif isinstance(output, dict) and "store" in output:
            body["output"] = {**output, "store": _confine(output["store"], store_root, "output.store")}
        store_path = body.get("output", {}).get("store") if isinstance(body.get("output"), dict) else None
        if isinstance(store_path, str) and Path(store_path).is_relative_to(state_dir):
            raise HTTPException(400, detail="output.store: the server's state folder cannot hold a store")
        try:
            spec = JobSpec.model_validate(body)
        except ValidationError as err:
            return JSONResponse({"detail": _field_errors(err)}, status_code=422)
        if spec.compute.mode == "ray" and not settings.ray_address:
            raise HTTPException(400, detail="compute.mode 'ray': this server runs jobs on its own "
                                "workers (start it with --ray-address to use a cluster); use "
                                "compute.mode 'local' or `patchflow submit`")
        for sub in ("images_dir", "sparse_dir", "cams_dir", "pair_file"):
            rel = getattr(spec.scene, sub, None)
            if isinstance(rel, str):
                inner = (Path(spec.scene.path) / rel).resolve()
                if not inner.is_relative_to(scene_root):
                    raise HTTPException(400, detail=f"scene.{sub}: {rel!r} is outside the allowed root "
                                        f"{scene_root}")
        if not Path(spec.scene.path).is_dir():
            raise HTTPException(400, detail=f"scene.path: {spec.scene.path} is not a folder")
        from starlette.concurrency import run_in_threadpool

        from service.errors import PatchflowInputError
        from service.scene_paths import check_image_paths

        try:  # image names inside the scene files (absolute, '..', symlinks) stay in the root
            await run_in_threadpool(check_image_paths, spec, [scene_root])
        except PatchflowInputError as err:
            raise HTTPException(400, detail=str(err)) from None
        if Path(spec.output.store).exists():
            try:
                from storage.store import JobStore, StoreError

                existing = JobStore.open(spec.output.store, read_only=True)
                old = existing.spec_hash
            except StoreError as err:
                # A store that an active job is still creating cannot be read yet; this job
                # queues behind that one and its own run checks the store then.
                if not db.active_on_store(spec.output.store):
                    raise HTTPException(400, detail=f"output.store: {err}") from None
                old = None
            if old is not None and old != spec_hash(spec):
                raise HTTPException(409, detail=f"output.store: {spec.output.store} holds a different "
                                    "job; choose another store")
        job = db.add(job_id, spec.name, spec.output.store, spec.model_dump_json())
        executor.notify()
        return JSONResponse(public(job, full=False), status_code=202,
                            headers={"Location": f"/jobs/{job_id}"})

    @app.get("/jobs", tags=["jobs"], dependencies=[Depends(auth)],
             responses=_AUTH)
    def list_jobs(state: str | None = None, limit: int = 100, offset: int = 0) -> dict:
        """Jobs, newest first."""
        if state is not None and state not in ("queued", "running") + FINAL_STATES:
            raise HTTPException(422, detail=[{"field": "state", "msg": f"unknown state {state!r}",
                                              "type": "value_error"}])
        if not (1 <= limit <= 1000) or offset < 0:
            raise HTTPException(422, detail=[{"field": "limit", "msg": "limit must be in [1, 1000] "
                                              "and offset >= 0", "type": "value_error"}])
        jobs, total = db.list(state=state, limit=limit, offset=offset)
        return {"jobs": [public(j, full=False) for j in jobs], "total": total}

    @app.get("/jobs/{job_id}", tags=["jobs"], dependencies=[Depends(auth)],
             responses={**_AUTH, **_NOT_FOUND})
    def job_status(job_id: str) -> dict:
        """State, per-stage progress (tasks done/total per group), timings, error, summary."""
        return public(get_job(job_id))

    @app.delete("/jobs/{job_id}", status_code=202, tags=["jobs"], dependencies=[Depends(auth)],
                responses={**_AUTH, **_NOT_FOUND, 409: {"model": ErrorMessage,
                           "description": "The job already finished."}})
    def cancel(job_id: str) -> dict:
        """Cancel a queued or running job (409 when it already finished)."""
        job = get_job(job_id)
        if job["state"] in FINAL_STATES:
            raise HTTPException(409, detail=f"job {job_id} already finished ({job['state']})")
        state = db.request_cancel(job_id)
        if state == "running":
            executor.cancel(job_id)
        return public(get_job(job_id), full=False)

    def artifacts_of(job: dict) -> dict[str, dict]:
        out: dict[str, dict] = {}
        summary = job.get("summary") or {}
        ply = summary.get("ply")
        if ply:
            p = Path(ply).resolve()
            if p.is_file() and p.is_relative_to(store_root):
                out[p.name if p.suffix == ".ply" else "cloud.ply"] = {
                    "path": p, "media_type": "application/octet-stream", "size_bytes": p.stat().st_size}
        mesh = summary.get("mesh")
        if mesh:
            p = Path(mesh).resolve()
            if p.is_file() and p.is_relative_to(store_root):
                out["mesh" + p.suffix] = {
                    "path": p, "media_type": "application/octet-stream", "size_bytes": p.stat().st_size}
        store_path = Path(job["store"])
        if (store_path / "zarr.json").is_file():
            try:
                from storage.store import JobStore

                store = JobStore.open(store_path, read_only=True)
                if store.scene_done():
                    meta = store.read_scene(with_points=False)
                    last = len(((job.get("spec") or {}).get("patchmatch") or {}).get("scales") or [0]) - 1
                    for v in meta.ref_views:
                        if store.maps_done(last, v):
                            out[f"depth_{v:05d}.png"] = {"preview": (last, v), "media_type": "image/png",
                                                         "size_bytes": None}
            except Exception as err:  # noqa: BLE001 - a damaged store lists no previews
                log.warning("job %s: cannot list previews: %s", job["id"], err)
        return out

    @app.get("/jobs/{job_id}/artifacts", tags=["artifacts"], dependencies=[Depends(auth)],
             responses={**_AUTH, **_NOT_FOUND})
    def list_artifacts(job_id: str) -> dict:
        """Downloadable outputs: the fused PLY and a depth preview PNG per reconstructed view."""
        job = get_job(job_id)
        arts = artifacts_of(job)
        return {"artifacts": [
            {"name": n, "media_type": a["media_type"], "size_bytes": a["size_bytes"],
             "url": f"/jobs/{job_id}/artifacts/{n}"} for n, a in sorted(arts.items())]}

    @app.get("/jobs/{job_id}/artifacts/{name}", tags=["artifacts"], dependencies=[Depends(auth)],
             responses={**_AUTH, **_NOT_FOUND})
    def get_artifact(job_id: str, name: str) -> Response:
        """Download one artifact by name (see the listing)."""
        job = get_job(job_id)
        art = artifacts_of(job).get(name)
        if art is None:
            raise HTTPException(404, detail=f"job {job_id} has no artifact {name!r}")
        if "path" in art:
            return FileResponse(art["path"], media_type=art["media_type"], filename=name)
        from storage.export import depth_preview_png
        from storage.store import JobStore

        stage, view = art["preview"]
        cache = state_dir / "previews" / job_id / name
        marker = JobStore.open(job["store"], read_only=True).marker("maps", stage, view) or {}
        stamp = str(marker.get("done_at"))
        if cache.is_file() and cache.with_suffix(".stamp").is_file() and \
                cache.with_suffix(".stamp").read_text() == stamp:
            return FileResponse(cache, media_type="image/png", filename=name)
        store = JobStore.open(job["store"], read_only=True)
        depth = store.map_array(stage, view, "depth")[...]
        lo, hi = (float(x) for x in store.read_scene(with_points=False).depth_ranges[view])
        png = depth_preview_png(depth, (lo, hi))
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".tmp")
        tmp.write_bytes(png)
        tmp.replace(cache)
        cache.with_suffix(".stamp").write_text(stamp)
        return Response(png, media_type="image/png")

    app.add_middleware(_BodyLimit, limit=settings.max_request_bytes)
    return app


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("patchflow")
    except Exception:  # noqa: BLE001
        return "unknown"
