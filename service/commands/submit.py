"""Submit a job spec to a Ray cluster through the Ray Jobs API; prints the Ray job id.

The spec (with --preset applied and its paths made absolute) travels with the submission;
on the cluster the entrypoint runs `patchflow run <spec> --address auto`, so the driver and
all tasks run there. The scene folder and output.store must be paths that every node sees
(a shared filesystem mounted at the same place; s3:// stores via s3fs are planned). Follow
the job with `patchflow status|logs|cancel ID --address ...`.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

TERMINAL = {"SUCCEEDED", "FAILED", "STOPPED"}


def add_address(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--address", metavar="URL",
                        help="Ray Jobs API of the cluster head, http://HEAD:8265 (default: "
                        "$RAY_API_SERVER_ADDRESS)")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="job spec file (.yaml, .yml or .json)")
    add_address(parser)
    parser.add_argument("--preset", metavar="NAME", help="named preset (fast, quality, paper, hr) filling the fields the spec leaves out; the spec's own fields win")
    parser.add_argument("--overwrite", action="store_true",
                        help="recompute outputs that are already complete in the store")
    parser.add_argument("--job-id", metavar="ID", help="submission id to use (default: Ray picks)")
    parser.add_argument("--entrypoint-command", default="patchflow", metavar="CMD",
                        help="how the cluster starts patchflow (default: 'patchflow'; e.g. "
                        "'/opt/venv/bin/python -m service.cli')")
    parser.add_argument("--wait", action="store_true",
                        help="wait for the job to end, then print its logs; exit 0 only on success")


def status_str(status) -> str:
    return str(getattr(status, "value", status)).split(".")[-1]


def wait_for(client, job_id: str, poll_s: float = 1.0, timeout_s: float | None = None) -> str:
    from service.cluster import job_call

    t0 = time.monotonic()
    while True:
        st = status_str(job_call(client.get_job_status, job_id))
        if st in TERMINAL:
            return st
        if timeout_s is not None and time.monotonic() - t0 > timeout_s:
            return st
        time.sleep(poll_s)


def main(args: argparse.Namespace) -> int:
    from service.cluster import jobs_client
    from service.spec import apply_preset, load_spec

    spec = load_spec(args.spec)
    if args.preset:
        spec = apply_preset(spec, args.preset)
    client = jobs_client(args.address)
    with tempfile.TemporaryDirectory(prefix="patchflow-submit-") as tmp:
        (Path(tmp) / "job.json").write_text(spec.model_dump_json(indent=2))
        cmd = f"{args.entrypoint_command} run job.json --address auto"
        if args.overwrite:
            cmd += " --overwrite"
        kwargs = {}
        if args.job_id:
            kwargs["submission_id"] = args.job_id
        job_id = client.submit_job(
            entrypoint=cmd,
            runtime_env={"working_dir": tmp},
            metadata={"patchflow_job": spec.name, "store": str(spec.output.store)},
            entrypoint_num_cpus=0,
            **kwargs,
        )
    print(job_id)
    sys.stdout.flush()
    if not args.wait:
        return 0
    final = wait_for(client, job_id)
    print(client.get_job_logs(job_id), end="")
    print(f"job {job_id}: {final}")
    return 0 if final == "SUCCEEDED" else 1
