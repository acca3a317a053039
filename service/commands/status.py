"""Show the status of a Ray job submitted with `patchflow submit` (state, message, times).

The exit code tells the state, so scripts need not parse the output (see the list below).
"""
from __future__ import annotations

import argparse
import json
import time

from patchflow.service.commands.submit import STATUS_EXIT_HELP, TERMINAL, add_address, exit_code, status_str


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = STATUS_EXIT_HELP
    parser.add_argument("job_id", metavar="ID", help="Ray job (submission) id printed by submit")
    add_address(parser)
    parser.add_argument("--json", action="store_true", help="print the job info as JSON")
    parser.add_argument("--wait", action="store_true", help="poll until the job has ended")


def main(args: argparse.Namespace) -> int:
    from patchflow.service.cluster import job_call, jobs_client

    client = jobs_client(args.address)
    info = job_call(client.get_job_info, args.job_id, what="read the job's status")
    while args.wait and status_str(info.status) not in TERMINAL:
        time.sleep(1.0)
        info = job_call(client.get_job_info, args.job_id, what="read the job's status")
    state = status_str(info.status)
    if args.json:
        print(json.dumps({
            "job_id": args.job_id,
            "status": state,
            "message": info.message,
            "entrypoint": info.entrypoint,
            "metadata": info.metadata,
            "start_time": info.start_time,
            "end_time": info.end_time,
        }, indent=2, default=str))
        return exit_code(state)
    print(f"{args.job_id}: {state}")
    if info.message:
        print(f"  {info.message}")
    if info.metadata:
        for k, v in info.metadata.items():
            print(f"  {k}: {v}")
    if info.start_time:
        end = info.end_time or time.time() * 1000
        print(f"  running time: {(end - info.start_time) / 1000:.1f} s")
    return exit_code(state)
