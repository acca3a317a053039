"""Does `patchflow adapt` on hololens_000_dev improve the learned scorer on its evaluation frames?

1. Builds a COLMAP scene of hololens_000_dev without the evaluation frames of
   `benchmarks/depth_quality.py` and their 4 neighbours on each side (the training exclusion list,
   `service.learning.datasets.frame_exclusion`) in `--work` (outside the repository): the 106 other images
   (copied: scene folders must hold their images) and the sparse model with the excluded images
   deregistered.
2. Runs `service.learning.adaptation.adapt` on it (`patchflow adapt` without the command line) for
   `--minutes`, from `--init` (default: the shipped weights). The pseudo-label run and the
   checkpoint live in `--work`, so a second call continues (or use `--restart`).
3. Scores the adapted weights on the evaluation frames with depth_quality's `--configs`, which
   the adaptation never saw. Compare with the same configs run with `--weights` of the start
   weights (or the tables in docs/model_card.md).

Usage: .venv/bin/python benchmarks/adapt_quality.py --work /tmp/adapt_holo --minutes 35
       [--init WEIGHTS] [--restart] [--configs learned-default,learned+gc] [--threads 1]
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import depth_quality as dq  # noqa: E402


def subset_scene(work: Path) -> Path:
    """hololens_000_dev without the excluded frames, as a COLMAP scene in work/scene."""
    import pycolmap

    from patchflow.service.learning.datasets import frame_exclusion

    scene = work / "scene"
    if (scene / "sparse" / "images.txt").is_file():
        return scene
    excluded = frame_exclusion()
    rec = pycolmap.Reconstruction(str(dq.SCENE / "sparse"))
    for im in list(rec.images.values()):
        if int(Path(im.name).stem) in excluded:
            rec.deregister_frame(im.frame_id)
    (scene / "images").mkdir(parents=True, exist_ok=True)
    kept = 0
    for im in rec.images.values():
        if im.has_pose:
            shutil.copy2(dq.SCENE / "images" / im.name, scene / "images" / im.name)
            kept += 1
    (scene / "sparse").mkdir(exist_ok=True)
    rec.write_text(str(scene / "sparse"))
    print(f"scene: {kept} images of hololens_000_dev in {scene} ({len(excluded)} frame numbers excluded)")
    return scene


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True, help="scratch folder (scene, job store, weights)")
    ap.add_argument("--minutes", type=float, default=35.0)
    ap.add_argument("--init", default="", help="weights to start from (default: the shipped ones)")
    ap.add_argument("--restart", action="store_true", help="ignore an earlier adaptation checkpoint")
    ap.add_argument("--configs", default="learned-default,learned+gc")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    import torch

    from patchflow.service.learning.adaptation import AdaptConfig, adapt
    from patchflow.service.job.spec import JobSpec

    torch.set_num_threads(args.threads)
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    scene = subset_scene(work)
    spec = JobSpec(name="hololens-adapt", scene={"type": "colmap", "path": str(scene)},
                   output={"store": str(work / "job.zarr")})
    out = work / "adapted.pt"
    res = adapt(spec, AdaptConfig(minutes=args.minutes, out=out, init=Path(args.init) if args.init else None,
                                  restart=args.restart, progress=False))
    if res is None:
        print("the pseudo-label run did not finish", file=sys.stderr)
        return 1
    print(f"adapted: {res.steps} steps, {res.wall_s / 60:.1f} min; validation {res.validation}")
    return dq.main(["--configs", args.configs, "--weights", str(out), "--threads", str(args.threads)])


if __name__ == "__main__":
    raise SystemExit(main())
