"""`patchflow inspect STORE`: print what a job store holds and which outputs are complete.

Read-only; never changes the store. A path that is not a patchflow store is a user error
(exit code 2 through the CLI).
"""
from __future__ import annotations

import argparse
import json

from patchflow.storage.store import JobStore, inspect_store


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Summarise a job store: the job, cameras, view pairs and depth ranges per view, and "
        "which images, features, stage maps, fused parts and confidence maps are complete, and a "
        "warning when the fused cloud is (almost) empty, with the likely reason."
    )
    parser.add_argument("store", help="path of the job's Zarr store (the spec's output.store)")
    parser.add_argument(
        "--max-views", type=int, default=50, metavar="N",
        help="list at most N views in the per-view table (default 50)",
    )
    parser.add_argument(
        "--json", action="store_true",
        help="print the completion summary as JSON instead of the report",
    )


def main(args: argparse.Namespace) -> int:
    from patchflow.service.job.fusion_step import cloud_warnings

    if args.json:
        store = JobStore.open(args.store, read_only=True)
        print(json.dumps({**store.completed(), "warnings": cloud_warnings(store)}, indent=2))
    else:
        report = inspect_store(args.store, max_views=max(0, args.max_views))
        warnings = cloud_warnings(JobStore.open(args.store, read_only=True))
        head, sep, rest = report.partition("\n\n")
        print(head + "".join(f"\nwarning   {w}" for w in warnings) + sep + rest, end="")
    return 0
