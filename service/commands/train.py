"""`patchflow train`: train the learned scorer (features, coplanarity, view and photometric MLPs).

Policy-gradient training over PatchMatch (paper Sec. 3) on patchflow's synthetic scenes
(default) or an MVSNet-layout data set with depth maps (BlendedMVS). Resumable: a checkpoint
(model, optimiser, next step, wall time) is written to OUT/checkpoint.pt every few steps and at
the end; rerunning the same command continues where it stopped, drawing exactly the samples
and exploration noise the uninterrupted run would have drawn (both are functions of the seed
and the step). Writes OUT/weights.pt (loadable by `pipeline.networks.model_from_file`),
OUT/log.jsonl (one line per step) and OUT/validation.json.

examples:
  patchflow train --out outputs/train --steps 400 --max-minutes 35
  patchflow train --out outputs/bmvs --data /data/BlendedMVS --height 288 --width 384
  patchflow train --out outputs/train --steps 800      # continue the run above to 800 steps
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from service.errors import PatchflowInputError


def _int_list(text: str, field: str) -> list[int]:
    """'0-63' or '1,2,5' or '0-3,10' -> list of ints."""
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = part.split("-", 1)
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise PatchflowInputError(f"'{text}' is not a list like 0-63 or 1,2,5", field=field) from None
    if not out:
        raise PatchflowInputError("needs at least one value", field=field)
    return out


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder: checkpoint.pt, weights.pt, log.jsonl")
    parser.add_argument("--data", default="synthetic",
                        help="'synthetic' (default) or an MVSNet-layout folder with depth maps (BlendedMVS)")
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
    parser.add_argument("--compare-ncc", default=None, metavar="WEIGHTS",
                        help="no training: run the inference engine with these weights ('learned') and with "
                        "'ncc' on the held-out synthetic validation samples (--val-seeds, --val-samples, "
                        "--height, --width) and print both; writes OUT/compare_ncc.json")


def _atomic_save(obj, path: Path) -> None:
    import torch

    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, str(tmp))
    os.replace(tmp, path)


def _fmt_val(m: dict) -> str:
    wr = m.get("within_rel", {})
    return (f"abs_rel {m['abs_rel']:.4f}  <1% {wr.get('0.01', 0):.3f}  <2% {wr.get('0.02', 0):.3f}  "
            f"<5% {wr.get('0.05', 0):.3f}  reward {m['reward']:.3f}  ({m['num_gt_pixels']} px)")


def _compare_ncc(args: argparse.Namespace, out: Path) -> int:
    """Held-out comparison of the learned scorer with ncc through the inference engine."""
    import torch

    from pipeline.networks import model_from_file
    from pipeline.options import PatchMatchOptions
    from pipeline.train import SyntheticTrainingData, TrainOptions, engine_depth_metrics

    path = Path(args.compare_ncc)
    if not path.is_file():
        raise PatchflowInputError("weights file does not exist", path=str(path), field="--compare-ncc")
    try:
        model = model_from_file(path, args.device)
    except (ValueError, RuntimeError) as e:
        raise PatchflowInputError(str(e), path=str(path), field="--compare-ncc") from None
    val_seeds = _int_list(args.val_seeds, "--val-seeds")
    opts = TrainOptions(height=args.height, width=args.width, seed=args.seed + 7777)
    data = SyntheticTrainingData(opts, val_seeds)
    samples = [data.sample(i, ref=i % 3, scene_index=i % len(val_seeds)) for i in range(args.val_samples)]
    rows = {}
    for name, pm, m in (("ncc", PatchMatchOptions(scorer="ncc"), None),
                        ("learned", PatchMatchOptions(scorer="learned"), model)):
        t0 = time.time()
        with torch.no_grad():
            r = engine_depth_metrics(samples, pm, m, args.device)
        r["seconds"] = round(time.time() - t0, 1)
        rows[name] = r
        wr = r["within_rel"]
        print(f"{name:8s} abs_rel {r['abs_rel']:.4f}  <1% {wr['0.01']:.3f}  <2% {wr['0.02']:.3f}  "
              f"<5% {wr['0.05']:.3f}  ({r['num_gt_pixels']} px, {r['seconds']} s)")
    rows["setup"] = {"weights": str(path), "val_seeds": args.val_seeds, "samples": args.val_samples,
                     "height": args.height, "width": args.width,
                     "patchmatch": "PatchMatchOptions defaults (scales 1/8,1/4,1/2; iterations 8,3,3), ref view only"}
    (out / "compare_ncc.json").write_text(json.dumps(rows, indent=2))
    return 0


def main(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from pipeline.networks import PatchflowModel, save_weights
    from pipeline.train import (
        SyntheticTrainingData, TrainOptions, checkpoint_state, make_optimizer, restore_state, train_step, validate,
    )

    if args.threads:
        torch.set_num_threads(int(args.threads))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.compare_ncc:
        return _compare_ncc(args, out)
    ckpt_path = out / "checkpoint.pt"
    try:
        iters = tuple(int(x) for x in args.iterations.split(","))
    except ValueError:
        raise PatchflowInputError(f"'{args.iterations}' is not like 8,2,1", field="--iterations") from None
    if len(iters) != 3:
        raise PatchflowInputError("needs three values (1/8, 1/4, 1/2)", field="--iterations")
    if args.steps < 1:
        raise PatchflowInputError("must be >= 1", field="--steps")
    device = torch.device(args.device)
    extra = {"wall_s": 0.0, "history": []}
    if ckpt_path.is_file() and not args.restart:
        state = torch.load(str(ckpt_path), map_location="cpu", weights_only=True)
        model, opt, step, options = restore_state(state, device)
        extra = dict(state.get("extra") or extra)
        print(f"resuming from {ckpt_path} at step {step} (options from the checkpoint)", file=sys.stderr)
    else:
        try:
            options = TrainOptions(
                height=args.height, width=args.width, iterations=iters, adaptive_k=args.adaptive_k,
                learning_rate=args.lr, seed=args.seed, checkpointing=args.grad_checkpointing,
            )
        except ValueError as e:
            raise PatchflowInputError(f"invalid training option: {e}", field="train options") from None
        torch.manual_seed(options.seed)
        model = PatchflowModel(backbone=args.backbone, support=args.support).to(device)
        opt = make_optimizer(model, options)
        step = 0
    extra.setdefault("data", args.data)
    if args.data == "synthetic":
        train_seeds = _int_list(args.train_seeds, "--train-seeds")
        val_seeds = _int_list(args.val_seeds, "--val-seeds")
        if set(train_seeds) & set(val_seeds):
            raise PatchflowInputError("validation seeds must not overlap the training seeds", field="--val-seeds")
        data = SyntheticTrainingData(options, train_seeds)
        val_data = SyntheticTrainingData(options.model_copy(update={"seed": options.seed + 7777}), val_seeds)
        val_samples = [val_data.sample(i, ref=i % 3, scene_index=i % len(val_seeds)).to(device)
                       for i in range(args.val_samples)]
        extra["train_seeds"] = args.train_seeds
        extra["val_seeds"] = args.val_seeds
    else:
        from service.datasets import MvsnetTrainingSet

        data = MvsnetTrainingSet(args.data, options)
        val_samples = []
        if args.val_data:
            vset = MvsnetTrainingSet(args.val_data, options.model_copy(update={"seed": options.seed + 7777}))
            val_samples = [vset.sample(i).to(device) for i in range(args.val_samples)]
    print(f"training options: {options.model_dump_json()}", file=sys.stderr)

    def run_validation(tag: str) -> dict | None:
        if not val_samples:
            return None
        m = validate(model, val_samples, options)
        print(f"validation @ step {step} ({tag}): {_fmt_val(m)}", file=sys.stderr)
        rec = {"step": step, **{k: v for k, v in m.items()}}
        extra["history"] = list(extra.get("history", [])) + [rec]
        (out / "validation.json").write_text(json.dumps(extra["history"], indent=2))
        return m

    def save() -> None:
        _atomic_save(checkpoint_state(model, opt, step, options, extra), ckpt_path)

    t_start = time.time()
    wall0 = float(extra.get("wall_s", 0.0))
    if step == 0:
        run_validation("initial")
    log = open(out / "log.jsonl", "a", encoding="utf-8")
    bar = tqdm(total=args.steps, initial=min(step, args.steps), desc="train", unit="step", dynamic_ncols=True)
    stopped_early = False
    try:
        while step < args.steps:
            if args.max_minutes is not None and (time.time() - t_start) > 60.0 * args.max_minutes:
                stopped_early = True
                break
            sample = data.sample(step).to(device)
            parts = train_step(model, opt, sample, options, step)
            step += 1
            extra["wall_s"] = wall0 + (time.time() - t_start)
            log.write(json.dumps({"step": step, "wall_s": round(extra["wall_s"], 2), **parts}) + "\n")
            log.flush()
            bar.update(1)
            bar.set_postfix(loss=f"{parts['loss']:.3f}", reward=f"{parts['reward']:.3f}",
                            abs_rel=f"{parts['abs_rel']:.3f}")
            if step % args.val_every == 0 or step == args.steps:
                run_validation("periodic" if step < args.steps else "final")
            if step % args.checkpoint_every == 0 or step == args.steps:
                save()
    finally:
        bar.close()
        log.close()
        extra["wall_s"] = wall0 + (time.time() - t_start)
        save()
    history = extra.get("history") or []
    if stopped_early and (not history or history[-1].get("step") != step):
        run_validation("final, time limit")
        save()
    meta = {
        "steps": step, "wall_s": round(extra["wall_s"], 1), "data": extra.get("data"),
        "train_seeds": extra.get("train_seeds"), "val_seeds": extra.get("val_seeds"),
        "options": options.model_dump(mode="json"),
        "validation": (extra.get("history") or [None])[-1],
    }
    save_weights(model, out / "weights.pt", meta=json.loads(json.dumps(meta)))
    if args.export:
        save_weights(model, Path(args.export), meta=json.loads(json.dumps(meta)))
    state = "stopped at the time limit" if stopped_early else "done"
    print(f"{state}: step {step}/{args.steps}, wall {extra['wall_s'] / 60:.1f} min; weights {out / 'weights.pt'}",
          file=sys.stderr)
    return 0
