"""Submit a job spec to a Ray cluster through the Ray Jobs API; prints the Ray job id.

The spec (with --preset applied and its paths made absolute) travels with the submission
(Ray's runtime_env working_dir). On the cluster the entrypoint runs `patchflow run job.json
--address auto` with this interpreter: the absolute path of the Python running this command
(`<python> -m patchflow`, so a virtualenv need not be activated on the node), else a
`patchflow` on the node's PATH. A node therefore needs patchflow installed at the same path as
the submitting virtualenv (a shared filesystem or the same image), or on its PATH. The scene
folder and output.store must be paths that every node sees (a shared filesystem mounted at the
same place; s3:// stores via s3fs are planned). Follow the job with `patchflow
status|logs|cancel ID --address ...`; `patchflow cancel` stops it cooperatively (the store's
state becomes 'cancelled', as for a REST cancel).
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import time
from enum import Enum
from pathlib import Path

TERMINAL = {"SUCCEEDED", "FAILED", "STOPPED"}

# Exit codes of `patchflow status` (and `submit --wait`) per Ray job status; 1 and 2 keep the
# CLI-wide meaning (1: could not talk to the cluster, 2: bad input such as an unknown job id).
STATUS_EXIT = {"SUCCEEDED": 0, "FAILED": 3, "STOPPED": 4, "PENDING": 5, "RUNNING": 5}
STATUS_EXIT_HELP = """\
exit codes:
  0  SUCCEEDED
  1  the cluster could not be reached or refused the request (one line on stderr)
  2  bad input (no --address, unknown job id)
  3  FAILED
  4  STOPPED (cancelled)
  5  PENDING or RUNNING (not ended yet; --wait never returns it)
"""

# Seconds Ray's job supervisor waits after SIGTERM before it SIGKILLs the driver (Ray's
# default is 3): time for `patchflow run` to stop its tasks and record 'cancelled'.
STOP_WAIT_S = 20


def add_address(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--address", metavar="URL",
                        help="Ray Jobs API of the cluster head, http://HEAD:8265 (default: "
                        "$RAY_API_SERVER_ADDRESS)")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = STATUS_EXIT_HELP.replace("exit codes:", "exit codes with --wait:", 1)
    parser.add_argument("spec", help="job spec file (.yaml, .yml or .json)")
    add_address(parser)
    parser.add_argument("--preset", metavar="NAME", help="named preset (fast, quality, full, paper, hr) filling the fields the spec leaves out; the spec's own fields win")
    parser.add_argument("--overwrite", action="store_true",
                        help="recompute outputs that are already complete in the store")
    parser.add_argument("--job-id", metavar="ID", help="submission id to use (default: Ray picks)")
    parser.add_argument("--entrypoint-command", default=None, metavar="CMD",
                        help="how the cluster starts patchflow (default: this interpreter, "
                        f"'{sys.executable} -m patchflow', else 'patchflow' on the node's "
                        "PATH; e.g. '/opt/venv/bin/python -m patchflow')")
    parser.add_argument("--wait", action="store_true",
                        help="wait for the job to end, then print its logs; exit 0 only on success")


def status_str(status) -> str:
    """A Ray job status (ray's JobStatus enum, or its text) as its bare name, e.g. 'RUNNING'."""
    return str(status.value if isinstance(status, Enum) else status).split(".")[-1]


def exit_code(status: str) -> int:
    """The exit code for a Ray job status (see STATUS_EXIT_HELP)."""
    return STATUS_EXIT.get(status, 5)


def entrypoint(args: str, command: str | None = None) -> str:
    """The shell command the cluster runs: `command args` when given; otherwise this
    interpreter's absolute path with `-m patchflow` when that file exists on the node, else
    `patchflow` from the node's PATH, else a one-line explanation and exit 127."""
    if command:
        return f"{command} {args}"
    py = shlex.quote(os.path.abspath(sys.executable))
    missing = shlex.quote(
        f"patchflow: neither {os.path.abspath(sys.executable)} (the submitting interpreter) nor "
        "a 'patchflow' command exists on this node; install patchflow there at the same path "
        "or on the PATH of 'ray start', or pass --entrypoint-command to patchflow submit")
    return (f"if [ -x {py} ]; then exec {py} -m patchflow {args}; "
            f"elif command -v patchflow >/dev/null 2>&1; then exec patchflow {args}; "
            f"else echo {missing} >&2; exit 127; fi")


def wait_for(client, job_id: str, poll_s: float = 1.0, timeout_s: float | None = None) -> str:
    from patchflow.service.cluster import job_call

    t0 = time.monotonic()
    while True:
        st = status_str(job_call(client.get_job_status, job_id))
        if st in TERMINAL:
            return st
        if timeout_s is not None and time.monotonic() - t0 > timeout_s:
            return st
        time.sleep(poll_s)


def main(args: argparse.Namespace) -> int:
    from patchflow.service.cluster import call, job_call, jobs_client
    from patchflow.service.job.spec import apply_preset, load_spec

    spec = load_spec(args.spec)
    if args.preset:
        spec = apply_preset(spec, args.preset)
    client = jobs_client(args.address)
    with tempfile.TemporaryDirectory(prefix="patchflow-submit-") as tmp:
        (Path(tmp) / "job.json").write_text(spec.model_dump_json(indent=2))
        run_args = "run job.json --address auto" + (" --overwrite" if args.overwrite else "")
        kwargs = {}
        if args.job_id:
            kwargs["submission_id"] = args.job_id
        job_id = call(
            client.submit_job,
            what="submit the job",
            entrypoint=entrypoint(run_args, args.entrypoint_command),
            runtime_env={"working_dir": tmp,
                         "env_vars": {"RAY_JOB_STOP_WAIT_TIME_S": str(STOP_WAIT_S)}},
            metadata={"patchflow_job": spec.name, "store": str(spec.output.store)},
            entrypoint_num_cpus=0,
            **kwargs,
        )
    print(job_id)
    sys.stdout.flush()
    if not args.wait:
        return 0
    final = wait_for(client, job_id)
    print(job_call(client.get_job_logs, job_id, what="read the job's logs"), end="")
    print(f"job {job_id}: {final}")
    return exit_code(final)
