"""Print the logs (driver output) of a Ray job submitted with `patchflow submit`."""
from __future__ import annotations

import argparse
import asyncio
import sys

from patchflow.service.commands.submit import add_address


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("job_id", metavar="ID", help="Ray job (submission) id printed by submit")
    add_address(parser)
    parser.add_argument("-f", "--follow", action="store_true",
                        help="keep printing new lines until the job ends")


async def _follow(client, job_id: str) -> None:
    async for chunk in client.tail_job_logs(job_id):
        sys.stdout.write(chunk)
        sys.stdout.flush()


def _follow_sync(client, job_id: str) -> None:
    asyncio.run(_follow(client, job_id))
    sys.stdout.flush()


def main(args: argparse.Namespace) -> int:
    from patchflow.service.cluster import call, job_call, jobs_client

    client = jobs_client(args.address)
    if args.follow:
        job_call(client.get_job_status, args.job_id)  # clean error for an unknown id
        call(_follow_sync, client, args.job_id, what="follow the job's logs")
    else:
        sys.stdout.write(job_call(client.get_job_logs, args.job_id, what="read the job's logs"))
    return 0
