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

examples:
  patchflow adapt job.yaml --minutes 20
  patchflow adapt job.yaml --minutes 10           # continues the run above
  patchflow adapt job.yaml --minutes 5 --out weights/scene.pt
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from service.errors import PatchflowInputError

MIN_VIEWS = 4
"""Views a scene needs: a labelled pixel must agree with 3 other views."""

MIN_LABELLED_PIXELS = 2000
"""Pseudo-labelled pixels (over all views) below which adaptation is refused."""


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
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in total")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--seed", type=int, default=0, help="seed of crops and pixel draws")


def pseudo_spec(spec):
    """The spec of the pseudo-label run: the job's scene, sources and image size with the `quality`
    preset (ncc), 3 agreeing views in fusion, stored in <store>/adapt/pseudo.zarr, local."""
    from service.spec import JobSpec, apply_preset
    from service.steps import adapt_dir

    d = spec.model_dump(mode="json", include={"name", "scene", "num_source_views", "max_image_size_px",
                                               "depth_range"})  # every view: more labels
    d["name"] = (spec.name + "-pseudo")[:128]
    d["output"] = {"store": str(adapt_dir(spec.output.store) / "pseudo.zarr")}
    d["fusion"] = {"min_consistent_views": 3, "max_reprojection_px": 2.0, "max_relative_depth": 0.01,
                   "max_normal_deg": 10.0}
    return apply_preset(JobSpec(**d), "quality")


