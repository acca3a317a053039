"""Stop a Ray job submitted with `patchflow submit`; complete outputs stay in the store, so
submitting the same spec again resumes where it stopped. Ray sends the driver SIGTERM: tasks
not started yet are skipped, the store's state becomes 'cancelled' (as for DELETE /jobs/ID of
the REST trigger) and the Ray job ends STOPPED."""
from __future__ import annotations

import argparse

from patchflow.service.commands.submit import add_address


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("job_id", metavar="ID", help="Ray job (submission) id printed by submit")
    add_address(parser)


def main(args: argparse.Namespace) -> int:
    from patchflow.service.cluster import job_call, jobs_client

    client = jobs_client(args.address)
    stopped = job_call(client.stop_job, args.job_id, what="stop the job")
    if stopped:
        print(f"{args.job_id}: stop requested")
    else:
        print(f"{args.job_id}: already finished, nothing to stop")
    return 0
