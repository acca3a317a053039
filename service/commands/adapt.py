"""`patchflow adapt`: self-supervised fine-tuning of the learned scorer on one job's own images.

1. Pseudo-labels: the job's scene is reconstructed with the `quality` preset (scorer ncc,
   refinement stage, geometric consistency) into `<store>/adapt/pseudo.zarr` (same scene,
   views, image size and depth range as the job), and the pixels that fusion keeps with at
   least 3 agreeing views (2 px / 1 % / 10 degrees) become depth and normal labels, cached in
   `<store>/adapt/pseudo/`. Work already in that store is skipped.
2. Fine-tuning: the supervised stage of `pipeline/pretrain.py` (candidate classification, view
   selection, coplanarity) on random reference crops of the job's views, with a loss on the
   labelled pixels only, starting from the shipped weights (or `--init`), for `--minutes`.
3. Output: `<store>/adapt/weights.pt` (or `--out FILE`), written atomically when the time is
   up; `<store>/adapt/checkpoint.pt` lets a second `patchflow adapt` continue where the first
   stopped (the step count and optimiser state carry over). Set `learned_weights: adapted`
   (or the `--out` path) in the spec and `patchflow run` uses them.

The work is `service.learning.adaptation.adapt` (callable without the command line); the fine-tuning
loop is the one `patchflow train --pretrain-steps` runs (`service.learning.training.supervised_loop`).

examples:
  patchflow adapt job.yaml --minutes 20
  patchflow adapt job.yaml --minutes 10           # continues the run above
  patchflow adapt job.yaml --minutes 5 --out weights/scene.pt
"""
from __future__ import annotations

import argparse
from pathlib import Path

from patchflow.service.errors import PatchflowInputError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="job spec file (.yaml, .yml or .json)")
    parser.add_argument("--minutes", type=float, required=True, help="fine-tuning wall time in this invocation")
    parser.add_argument("--out", default=None, metavar="FILE",
                        help="write the adapted weights here instead of <store>/adapt/weights.pt")
    parser.add_argument("--init", default=None, metavar="WEIGHTS",
                        help="weights to start from (default: the shipped weights; ignored when resuming)")
    parser.add_argument("--restart", action="store_true", help="ignore an earlier adaptation checkpoint")
    parser.add_argument("--crop", default="288x384", help="reference crop HxW (default 288x384)")
    parser.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (default 3e-4)")
    parser.add_argument("--label-sigma", type=float, default=None,
                        help="relative depth sigma of the candidate targets at the finest scale (1/4 and 1/8 "
                        "scale: 2x and 4x; default 0.01, the pre-training value); ignored when resuming")
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in total")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--seed", type=int, default=0, help="seed of crops and pixel draws")


def main(args: argparse.Namespace) -> int:
    import torch

    from patchflow.service.learning.adaptation import AdaptConfig, adapt
    from patchflow.service.job.spec import load_spec

    if not args.minutes > 0:
        raise PatchflowInputError("must be > 0", field="--minutes")
    if not args.lr > 0:
        raise PatchflowInputError(f"{args.lr} is not a learning rate > 0", field="--lr")
    if args.label_sigma is not None and not 0 < args.label_sigma <= 0.2:
        raise PatchflowInputError(f"{args.label_sigma} is not a relative sigma in (0, 0.2]", field="--label-sigma")
    try:
        ch, cw = (int(x) for x in args.crop.lower().split("x"))
    except ValueError:
        raise PatchflowInputError(f"'{args.crop}' is not like 288x384", field="--crop") from None
    if args.threads:
        torch.set_num_threads(int(args.threads))
    spec = load_spec(args.spec)
    cfg = AdaptConfig(minutes=args.minutes, out=Path(args.out) if args.out else None,
                      init=Path(args.init) if args.init else None, restart=args.restart, crop_height=ch,
                      crop_width=cw, lr=args.lr, label_sigma=args.label_sigma, max_steps=args.max_steps, seed=args.seed,
                      progress=not args.no_progress)
    outcome = adapt(spec, cfg)
    if outcome is None:
        return 1
    sel = "adapted" if args.out is None else str(outcome.weights)
    print(f"adapted weights: {outcome.weights} ({outcome.steps} steps, {outcome.wall_s / 60:.1f} min); set "
          f"`learned_weights: {sel}` and `patchmatch.scorer: learned` in the spec to use them")
    return 0
