"""`patchflow train`: train the learned scorer (features, coplanarity, view and photometric MLPs).

Policy-gradient training over PatchMatch (paper Sec. 3) on patchflow's synthetic scenes
(default) or an MVSNet-layout data set with depth maps (BlendedMVS). Resumable: a checkpoint
(model, optimiser, next step, wall time) is written to OUT/checkpoint.pt every few steps and at
the end; rerunning the same command continues where it stopped, drawing exactly the samples
and exploration noise the uninterrupted run would have drawn (both are functions of the seed
and the step). Writes OUT/weights.pt (loadable by `pipeline.networks.model_from_file`),
OUT/log.jsonl (one line per step) and OUT/validation.json.

Supervised pre-training (`--pretrain-steps N`, `pipeline/pretrain.py`) runs first when asked:
candidate classification, view-selection and coplanarity supervision on random reference crops
of real RGB-D sequences (`rgbd:PATH`, hololens layout), pseudo-labelled job stores
(`pseudo:STORE`) and synthetic scenes, checkpointed in OUT/pretrain_checkpoint.pt with
OUT/pretrain_log.jsonl, OUT/pretrain_validation.json and OUT/pretrain_weights.pt. The REINFORCE
stage (`--steps`) then starts from those weights (or from `--init`).

The work is `service.learning.training.train(TrainConfig(...))` (callable without the command line);
the supervised loop is shared with `patchflow adapt`.

examples:
  patchflow train --out outputs/train --steps 400 --max-minutes 35
  patchflow train --out outputs/real --pretrain-steps 3000 --pretrain-minutes 40 \
      --pretrain-data rgbd:../shared/data/hololens_000_dev@0.5 --pretrain-data synthetic@0.2 \
      --pretrain-data pseudo:out/temple.zarr@0.3 --steps 100 --max-minutes 10
  patchflow train --out outputs/bmvs --data /data/BlendedMVS --height 288 --width 384
  patchflow train --out outputs/train --steps 800      # continue the run above to 800 steps
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from patchflow.service.errors import PatchflowInputError
from patchflow.service.learning.training import TrainConfig


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder: checkpoint.pt, weights.pt, log.jsonl")
    parser.add_argument("--data", default="synthetic",
                        help="REINFORCE data: 'synthetic' (default), rgbd:PATH (posed RGB-D sequence, hololens "
                        "layout, --exclude applies; validation on synthetic --val-seeds) or an MVSNet-layout "
                        "folder with depth maps (BlendedMVS)")
    parser.add_argument("--train-seeds", default="0-63", help="synthetic scene seeds to train on (default 0-63)")
    parser.add_argument("--val-seeds", default="1000-1003",
                        help="held-out synthetic scene seeds for validation (default 1000-1003)")
    parser.add_argument("--val-data", default=None, help="MVSNet-layout folder for validation (with --data PATH)")
    parser.add_argument("--val-samples", type=int, default=4, help="validation samples (default 4)")
    parser.add_argument("--steps", type=int, default=400, help="train until this many steps in total (default 400)")
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="stop (resumably) after this much wall time in this invocation")
    parser.add_argument("--height", type=int, default=96, help="training input height (default 96)")
    parser.add_argument("--width", type=int, default=128, help="training input width (default 128)")
    parser.add_argument("--iterations", default="8,2,1", help="PatchMatch iterations at 1/8,1/4,1/2 (paper 8,2,1)")
    parser.add_argument("--adaptive-k", type=int, default=3, help="supporting pixels sampled of 8 (paper 3; 8 = all)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of data sampling and exploration")
    parser.add_argument("--backbone", choices=["unet", "vgg"], default="unet", help="feature extractor (ablation)")
    parser.add_argument("--support", choices=["coplanarity", "attention"], default="coplanarity",
                        help="support weights: learned coplanarity (paper) or dot-product attention (ablation)")
    parser.add_argument("--grad-checkpointing", action=argparse.BooleanOptionalAction, default=True,
                        help="recompute each iteration's scoring in backward (less memory, ~30%% slower)")
    parser.add_argument("--checkpoint-every", type=int, default=20, help="steps between checkpoints (default 20)")
    parser.add_argument("--val-every", type=int, default=100, help="steps between validation passes (default 100)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    parser.add_argument("--restart", action="store_true", help="ignore an existing checkpoint and start over")
    parser.add_argument("--export", default=None, help="also write the final weights to this path")
    parser.add_argument("--init", default=None, metavar="WEIGHTS",
                        help="start from these weights (a weights.pt) instead of a fresh model")
    parser.add_argument("--pretrain-steps", type=int, default=0,
                        help="supervised pre-training steps before REINFORCE (default 0: none)")
    parser.add_argument("--pretrain-minutes", type=float, default=None,
                        help="stop pre-training (resumably) after this much wall time in this invocation")
    parser.add_argument("--pretrain-data", action="append", default=None, metavar="KIND[:PATH][@WEIGHT]",
                        help="pre-training source, repeatable: synthetic, rgbd:PATH (images/, depth_gt/ in mm, "
                        "COLMAP poses), pseudo:STORE (a job store reconstructed with the quality preset); "
                        "@WEIGHT sets its share (default: synthetic only)")
    parser.add_argument("--exclude", default="eval",
                        help="frames never used by rgbd sources: 'eval' (benchmarks/depth_quality.py frames "
                        "19,34,...,174 and 4 neighbours each side, default), 'none', or a list like 10-20,57")
    parser.add_argument("--crop", default="288x384", help="pre-training reference crop HxW (default 288x384)")
    parser.add_argument("--pretrain-lr", type=float, default=1e-3, help="pre-training Adam learning rate")
    parser.add_argument("--pretrain-sources", type=int, default=4, help="source views per pre-training sample (default 4)")
    parser.add_argument("--pretrain-pixels", type=int, default=512, help="ground-truth pixels drawn per scale")
    parser.add_argument("--pretrain-source-gradients", action=argparse.BooleanOptionalAction, default=False,
                        help="backpropagate through the sources' features too (about 2x slower per step on "
                        "CPU; default off: the sources' features are a stop-gradient target)")
    parser.add_argument("--pretrain-val-every", type=int, default=100, help="pre-training steps between validations")
    parser.add_argument("--pretrain-val", action="append", default=None, metavar="KIND[:PATH]",
                        help="held-out pre-training validation source (same syntax; default: synthetic "
                        "--val-seeds)")
    parser.add_argument("--compare-ncc", default=None, metavar="WEIGHTS",
                        help="no training: run the inference engine with these weights ('learned') and with "
                        "'ncc' on the held-out synthetic validation samples (--val-seeds, --val-samples, "
                        "--height, --width) and print both; writes OUT/compare_ncc.json")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of a parsed `patchflow train` command line."""
    try:
        iters = tuple(int(x) for x in args.iterations.split(","))
    except ValueError:
        raise PatchflowInputError(f"'{args.iterations}' is not like 8,2,1", field="--iterations") from None
    if len(iters) != 3:
        raise PatchflowInputError("needs three values (1/8, 1/4, 1/2)", field="--iterations")
    names = set(TrainConfig.model_fields) - {"out", "iterations", "export", "init", "pretrain_data", "pretrain_val"}
    return TrainConfig(
        out=Path(args.out), iterations=iters,
        export=Path(args.export) if args.export else None, init=Path(args.init) if args.init else None,
        pretrain_data=tuple(args.pretrain_data) if args.pretrain_data is not None else None,
        pretrain_val=tuple(args.pretrain_val) if args.pretrain_val is not None else None,
        **{n: getattr(args, n) for n in names})


def main(args: argparse.Namespace) -> int:
    import torch

    from patchflow.service.learning.training import compare_ncc, train

    if args.threads:
        torch.set_num_threads(int(args.threads))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.compare_ncc:
        cfg = TrainConfig(out=Path(args.out), val_seeds=args.val_seeds, val_samples=args.val_samples,
                          height=args.height, width=args.width, seed=args.seed, device=args.device)
        rows = compare_ncc(cfg, Path(args.compare_ncc))
        for name in ("ncc", "learned"):
            r = rows[name]
            wr = r["within_rel"]
            print(f"{name:8s} abs_rel {r['abs_rel']:.4f}  <1% {wr['0.01']:.3f}  <2% {wr['0.02']:.3f}  "
                  f"<5% {wr['0.05']:.3f}  ({r['num_gt_pixels']} px, {r['seconds']} s)")
        return 0
    outcome = train(config_from_args(args))
    if outcome.weights is None:
        return 0
    state = "stopped at the time limit" if outcome.stopped_early else "done"
    print(f"{state}: step {outcome.steps}/{outcome.target}, wall {outcome.wall_s / 60:.1f} min; weights "
          f"{outcome.weights}", file=sys.stderr)
    return 0
