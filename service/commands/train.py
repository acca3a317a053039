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
import json
import sys
import time
from pathlib import Path

import numpy as np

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
    parser.add_argument("--pretrain-val-every", type=int, default=100, help="pre-training steps between validations")
    parser.add_argument("--pretrain-val", action="append", default=None, metavar="KIND[:PATH]",
                        help="held-out pre-training validation source (same syntax; default: synthetic "
                        "--val-seeds)")
    parser.add_argument("--compare-ncc", default=None, metavar="WEIGHTS",
                        help="no training: run the inference engine with these weights ('learned') and with "
                        "'ncc' on the held-out synthetic validation samples (--val-seeds, --val-samples, "
                        "--height, --width) and print both; writes OUT/compare_ncc.json")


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
    from service.checkpoints import atomic_torch_save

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
    if args.steps < 0 or (args.steps < 1 and args.pretrain_steps < 1):
        raise PatchflowInputError("must be >= 1 (or 0 with --pretrain-steps)", field="--steps")
    if args.init and not Path(args.init).is_file():
        raise PatchflowInputError("weights file does not exist", path=str(args.init), field="--init")
    device = torch.device(args.device)
    init_weights = run_pretraining(args, out, device) or (Path(args.init) if args.init else None)
    if args.steps == 0:
        return 0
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
        if init_weights is not None:
            from pipeline.networks import model_from_file

            model = model_from_file(init_weights, device)
            print(f"REINFORCE stage starts from {init_weights}", file=sys.stderr)
        else:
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
    elif args.data.startswith("rgbd:"):
        from service.datasets import RgbdSequenceSet, RgbdTrainingData

        seq = RgbdSequenceSet(args.data[len("rgbd:"):], exclude=_exclusion(args.exclude), num_sources=options.num_sources)
        data = RgbdTrainingData(seq, options)
        val_seeds = _int_list(args.val_seeds, "--val-seeds")
        val_data = SyntheticTrainingData(options.model_copy(update={"seed": options.seed + 7777}), val_seeds)
        val_samples = [val_data.sample(i, ref=i % 3, scene_index=i % len(val_seeds)).to(device)
                       for i in range(args.val_samples)]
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
        atomic_torch_save(checkpoint_state(model, opt, step, options, extra), ckpt_path)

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


def _exclusion(text: str) -> set[int]:
    from service.datasets import frame_exclusion

    if text == "eval":
        return frame_exclusion()
    if text == "none":
        return set()
    return set(_int_list(text, "--exclude"))


