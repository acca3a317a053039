"""Per-scene adaptation of the learned scorer (`patchflow adapt`): pseudo-labels from a
`quality` ncc run of the job's own scene, then the supervised loop of `service/learning/training.py`
on them, resumable, ending in `<store>/adapt/weights.pt` (or another path).

Owns the pseudo-label job, the refusal of scenes too small to label and the adapted weights'
metadata; the loss and step are `pipeline/pretrain.py`'s. Callable without argparse:
`adapt(spec, AdaptConfig(minutes=...))`.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import Field

from patchflow.pipeline.options import FrozenModel

from patchflow.service.errors import PatchflowInputError

__all__ = ["AdaptConfig", "AdaptOutcome", "MIN_LABELLED_PIXELS", "MIN_VIEWS", "adapt", "pseudo_spec"]

MIN_VIEWS = 4
"""Views a scene needs: a labelled pixel must agree with 3 other views."""

MIN_LABELLED_PIXELS = 2000
"""Pseudo-labelled pixels (over all views) below which adaptation is refused."""


class AdaptConfig(FrozenModel):
    """One `patchflow adapt` invocation (the command's options, same defaults)."""

    minutes: float = Field(..., gt=0, description="Fine-tuning wall time in this invocation, minutes.")
    out: Path | None = Field(None, description="Adapted weights file (default <store>/adapt/weights.pt).")
    init: Path | None = Field(None, description="Weights to start from (default: the shipped ones).")
    restart: bool = Field(False, description="Ignore an earlier adaptation checkpoint.")
    crop_height: int = Field(288, description="Reference crop height, px.")
    crop_width: int = Field(384, description="Reference crop width, px.")
    lr: float = Field(3e-4, description="Adam learning rate.")
    label_sigma: float | None = Field(
        None, gt=0, le=0.2,
        description="Relative depth sigma of the candidate likelihood at the finest scale (the 1/4 and "
        "1/8 scales get 2x and 4x); default: the pre-training sigmas (0.01 at 1/2 scale).")
    max_steps: int | None = Field(None, description="Stop after this many steps in total.")
    seed: int = Field(0, description="Seed of crops and pixel draws.")
    progress: bool = Field(True, description="Progress bars on stderr.")


@dataclass(frozen=True)
class AdaptOutcome:
    """The adapted weights file, the steps done in total, the total wall time (s) and the
    final validation metrics on fixed crops of the scene."""

    weights: Path
    steps: int
    wall_s: float
    validation: dict


def pseudo_spec(spec):
    """The spec of the pseudo-label run: the job's scene, sources and image size with the `quality`
    preset (ncc), 3 agreeing views in fusion, stored in <store>/adapt/pseudo.zarr, local."""
    from patchflow.service.job.spec import JobSpec, apply_preset
    from patchflow.service.job.steps import adapt_dir

    d = spec.model_dump(mode="json", include={"name", "scene", "num_source_views", "max_image_size_px",
                                               "depth_range"})  # every view: more labels
    d["name"] = (spec.name + "-pseudo")[:128]
    d["output"] = {"store": str(adapt_dir(spec.output.store) / "pseudo.zarr")}
    d["fusion"] = {"min_consistent_views": 3, "max_reprojection_px": 2.0, "max_relative_depth": 0.01,
                   "max_normal_deg": 10.0}
    return apply_preset(JobSpec(**d), "quality")


def adapt(spec, cfg: AdaptConfig) -> AdaptOutcome | None:
    """Pseudo-label the job's scene, fine-tune on it for cfg.minutes and write the weights
    atomically; None when the pseudo-label run did not finish. PatchflowInputError for a
    scene with under MIN_VIEWS views or under MIN_LABELLED_PIXELS labelled pixels."""
    from patchflow.service.scenes import read_scene
    from patchflow.service.job.steps import adapt_dir

    scene = read_scene(spec)  # validates the scene (clear errors for bad files)
    n_views = scene.meta.num_views
    if n_views < MIN_VIEWS:
        raise PatchflowInputError(
            f"the scene has {n_views} views; adaptation needs at least {MIN_VIEWS} (a pseudo-label "
            "must agree with 3 other views)", path=str(spec.scene.path), field="scene")
    work = adapt_dir(spec.output.store)
    work.mkdir(parents=True, exist_ok=True)
    out_path = cfg.out if cfg.out is not None else work / "weights.pt"
    labels, total_px = _pseudo_labels(spec, work, n_views, cfg.progress)
    if labels is None:
        return None
    run = _start(work / "checkpoint.pt", cfg)
    m1 = _fine_tune(run, labels, work, cfg)
    meta = {"stage": "adapt", "scene": str(spec.scene.path), "steps": run.step,
            "wall_s": round(run.extra["wall_s"], 1), "labelled_pixels": total_px,
            "options": run.options.model_dump(mode="json"), "validation": m1}
    _write_weights(run.model, out_path, meta)
    return AdaptOutcome(out_path, run.step, run.extra["wall_s"], m1)


def _pseudo_labels(spec, work: Path, n_views: int, progress: bool):
    """(PseudoLabelSet, labelled pixels) from the `quality` run into work/pseudo.zarr, or
    (None, 0) when that run did not finish."""
    import numpy as np
    from tqdm import tqdm

    from patchflow.service.learning.datasets import PseudoLabelSet
    from patchflow.service.job.runner import run_job

    t0 = time.time()
    print(f"adapt: pseudo-labels from a `quality` ncc run of {n_views} views into {work / 'pseudo.zarr'}",
          file=sys.stderr)
    result = run_job(pseudo_spec(spec), progress=progress)
    if not result.done:
        print(f"error: the pseudo-label run ended in state {result.state}", file=sys.stderr)
        return None, 0
    bar = None if not progress else tqdm(desc="pseudo-labels", unit="view", dynamic_ncols=True)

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
    return labels, total_px


def _start(ckpt: Path, cfg: AdaptConfig):
    """The resumed adaptation run, else a fresh one from cfg.init or the shipped weights."""
    from patchflow.pipeline.networks import load_pretrained, model_from_file
    from patchflow.pipeline.pretrain import PretrainOptions
    from patchflow.service.learning.training import start_supervised

    def fresh():
        extra = {}
        if cfg.label_sigma is not None:
            extra["sigma_depth_rel"] = (4 * cfg.label_sigma, 2 * cfg.label_sigma, cfg.label_sigma)
        po = PretrainOptions(crop_height=cfg.crop_height, crop_width=cfg.crop_width, learning_rate=cfg.lr,
                             seed=cfg.seed, **extra)
        if cfg.init:
            if not Path(cfg.init).is_file():
                raise PatchflowInputError("weights file does not exist", path=str(cfg.init), field="--init")
            return po, model_from_file(cfg.init)
        return po, load_pretrained()

    run = start_supervised(ckpt, fresh, restart=cfg.restart, extra={"wall_s": 0.0, "history": []})
    if run.resumed:
        print(f"adapt: resuming from {ckpt} at step {run.step}", file=sys.stderr)
    return run


def _fine_tune(run, labels, work: Path, cfg: AdaptConfig) -> dict:
    """The supervised loop on random labelled crops (photometric augmentation) for
    cfg.minutes; returns the validation metrics on fixed crops after it."""
    import numpy as np
    from tqdm import tqdm

    from patchflow.pipeline.pretrain import pretrain_validate, random_crop
    from patchflow.service.learning.datasets import augment_photometric
    from patchflow.service.learning.training import supervised_loop

    po = run.options
    val = []
    for i in range(min(3, len(labels))):
        smp = labels.sample(100_000 + i, 4242)
        val.append(random_crop(smp, po.crop_height, po.crop_width, np.random.default_rng(i)))

    def validate() -> dict:
        m = pretrain_validate(run.model, val, po)
        run.extra["history"] = list(run.extra.get("history", [])) + [
            {"step": run.step, "wall_s": run.extra["wall_s"], **m}]
        return m

    if run.step == 0:
        m0 = validate()
        print(f"adapt: start  ce {m0['candidate_ce']:.3f} top1 {m0['top1']:.3f}", file=sys.stderr)
    t1 = time.time()
    pbar = tqdm(total=round(cfg.minutes * 60), desc="adapt", unit="s", dynamic_ncols=True, disable=not cfg.progress,
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{postfix}]")

    def draw(step: int):
        rng = np.random.default_rng([po.seed, step, 61])
        smp = random_crop(labels.sample(step, po.seed), po.crop_height, po.crop_width, rng)
        return augment_photometric(smp, rng, 0.5), {}

    def on_step(parts: dict, fields: dict) -> None:
        pbar.n = min(pbar.total, time.time() - t1)
        pbar.set_postfix_str(f"step {run.step}, ce {parts['candidate_ce']:.2f}")

    def stop(step: int, seconds: float) -> bool:
        return not seconds < 60.0 * cfg.minutes or (cfg.max_steps is not None and step >= cfg.max_steps)

    try:
        supervised_loop(run, draw, log_path=work / "log.jsonl", stop=stop, checkpoint_every=10,
                        on_step=on_step, t0=t1)
    finally:
        pbar.close()
    m1 = validate()
    run.save()
    print(f"adapt: step {run.step}  ce {m1['candidate_ce']:.3f} top1 {m1['top1']:.3f} (fixed validation crops "
          "of this scene)", file=sys.stderr)
    return m1


def _write_weights(model, out_path: Path, meta: dict) -> None:
    from patchflow.pipeline.networks import save_weights

    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    save_weights(model, tmp, meta=json.loads(json.dumps(meta)))
    os.replace(tmp, out_path)
