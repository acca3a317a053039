"""Run a job spec with Ray: locally (embedded Ray, the default) or on a cluster (--address).

Reads the spec (YAML or JSON), applies an optional preset, imports the scene into the job's
store, runs every feature / PatchMatch stage / fusion task and writes the PLY. Work whose
outputs are already complete in the store is skipped, so rerunning after a crash resumes.
SIGTERM (what `patchflow cancel` sends through Ray's job stop) or Ctrl-C stops the job
cooperatively: the store's state becomes 'cancelled' and a rerun resumes.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="job spec file (.yaml, .yml or .json)")
    parser.add_argument("--preset", metavar="NAME",
                        help="named preset (fast, quality, full, paper, hr) filling the fields the spec leaves out; the spec's own fields win")
    parser.add_argument("--overwrite", action="store_true",
                        help="recompute outputs that are already complete in the store")
    parser.add_argument("--address", metavar="ADDR",
                        help="Ray address to connect to instead of the spec's compute mode: "
                        "'local' (embedded Ray), 'auto' (the cluster this machine belongs to, "
                        "what `patchflow submit` uses) or HOST:PORT / ray://HOST:10001")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def print_summary(summary: dict, as_json: bool = False) -> None:
    """Print a run's summary (`RunResult.to_summary()`): as JSON, or one line per group."""
    if as_json:
        print(json.dumps(summary, indent=2, default=str))
        return
    state = summary.get("state")
    print(f"job {summary.get('name')}: {state} (run {summary.get('run_id')})")
    computed = summary.get("computed", {})
    skipped = summary.get("skipped", {})
    timings = summary.get("timings", {})
    for group, total in summary.get("counts", {}).items():
        t = timings.get(group)
        tt = f", finished at {t:.1f} s" if t is not None else ""
        print(f"  {group:>9}: {total} tasks, {computed.get(group, 0)} computed, "
              f"{skipped.get(group, 0)} skipped{tt}")
    if "total" in timings:
        print(f"  wall time: {timings['total']:.1f} s")
    print(f"  store: {summary.get('store')}")
    if summary.get("ply"):
        print(f"  point cloud: {summary['ply']}")
    if summary.get("mesh"):
        print(f"  mesh: {summary['mesh']}")
    for w in summary.get("warnings") or []:
        print(f"  warning: {w}")


def _sigterm(signum, frame) -> None:
    sys.exit(128 + signum)


def main(args: argparse.Namespace) -> int:
    from patchflow.service.job.runner import run_job
    from patchflow.service.job.spec import apply_preset, load_spec, preset_warning

    spec = load_spec(args.spec)
    if args.preset:
        warning = preset_warning(spec, args.preset, args.spec)
        if warning:
            print(warning, file=sys.stderr)
        spec = apply_preset(spec, args.preset)
    if threading.current_thread() is threading.main_thread():
        # SIGTERM before Ray is up (Ray's driver then installs the same behaviour): raise
        # SystemExit, so that run_job records 'cancelled' instead of dying without a word.
        signal.signal(signal.SIGTERM, _sigterm)
    try:
        result = run_job(spec, address=args.address, progress=not args.no_progress,
                         overwrite=args.overwrite)
    except SystemExit:
        print(f"job {spec.name}: cancelled (stopped by a signal); the store keeps finished work "
              f"and a rerun resumes: {spec.output.store}", file=sys.stderr, flush=True)
        raise
    sys.stderr.flush()
    print_summary(result.to_summary(), as_json=args.json)
    return 0 if result.done else 1
