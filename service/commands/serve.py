"""`patchflow serve`: run the REST trigger (FastAPI under uvicorn).

Reads the API token from $PATCHFLOW_API_TOKEN or --token-file (required: the server never runs
without auth), confines scenes and stores to --scene-root / --store-root (and s3:// scenes and
stores to the prefixes of --allow-s3 / $PATCHFLOW_ALLOW_S3), and keeps its job table in
--state-dir (default <store-root>/.patchflow-server) so a restart loses no job.
"""
from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from patchflow.service.errors import PatchflowInputError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Start the REST trigger: POST /jobs (JobSpec JSON), GET /jobs, GET /jobs/{id}, "
        "DELETE /jobs/{id}, GET /jobs/{id}/artifacts[/{name}]; OpenAPI page at /docs. "
        "Clients send 'Authorization: Bearer <token>'."
    )
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    parser.add_argument("--scene-root", default=".", help="scenes must lie under this folder "
                        "(relative scene.path resolves against it; default: current folder)")
    parser.add_argument("--store-root", default="patchflow-jobs", help="job stores must lie under "
                        "this folder (relative output.store resolves against it; default "
                        "./patchflow-jobs)")
    parser.add_argument("--state-dir", default=None, help="job database, worker logs, preview "
                        "cache (default <store-root>/.patchflow-server)")
    parser.add_argument("--token-file", default=None, help="file holding the API token "
                        "(otherwise $PATCHFLOW_API_TOKEN)")
    parser.add_argument("--workers", type=int, default=1, help="jobs run at the same time, one "
                        "worker process each with its own warm Ray (default 1)")
    parser.add_argument("--job-cpus", type=int, default=None, help="CPUs of each worker's local "
                        "Ray (default: all cores / workers)")
    parser.add_argument("--ray-address", default=None, help="run every job on this Ray cluster "
                        "instead of local Ray (e.g. ray://head:10001)")
    parser.add_argument("--max-request-kb", type=int, default=1024, help="largest accepted request "
                        "body, KiB (default 1024; larger -> 413)")
    parser.add_argument("--cancel-grace-s", type=float, default=15.0, help="seconds a running job "
                        "gets to stop after DELETE before its worker is killed (default 15)")
    parser.add_argument("--max-interruptions", type=int, default=5, help="times a job may be cut "
                        "short by its worker dying or its Ray failing before it is failed (its "
                        "own errors fail it at once; server restarts never count; default 5)")
    parser.add_argument("--allow-s3", action="append", default=[], metavar="S3_PREFIX",
                        help="accept scene.path and output.store URLs under this prefix "
                        "(s3://bucket or s3://bucket/prefix, whole path segments: s3://b/pre "
                        "does not allow s3://b/prefix2); repeatable, added to the "
                        "whitespace-separated $PATCHFLOW_ALLOW_S3. Default: no URL is accepted. "
                        "Credentials and endpoint: the AWS_* variables, as for s3:// stores")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])


def read_allow_s3(flags: list[str]) -> tuple[str, ...]:
    """The normalised S3 prefixes of $PATCHFLOW_ALLOW_S3 (whitespace-separated) and the
    --allow-s3 flags; PatchflowInputError naming the bad one."""
    from patchflow.service.server.s3_prefixes import normalise_s3_url

    out: list[str] = []
    for where, values in (("PATCHFLOW_ALLOW_S3", os.environ.get("PATCHFLOW_ALLOW_S3", "").split()),
                          ("--allow-s3", flags)):
        for value in values:
            try:
                out.append(normalise_s3_url(value.strip()))
            except ValueError as err:
                raise PatchflowInputError(f"{err} (give s3://bucket or s3://bucket/prefix)",
                                          field=where) from None
    return tuple(dict.fromkeys(out))


def read_token(token_file: str | None) -> str:
    """The API token from the file or $PATCHFLOW_API_TOKEN (PatchflowInputError if neither)."""
    if token_file:
        p = Path(token_file)
        try:
            token = p.read_text(encoding="utf-8").strip()
        except OSError as err:
            raise PatchflowInputError(f"cannot read the token file: {err}", path=str(p)) from None
        if not token:
            raise PatchflowInputError("the token file is empty", path=str(p))
    else:
        token = os.environ.get("PATCHFLOW_API_TOKEN", "").strip()
        if not token:
            raise PatchflowInputError(
                "no API token: set PATCHFLOW_API_TOKEN or pass --token-file (the server never "
                "runs without authentication)", field="token"
            )
    if len(token) < 8:
        raise PatchflowInputError("the API token must have at least 8 characters", field="token")
    return token


def main(args: argparse.Namespace) -> int:
    import uvicorn

    from patchflow.service.server.api import create_app
    from patchflow.service.server.settings import ServerSettings

    token = read_token(args.token_file)
    scene_root = Path(args.scene_root).expanduser().resolve()
    store_root = Path(args.store_root).expanduser().resolve()
    if not scene_root.is_dir():
        raise PatchflowInputError("scene root is not a folder", path=str(scene_root), field="--scene-root")
    store_root.mkdir(parents=True, exist_ok=True)
    state_dir = Path(args.state_dir).expanduser().resolve() if args.state_dir else store_root / ".patchflow-server"
    if args.workers < 1:
        raise PatchflowInputError("must be >= 1", field="--workers")
    if not 1 <= args.max_interruptions <= 100:
        raise PatchflowInputError("must be in [1, 100]", field="--max-interruptions")
    allow_s3 = read_allow_s3(args.allow_s3)
    settings = ServerSettings(
        token=token,
        allow_s3=allow_s3,
        scene_root=scene_root,
        store_root=store_root,
        state_dir=state_dir,
        workers=args.workers,
        job_cpus=args.job_cpus,
        ray_address=args.ray_address,
        max_request_bytes=max(1, args.max_request_kb) * 1024,
        cancel_grace_s=args.cancel_grace_s,
        max_interruptions=args.max_interruptions,
    )
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if allow_s3:
        logging.getLogger("patchflow.api").info("s3:// scenes and stores allowed under: %s",
                                                ", ".join(allow_s3))
    app = create_app(settings)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, access_log=False)
    return 0
