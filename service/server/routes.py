"""Routes of the REST server (FastAPI router): request checks, path confinement, the bodies of
the answers and their models. `service/server/api.py` builds the app around this router; jobs are
run by `service/server/executor.py`.

A route reaches the server's job database, executor and settings through `ServerContext`
(`app.state.ctx`); it never runs a job itself.
"""
from __future__ import annotations

import hmac
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field, ValidationError

from patchflow.service.server.executor import Executor
from patchflow.service.server.jobs_db import FINAL_STATES, PUBLIC_STATES, JobsDB, new_job_id, shown_state
from patchflow.service.job.spec import field_path  # one rule for field paths: CLI and REST agree

if TYPE_CHECKING:
    from patchflow.service.server.settings import ServerSettings
    from patchflow.service.job.spec import JobSpec

log = logging.getLogger("patchflow.api")

__all__ = ["ServerContext", "router"]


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
    400: {"model": ErrorMessage, "description": "A path outside the server's scene/store roots "
          "(or an s3:// URL outside its --allow-s3 prefixes), a scene folder or S3 prefix that "
          "does not exist, a store that is not a job store, or "
          "compute.mode 'ray' on a server without --ray-address."},
    409: {"model": ErrorMessage, "description": "output.store already holds a different job."},
    413: {"model": ErrorMessage, "description": "Request body over the server's --max-request-kb."},
    422: {"model": FieldErrors, "description": "Not a valid JobSpec: one entry per bad field."},
}
_SPEC_BODY = {
    "requestBody": {
        "required": True,
        "description": "A JobSpec (as `patchflow spec --schema`, also GET /schema). Relative "
        "scene.path resolves under the server's scene root, relative output.store under its "
        "store root; s3:// URLs only under the server's --allow-s3 prefixes; output may be left "
        "out (a store per job is chosen).",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/JobSpec"}}},
    }
}


@dataclass(frozen=True)
class ServerContext:
    """What the routes of one server share: its settings, job database and executor, and
    the resolved roots (scenes and stores must lie under them; the state folder holds none)."""

    settings: ServerSettings
    db: JobsDB
    executor: Executor
    scene_root: Path
    store_root: Path
    state_dir: Path


def context(request: Request) -> ServerContext:
    return request.app.state.ctx


_bearer = HTTPBearer(auto_error=False, description="The server's API token.")