def main(args: argparse.Namespace) -> int:
    import numpy as np
    import torch
    from tqdm import tqdm

    from pipeline.networks import load_pretrained, model_from_file, save_weights
    from pipeline.pretrain import PretrainOptions, pretrain_step, pretrain_validate, random_crop
    from service.checkpoints import load_pretrain_checkpoint, save_pretrain_checkpoint
    from service.datasets import PseudoLabelSet, augment_photometric
    from service.runner import run_job
    from service.scene import read_scene
    from service.spec import load_spec
    from service.steps import adapt_dir

    if not args.minutes > 0:
        raise PatchflowInputError("must be > 0", field="--minutes")
    try:
        ch, cw = (int(x) for x in args.crop.lower().split("x"))
    except ValueError:
        raise PatchflowInputError(f"'{args.crop}' is not like 288x384", field="--crop") from None
    if args.threads:
        torch.set_num_threads(int(args.threads))
    spec = load_spec(args.spec)
    scene = read_scene(spec)  # validates the scene (clear errors for bad files)
    n_views = scene.meta.num_views
    if n_views < MIN_VIEWS:
        raise PatchflowInputError(
            f"the scene has {n_views} views; adaptation needs at least {MIN_VIEWS} (a pseudo-label "
            "must agree with 3 other views)", path=str(spec.scene.path), field="scene")
    work = adapt_dir(spec.output.store)
    work.mkdir(parents=True, exist_ok=True)
    out_path = Path(args.out) if args.out else work / "weights.pt"

    # 1. pseudo-labels
    t0 = time.time()
    print(f"adapt: pseudo-labels from a `quality` ncc run of {n_views} views into {work / 'pseudo.zarr'}",
          file=sys.stderr)
    result = run_job(pseudo_spec(spec), progress=not args.no_progress)
    if not result.done:
        print(f"error: the pseudo-label run ended in state {result.state}", file=sys.stderr)
        return 1
    bar = None if args.no_progress else tqdm(desc="pseudo-labels", unit="view", dynamic_ncols=True)

    def tick(i: int, n: int) -> None:
        if bar is not None:
            bar.total = n
            bar.n = i
            bar.refresh()

    labels = PseudoLabelSet(work / "pseudo.zarr", cache_dir=work / "pseudo", progress=tick,
                            num_sources=min(6, spec.num_source_views))
    if bar is not None:
        bar.close()
    total_px = int(sum(frac * int(np.prod(labels.meta.sizes[v])) for v, frac in labels.labelled.items()))
    if len(labels) == 0 or total_px < MIN_LABELLED_PIXELS:
        raise PatchflowInputError(
            f"too few multi-view-consistent pixels to adapt on ({total_px} pixels in {len(labels)} usable "
            f"views; needs {MIN_LABELLED_PIXELS}): the scene is too small, too weakly textured or its "
            "views overlap too little", path=str(spec.scene.path), field="scene")
    print(f"adapt: {total_px} labelled pixels in {len(labels)} views ({time.time() - t0:.0f} s)", file=sys.stderr)

    # 2. fine-tuning (resumable)
    ckpt = work / "checkpoint.pt"
    extra = {"wall_s": 0.0, "history": []}
    if ckpt.is_file() and not args.restart:
        po, model, opt, step, extra = load_pretrain_checkpoint(ckpt, extra_default=extra)
        print(f"adapt: resuming from {ckpt} at step {step}", file=sys.stderr)
    else:
        po = PretrainOptions(crop_height=ch, crop_width=cw, learning_rate=args.lr, seed=args.seed)
        if args.init:
            if not Path(args.init).is_file():
                raise PatchflowInputError("weights file does not exist", path=str(args.init), field="--init")
            model = model_from_file(args.init)
        else:
            model = load_pretrained()
        opt = torch.optim.Adam(model.parameters(), lr=po.learning_rate)
        step = 0
    val = []
    for i in range(min(3, len(labels))):
        smp = labels.sample(100_000 + i, 4242)
        val.append(random_crop(smp, po.crop_height, po.crop_width, np.random.default_rng(i)))

    def validate() -> dict:
        m = pretrain_validate(model, val, po)
        extra["history"] = list(extra.get("history", [])) + [{"step": step, "wall_s": extra["wall_s"], **m}]
        return m

    def save() -> None:
        save_pretrain_checkpoint(ckpt, model, opt, step, po, extra)

    if step == 0:
        m0 = validate()
        print(f"adapt: start  ce {m0['candidate_ce']:.3f} top1 {m0['top1']:.3f}", file=sys.stderr)
    t1 = time.time()
    wall0 = float(extra.get("wall_s", 0.0))
    log = open(work / "log.jsonl", "a", encoding="utf-8")
    pbar = tqdm(total=round(args.minutes * 60), desc="adapt", unit="s", dynamic_ncols=True, disable=args.no_progress,
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{postfix}]")
    try:
        while time.time() - t1 < 60.0 * args.minutes:
            if args.max_steps is not None and step >= args.max_steps:
                break
            rng = np.random.default_rng([po.seed, step, 61])
            smp = random_crop(labels.sample(step, po.seed), po.crop_height, po.crop_width, rng)
            parts = pretrain_step(model, opt, augment_photometric(smp, rng, 0.5), po, step)
            step += 1
            extra["wall_s"] = wall0 + (time.time() - t1)
            log.write(json.dumps({"step": step, "wall_s": round(extra["wall_s"], 2), **parts}) + "\n")
            log.flush()
            pbar.n = min(pbar.total, time.time() - t1)
            pbar.set_postfix_str(f"step {step}, ce {parts['candidate_ce']:.2f}")
            if step % 10 == 0:
                save()
    finally:
        pbar.close()
        log.close()
        extra["wall_s"] = wall0 + (time.time() - t1)
        save()
    m1 = validate()
    save()
    print(f"adapt: step {step}  ce {m1['candidate_ce']:.3f} top1 {m1['top1']:.3f} (fixed validation crops of this scene)",
          file=sys.stderr)
    meta = {"stage": "adapt", "scene": str(spec.scene.path), "steps": step, "wall_s": round(extra["wall_s"], 1),
            "labelled_pixels": total_px, "options": po.model_dump(mode="json"), "validation": m1}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    save_weights(model, tmp, meta=json.loads(json.dumps(meta)))
    os.replace(tmp, out_path)
    sel = "adapted" if args.out is None else str(out_path)
    print(f"adapted weights: {out_path} ({step} steps, {extra['wall_s'] / 60:.1f} min); set "
          f"`learned_weights: {sel}` and `patchmatch.scorer: learned` in the spec to use them")
    return 0
