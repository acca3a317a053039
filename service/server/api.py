"""REST trigger of patchflow (FastAPI): submit job specs, follow them, cancel them, download
their artifacts. `patchflow serve` runs it under uvicorn.

Owns HTTP concerns (bearer-token auth, path confinement, request size limit, error bodies;
S3 scene and store URLs only under the prefixes of `--allow-s3`, service/server/s3_prefixes.py)
and the job queue: jobs live in a SQLite file (`service/server/jobs_db.py`), so a restart loses
none, and a bounded pool of long-lived worker processes (`service/server/job_worker.py`, each with a
warm Ray connection) runs them one job per worker through `service.job.runner.run_job`. Two jobs
never write the same store at once. A job is failed only for its own errors (bad input, an
exception of its code); a run cut short by a server restart, its worker dying or its Ray
failing is re-queued and resumes from its store (worker deaths and Ray failures are bounded
by `max_interruptions`). The algorithm and the store format are not its business.

This module builds the app (lifespan, OpenAPI document, body-size limit) from a
`ServerSettings` (`service/server/settings.py`); the routes and their models are
`service/server/routes.py`, the worker pool `service/server/executor.py`.

Endpoints (all under bearer auth except /healthz and the OpenAPI pages /docs, /redoc,
/openapi.json; the pages' Swagger UI / ReDoc assets are served from the `fastapi-offline`
package under /docs-assets, so they render without network):
  POST   /jobs                       JobSpec JSON -> 202 {"id", "state", ...}; 422 field errors
  GET    /jobs                       newest first; ?state= (as shown: starting, running,
                                     cancelling... each exactly), &limit=, &offset=
  GET    /jobs/{id}                  state (queued, starting, running, cancelling, done, failed,
                                     cancelled), per-stage progress, timings, error, warnings,
                                     summary
  DELETE /jobs/{id}                  cancel (queued: at once; running: the worker stops it)
  GET    /jobs/{id}/artifacts        PLY, mesh (mesh.ply, when the spec's mesh.enabled) and depth previews (PNG)
  GET    /jobs/{id}/artifacts/{name} download one
  GET    /schema                     the JobSpec JSON schema
"""
from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, HTTPException
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from patchflow.service.server.routes import ServerContext, router
from patchflow.service.server.executor import Executor
from patchflow.service.server.jobs_db import JobsDB
from patchflow.service.server.settings import ServerSettings

log = logging.getLogger("patchflow.api")

__all__ = ["create_app"]


def create_app(settings: ServerSettings) -> FastAPI:
    """The FastAPI application; the job executor starts and stops with it (lifespan)."""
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
    app.state.ctx = ServerContext(settings=settings, db=db, executor=executor,
                                  scene_root=settings.scene_root.resolve(),
                                  store_root=settings.store_root.resolve(), state_dir=state_dir)
    app.include_router(router)
    app.openapi = lambda: _openapi(app)
    app.add_middleware(_BodyLimit, limit=settings.max_request_bytes)
    return app


def _openapi(app: FastAPI) -> dict:
    """FastAPI's OpenAPI document plus the JobSpec schema (and its parts) as components,
    since POST /jobs reads its body itself (path confinement comes before validation)."""
    if app.openapi_schema:
        return app.openapi_schema
    from patchflow.service.job.spec import JobSpec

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


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("patchflow")
    except Exception:  # noqa: BLE001
        return "unknown"