def run_pretraining(args: argparse.Namespace, out: Path, device) -> Path | None:
    """The supervised stage (resumable); returns the path of its final weights (None if skipped)."""
    import torch
    from tqdm import tqdm

    from pipeline.networks import PatchflowModel, model_from_file, save_weights
    from pipeline.pretrain import PretrainOptions, pretrain_step, pretrain_validate, random_crop
    from service.checkpoints import load_pretrain_checkpoint, save_pretrain_checkpoint
    from service.datasets import PretrainMixture, SyntheticPretrainSource, build_pretrain_sources

    total = int(args.pretrain_steps)
    if total <= 0:
        return None
    try:
        ch, cw = (int(x) for x in args.crop.lower().split("x"))
    except ValueError:
        raise PatchflowInputError(f"'{args.crop}' is not like 288x384", field="--crop") from None
    ckpt = out / "pretrain_checkpoint.pt"
    final = out / "pretrain_weights.pt"
    extra = {"wall_s": 0.0, "history": [], "sources": {}}
    if ckpt.is_file() and not args.restart:
        po, model, opt, step, extra = load_pretrain_checkpoint(ckpt, device, extra_default=extra)
        print(f"resuming pre-training from {ckpt} at step {step}", file=sys.stderr)
        if step >= total and final.is_file():
            return final
    else:
        try:
            po = PretrainOptions(crop_height=ch, crop_width=cw, learning_rate=args.pretrain_lr,
                                 pixels_per_scale=args.pretrain_pixels, seed=args.seed)
        except ValueError as e:
            raise PatchflowInputError(f"invalid pre-training option: {e}", field="pretrain options") from None
        torch.manual_seed(po.seed)
        if args.init:
            model = model_from_file(args.init, device)
        else:
            model = PatchflowModel(backbone=args.backbone, support=args.support).to(device)
        opt = torch.optim.Adam(model.parameters(), lr=po.learning_rate)
        step = 0
    exclude = _exclusion(args.exclude)
    ns = int(args.pretrain_sources)
    sources = build_pretrain_sources(args.pretrain_data or ["synthetic"], exclude=exclude, num_sources=ns,
                                     synthetic_seeds=_int_list(args.train_seeds, "--train-seeds")[:8],
                                     synthetic_size=(po.crop_height, po.crop_width))
    for label, data, w in sources:
        print(f"pre-training source {label}: {len(data)} references/scenes, weight {w}", file=sys.stderr)
    mix = PretrainMixture(sources, (po.crop_height, po.crop_width), seed=po.seed)
    val_seeds = _int_list(args.val_seeds, "--val-seeds")
    val_sources = build_pretrain_sources(args.pretrain_val, exclude=exclude, synthetic_seeds=val_seeds,
                                         num_sources=ns, synthetic_size=(po.crop_height, po.crop_width)
                                         ) if args.pretrain_val else [
        ("synthetic-val", SyntheticPretrainSource(val_seeds, po.crop_height, po.crop_width, ns), 1.0)]
    val_samples = []
    for label, data, _ in val_sources:
        for i in range(max(1, args.val_samples // len(val_sources))):
            smp = data.sample(10_000 + i, 7777)
            val_samples.append(random_crop(smp, po.crop_height, po.crop_width, np.random.default_rng(i)).to(device))

    def validate(tag: str) -> None:
        m = pretrain_validate(model, val_samples, po)
        print(f"pre-training validation @ {step} ({tag}): ce {m['candidate_ce']:.3f} top1 {m['top1']:.3f} "
              f"view_acc {m['view_acc']:.3f} coplanarity {m['coplanarity']:.4f}", file=sys.stderr)
        extra["history"] = list(extra.get("history", [])) + [{"step": step, "wall_s": extra.get("wall_s", 0.0), **m}]
        (out / "pretrain_validation.json").write_text(json.dumps(extra["history"], indent=2))

    def save() -> None:
        save_pretrain_checkpoint(ckpt, model, opt, step, po, extra)

    t0 = time.time()
    wall0 = float(extra.get("wall_s", 0.0))
    if step == 0:
        validate("initial")
    log = open(out / "pretrain_log.jsonl", "a", encoding="utf-8")
    bar = tqdm(total=total, initial=min(step, total), desc="pretrain", unit="sample", dynamic_ncols=True)
    try:
        while step < total:
            if args.pretrain_minutes is not None and time.time() - t0 > 60.0 * args.pretrain_minutes:
                break
            smp, label = mix.sample(step)
            ts = time.time()
            parts = pretrain_step(model, opt, smp.to(device), po, step)
            step += 1
            extra["wall_s"] = wall0 + (time.time() - t0)
            src = extra.setdefault("sources", {})
            src[label] = int(src.get(label, 0)) + 1
            log.write(json.dumps({"step": step, "wall_s": round(extra["wall_s"], 2), "source": label,
                                  "step_s": round(time.time() - ts, 3), **parts}) + "\n")
            log.flush()
            bar.update(1)
            bar.set_postfix(ce=f"{parts['candidate_ce']:.2f}", top1=f"{parts['top1']:.2f}")
            if step % args.pretrain_val_every == 0 or step == total:
                validate("periodic")
            if step % args.checkpoint_every == 0:
                save()
    finally:
        bar.close()
        log.close()
        extra["wall_s"] = wall0 + (time.time() - t0)
        save()
    hist = extra.get("history") or []
    if not hist or hist[-1]["step"] != step:
        validate("final")
        save()
    meta = {"stage": "pretrain", "steps": step, "wall_s": round(extra["wall_s"], 1),
            "data": args.pretrain_data, "exclude": args.exclude, "samples_per_source": extra.get("sources"),
            "options": po.model_dump(mode="json"), "validation": (extra.get("history") or [None])[-1]}
    save_weights(model, final, meta=json.loads(json.dumps(meta)))
    print(f"pre-training: step {step}/{total}, wall {extra['wall_s'] / 60:.1f} min; weights {final}", file=sys.stderr)
    return final