def auth(request: Request, cred: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    token = context(request).settings.token
    if cred is None or cred.scheme.lower() != "bearer" or not hmac.compare_digest(
        cred.credentials.encode(), token.encode()
    ):
        raise HTTPException(401, detail="missing or invalid bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


router = APIRouter()


@router.get("/healthz", tags=["server"])
def healthz(ctx: ServerContext = Depends(context)) -> dict:
    """Liveness (no auth): job counts per state and busy workers."""
    return {"status": "ok", "jobs": ctx.db.counts(), "workers": ctx.settings.workers,
            "ready_workers": ctx.executor.ready(), "busy_workers": ctx.executor.busy()}


@router.get("/schema", tags=["jobs"], dependencies=[Depends(auth)],
            responses=_AUTH)
def schema() -> dict:
    """JSON schema of the JobSpec body of POST /jobs."""
    from patchflow.service.job.spec import json_schema

    return json_schema()


@router.post("/jobs", status_code=202, tags=["jobs"], dependencies=[Depends(auth)],
             openapi_extra=_SPEC_BODY, responses=_SUBMIT_RESPONSES)
async def submit(request: Request) -> JSONResponse:
    """Queue a job. 202 with its id; 422 lists each bad field; 400 for paths outside the
    roots; 409 for a store that holds another job; 413 for an oversized body."""
    from patchflow.service.job.spec import JobSpec

    ctx = context(request)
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
    body = _confine_body(dict(body), ctx, job_id)
    try:
        spec = JobSpec.model_validate(body)
    except ValidationError as err:
        return JSONResponse({"detail": _field_errors(err)}, status_code=422)
    await _check_spec(spec, ctx)
    job = ctx.db.add(job_id, spec.name, spec.output.store, spec.model_dump_json())
    ctx.executor.notify()
    return JSONResponse(public(job, full=False), status_code=202,
                        headers={"Location": f"/jobs/{job_id}"})


@router.get("/jobs", tags=["jobs"], dependencies=[Depends(auth)],
            responses=_AUTH)
def list_jobs(state: str | None = None, limit: int = 100, offset: int = 0,
              ctx: ServerContext = Depends(context)) -> dict:
    """Jobs, newest first; `state` filters by the state each job is shown in (queued,
    starting, running, cancelling, done, failed, cancelled)."""
    if state is not None and state not in PUBLIC_STATES:
        raise HTTPException(422, detail=[{"field": "state", "msg": f"unknown state {state!r} "
                                          f"(one of {', '.join(PUBLIC_STATES)})",
                                          "type": "value_error"}])
    if not (1 <= limit <= 1000) or offset < 0:
        raise HTTPException(422, detail=[{"field": "limit", "msg": "limit must be in [1, 1000] "
                                          "and offset >= 0", "type": "value_error"}])
    jobs, total = ctx.db.list(state=state, limit=limit, offset=offset)
    return {"jobs": [public(j, full=False) for j in jobs], "total": total}


@router.get("/jobs/{job_id}", tags=["jobs"], dependencies=[Depends(auth)],
            responses={**_AUTH, **_NOT_FOUND})
def job_status(job_id: str, ctx: ServerContext = Depends(context)) -> dict:
    """State, per-stage progress (tasks done/total per group), timings, error, summary."""
    return public(_get_job(ctx, job_id))


@router.delete("/jobs/{job_id}", status_code=202, tags=["jobs"], dependencies=[Depends(auth)],
               responses={**_AUTH, **_NOT_FOUND, 409: {"model": ErrorMessage,
                          "description": "The job already finished."}})
def cancel(job_id: str, ctx: ServerContext = Depends(context)) -> dict:
    """Cancel a queued or running job (409 when it already finished)."""
    job = _get_job(ctx, job_id)
    if job["state"] in FINAL_STATES:
        raise HTTPException(409, detail=f"job {job_id} already finished ({job['state']})")
    state = ctx.db.request_cancel(job_id)
    if state == "running":
        ctx.executor.cancel(job_id)
    return public(_get_job(ctx, job_id), full=False)


@router.get("/jobs/{job_id}/artifacts", tags=["artifacts"], dependencies=[Depends(auth)],
            responses={**_AUTH, **_NOT_FOUND})
def list_artifacts(job_id: str, ctx: ServerContext = Depends(context)) -> dict:
    """Downloadable outputs: the fused PLY and a depth preview PNG per reconstructed view."""
    job = _get_job(ctx, job_id)
    arts = artifacts_of(job, ctx.store_root)
    return {"artifacts": [
        {"name": n, "media_type": a["media_type"], "size_bytes": a["size_bytes"],
         "url": f"/jobs/{job_id}/artifacts/{n}"} for n, a in sorted(arts.items())]}


@router.get("/jobs/{job_id}/artifacts/{name}", tags=["artifacts"], dependencies=[Depends(auth)],
            responses={**_AUTH, **_NOT_FOUND})
def get_artifact(job_id: str, name: str, ctx: ServerContext = Depends(context)) -> Response:
    """Download one artifact by name (see the listing)."""
    job = _get_job(ctx, job_id)
    art = artifacts_of(job, ctx.store_root).get(name)
    if art is None:
        raise HTTPException(404, detail=f"job {job_id} has no artifact {name!r}")
    if "path" in art:
        return FileResponse(art["path"], media_type=art["media_type"], filename=name)
    stage, view = art["preview"]
    return _preview(job, stage, view, ctx.state_dir / "previews" / job_id / name)


# ----------------------------------------------------------------------------- helpers
def _get_job(ctx: ServerContext, job_id: str) -> dict:
    job = ctx.db.get(job_id)
    if job is None:
        raise HTTPException(404, detail=f"no job {job_id!r}")
    return job


def public(job: dict, full: bool = True) -> dict:
    """The JSON of a job row: state (with 'cancelling' and 'starting'), progress with
    fractions, links; with full, also timings, warnings, the run summary and the spec."""
    state = shown_state(job)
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


def _confine_body(body: dict, ctx: ServerContext, job_id: str) -> dict:
    """The submitted body with scene.path, masks.path and output.store made absolute inside
    the server's roots, or scene.path / output.store normalised under an allowed S3 prefix (a
    store per job when output is left out); 400/422 when they escape."""
    scene = body.get("scene")
    if isinstance(scene, dict) and "path" in scene:
        body["scene"] = {**scene, "path": _confine(scene["path"], ctx.scene_root, "scene.path",
                                                   ctx.settings.allow_s3)}
    masks = body.get("masks")
    if isinstance(masks, dict) and "path" in masks:  # mask folders live with the scenes
        body["masks"] = {**masks, "path": _confine(masks["path"], ctx.scene_root, "masks.path")}
    output = body.get("output")
    if output is None:
        name = body.get("name") if isinstance(body.get("name"), str) else "job"
        body["output"] = {"store": str(ctx.store_root / f"{name}-{job_id}.zarr")}
    elif isinstance(output, dict) and "store" in output:
        body["output"] = {**output, "store": _confine(output["store"], ctx.store_root, "output.store",
                                                      ctx.settings.allow_s3)}
    store_path = body.get("output", {}).get("store") if isinstance(body.get("output"), dict) else None
    if isinstance(store_path, str) and Path(store_path).is_relative_to(ctx.state_dir):
        raise HTTPException(400, detail="output.store: the server's state folder cannot hold a store")
    return body


async def _check_spec(spec: JobSpec, ctx: ServerContext) -> None:
    """400 for what a valid spec may still get wrong on this server: compute.mode 'ray'
    without a cluster, scene sub-folders or image names outside the scene root (or the S3
    scene prefix), a missing scene folder or prefix, a store that is not a job store; 409 for
    a store of another job."""
    from starlette.concurrency import run_in_threadpool

    from patchflow.storage.store import is_url

    if spec.compute.mode == "ray" and not ctx.settings.ray_address:
        raise HTTPException(400, detail="compute.mode 'ray': this server runs jobs on its own "
                            "workers (start it with --ray-address to use a cluster); use "
                            "compute.mode 'local' or `patchflow submit`")
    if is_url(spec.scene.path):
        await _check_s3_scene(spec)
    else:
        await _check_local_scene(spec, ctx)
    if is_url(spec.output.store):
        if await run_in_threadpool(_s3_exists, spec.output.store, "output.store"):
            await run_in_threadpool(_check_existing_store, spec, ctx.db)
    elif Path(spec.output.store).exists():
        _check_existing_store(spec, ctx.db)


_SCENE_SUBS = ("images_dir", "sparse_dir", "cams_dir", "pair_file")


async def _check_local_scene(spec: JobSpec, ctx: ServerContext) -> None:
    """400 for scene sub-folders or image names (absolute, '..', symlinks) outside the scene
    root, or a scene folder that does not exist."""
    from starlette.concurrency import run_in_threadpool

    from patchflow.service.errors import PatchflowInputError
    from patchflow.service.scenes.paths import check_image_paths

    for sub in _SCENE_SUBS:
        rel = getattr(spec.scene, sub, None)
        if isinstance(rel, str):
            inner = (Path(spec.scene.path) / rel).resolve()
            if not inner.is_relative_to(ctx.scene_root):
                raise HTTPException(400, detail=f"scene.{sub}: {rel!r} is outside the allowed root "
                                    f"{ctx.scene_root}")
    if not Path(spec.scene.path).is_dir():
        raise HTTPException(400, detail=f"scene.path: {spec.scene.path} is not a folder")
    try:
        await run_in_threadpool(check_image_paths, spec, [ctx.scene_root])
    except PatchflowInputError as err:
        raise HTTPException(400, detail=str(err)) from None


async def _check_s3_scene(spec: JobSpec) -> None:
    """400 for scene sub-folders that leave the S3 scene prefix (absolute, '..') or a prefix
    with no object under it. Image names are confined to the scene's local mirror when the
    job reads it (service.scenes.remote, service.scenes.paths)."""
    from pathlib import PurePosixPath

    from starlette.concurrency import run_in_threadpool

    for sub in _SCENE_SUBS:
        rel = getattr(spec.scene, sub, None)
        if isinstance(rel, str):
            p = PurePosixPath(rel)
            if p.is_absolute() or ".." in p.parts or "://" in rel or "\\" in rel:
                raise HTTPException(400, detail=f"scene.{sub}: {rel!r} must be a relative path "
                                    f"inside the scene prefix {spec.scene.path} (no '..')")
    if not await run_in_threadpool(_s3_exists, spec.scene.path, "scene.path"):
        raise HTTPException(400, detail=f"scene.path: no object under {spec.scene.path} (bucket "
                            "or prefix missing)")


def _s3_exists(url: str, what: str) -> bool:
    """Whether anything lies under the s3:// `url`; 400 naming `what` when S3 cannot be asked."""
    from patchflow.service.server.s3_prefixes import s3_prefix_exists

    try:
        return s3_prefix_exists(url)
    except (OSError, ValueError) as err:  # PermissionError, no such bucket, bad endpoint...
        raise HTTPException(400, detail=f"{what}: cannot read {url}: {type(err).__name__}: "
                            f"{err}") from None


def _check_existing_store(spec: JobSpec, db: JobsDB) -> None:
    from patchflow.service.job.spec import spec_hash
    from patchflow.storage.store import JobStore, StoreError

    try:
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


def artifacts_of(job: dict, store_root: Path) -> dict[str, dict]:
    """Name -> {path or preview (stage, view), media_type, size_bytes} of a job's outputs:
    its PLY and mesh (when inside the store root) and a depth preview per reconstructed
    reference view of the final stage."""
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
            from patchflow.storage.store import JobStore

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


def _preview(job: dict, stage: int, view: int, cache: Path) -> Response:
    """The depth preview PNG of (stage, view) over the view's depth range, cached in `cache`
    until the maps are rewritten (their done-marker's time stamp)."""
    from patchflow.storage.export import depth_preview_png
    from patchflow.storage.store import JobStore

    marker = JobStore.open(job["store"], read_only=True).marker("maps", stage, view) or {}
    stamp = str(marker.get("done_at"))
    if cache.is_file() and cache.with_suffix(".stamp").is_file() and \
            cache.with_suffix(".stamp").read_text() == stamp:
        return FileResponse(cache, media_type="image/png", filename=cache.name)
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


def _field_errors(err: ValidationError) -> list[dict]:
    items = []
    for e in err.errors(include_url=False):
        msg = str(e.get("msg", "invalid value"))
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if e.get("type") == "extra_forbidden":
            msg = "unknown field (not part of the job spec; check the spelling)"
        items.append({"field": field_path(tuple(e.get("loc", ()))), "msg": msg,
                      "type": e.get("type"), "loc": list(e.get("loc", ()))})
    return items


def _confine(raw: Any, root: Path, what: str, allow_s3: tuple[str, ...] = ()) -> str:
    """Absolute path of `raw` (relative to `root`) that must stay inside `root`, or `raw`
    normalised when it is an s3:// URL under one of `allow_s3`; 400 if neither."""
    from patchflow.service.job.spec import path_problem

    if not isinstance(raw, str) or not raw.strip():
        raise HTTPException(422, detail=[{"field": what, "msg": "must be a non-empty path", "type": "value_error"}])
    problem = path_problem(raw)  # NUL bytes, over-long names...: a field error, not a 500
    if problem is not None:
        raise HTTPException(422, detail=[{"field": what, "msg": f"path {problem}", "type": "value_error"}])
    if "://" in raw:
        return _confine_url(raw, root, what, allow_s3)
    p = Path(raw).expanduser()
    if not p.is_absolute():
        p = root / p
    resolved = p.resolve()
    if not resolved.is_relative_to(root):
        raise HTTPException(400, detail=f"{what}: {raw!r} is outside the allowed root {root}")
    return str(resolved)


def _confine_url(raw: str, root: Path, what: str, allow_s3: tuple[str, ...]) -> str:
    """`raw` normalised when it is an s3:// URL under one of `allow_s3` (whole segments);
    400 naming `what` and the allowed prefixes otherwise."""
    from patchflow.service.server.s3_prefixes import allowed_prefix, normalise_s3_url

    if not allow_s3:
        raise HTTPException(400, detail=f"{what}: URLs are not accepted by this server (it "
                            f"allows no S3 prefix: see `patchflow serve --allow-s3`); give a "
                            f"path under {root}")
    allowed = ", ".join(allow_s3)
    try:
        prefix = allowed_prefix(raw, allow_s3)
    except ValueError as err:
        raise HTTPException(400, detail=f"{what}: {err}; this server accepts s3:// URLs under "
                            f"{allowed} only") from None
    if prefix is None:
        raise HTTPException(400, detail=f"{what}: URL {raw!r} is outside the S3 prefixes this "
                            f"server allows ({allowed}); give a URL under one of them or a "
                            f"path under {root}")
    return normalise_s3_url(raw)
