"""Reconstruct patchflow's built-in synthetic scene locally: the quickest first run.

Renders a small textured scene (lossless PNGs and a COLMAP text model) into OUT/scene,
writes OUT/job.yaml (local compute, the 'fast' preset), runs it with embedded Ray and
prints where the point cloud and the store are. Takes about 1-3 minutes on 2 CPU cores.
Run it again to see resuming: complete work is skipped.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="outputs/demo", metavar="DIR",
                        help="output folder for scene/, job.yaml, job.zarr (default outputs/demo)")
    parser.add_argument("--views", type=int, default=8, metavar="N", help="number of views (8)")
    parser.add_argument("--size", default="320x240", metavar="WxH",
                        help="rendered image size (default 320x240)")
    parser.add_argument("--preset", default="fast", help="preset applied to the job (fast)")
    parser.add_argument("--overwrite", action="store_true", help="recompute everything")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _size(text: str) -> tuple[int, int]:
    from patchflow.service.errors import PatchflowInputError

    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise PatchflowInputError(f"expected WIDTHxHEIGHT, e.g. 320x240, got '{text}'",
                                  field="--size") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise PatchflowInputError(f"size must be within 16..4096 px per side, got {text}",
                                  field="--size")
    return w, h


def main(args: argparse.Namespace) -> int:
    from patchflow.service.commands.run import print_summary
    from patchflow.service.scenes.demo import write_demo_job
    from patchflow.service.errors import PatchflowInputError
    from patchflow.service.job.runner import run_job
    from patchflow.service.job.spec import load_spec

    if not (3 <= args.views <= 64):
        raise PatchflowInputError(f"--views must be within 3..64, got {args.views}", field="--views")
    w, h = _size(args.size)
    out = Path(args.out)
    job = out / "job.yaml"
    print(f"rendering the synthetic demo scene ({args.views} views, {w}x{h}) into {out / 'scene'}")
    job = write_demo_job(out, preset=args.preset, num_views=args.views, height=h, width=w)
    print(f"job spec: {job}")
    spec = load_spec(job)
    result = run_job(spec, progress=not args.no_progress, overwrite=args.overwrite)
    print_summary(result.to_summary(), as_json=args.json)
    if result.done:
        print("open the point cloud in MeshLab / CloudCompare / Open3D; inspect the store with "
              f"`patchflow inspect {result.store}`")
    return 0 if result.done else 1
