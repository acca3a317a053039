"""Training runs of the learned scorer on disk: REINFORCE (`patchflow train`), supervised
pre-training (`patchflow train --pretrain-steps`) and the resumable supervised loop that
pre-training and per-scene adaptation (`service/learning/adaptation.py`, `patchflow adapt`) share.

Owns the choice of data, checkpoints, logs (log.jsonl), validation files, time limits and
the final weights; the losses and single steps are `pipeline/train.py` and
`pipeline/pretrain.py`'s. Callable without argparse: `train(TrainConfig(out=...))`.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
from pydantic import Field

from patchflow.pipeline.options import FrozenModel

from patchflow.service.errors import PatchflowInputError

__all__ = ["TrainConfig", "TrainOutcome", "SupervisedRun", "compare_ncc", "int_list", "pretrain",
           "start_supervised", "supervised_loop", "train"]


class TrainConfig(FrozenModel):
    """Everything one `patchflow train` invocation needs (the command's options, same names
    and defaults). Seed lists are text like '0-63' or '1,2,5' (recorded as given in the
    checkpoint and the weights' metadata); errors name the command's option."""

    out: Path = Field(..., description="Folder of checkpoint.pt, weights.pt, log.jsonl, validation.json.")
    data: str = Field("synthetic", description="'synthetic', rgbd:PATH or an MVSNet-layout folder.")
    train_seeds: str = Field("0-63", description="Synthetic scene seeds to train on.")
    val_seeds: str = Field("1000-1003", description="Held-out synthetic scene seeds for validation.")
    val_data: str | None = Field(None, description="MVSNet-layout folder for validation (with data PATH).")
    val_samples: int = Field(4, description="Validation samples.")
    steps: int = Field(400, description="Train until this many REINFORCE steps in total (0: pre-training only).")
    max_minutes: float | None = Field(None, description="Stop (resumably) after this wall time, minutes.")
    height: int = Field(96, description="Training input height, px.")
    width: int = Field(128, description="Training input width, px.")
    iterations: tuple[int, int, int] = Field((8, 2, 1), description="PatchMatch iterations at 1/8, 1/4, 1/2.")
    adaptive_k: int = Field(3, description="Supporting pixels sampled of 8.")
    lr: float = Field(1e-3, description="Adam learning rate of REINFORCE.")
    seed: int = Field(0, description="Seed of data sampling and exploration.")
    backbone: Literal["unet", "vgg"] = "unet"
    support: Literal["coplanarity", "attention"] = "coplanarity"
    grad_checkpointing: bool = Field(True, description="Recompute each iteration's scoring in backward.")
    checkpoint_every: int = Field(20, description="Steps between checkpoints.")
    val_every: int = Field(100, description="REINFORCE steps between validation passes.")
    device: str = Field("cpu", description="Torch device.")
    restart: bool = Field(False, description="Ignore existing checkpoints and start over.")
    export: Path | None = Field(None, description="Also write the final weights here.")
    init: Path | None = Field(None, description="Start from these weights instead of a fresh model.")
    pretrain_steps: int = Field(0, description="Supervised pre-training steps before REINFORCE.")
    pretrain_minutes: float | None = Field(None, description="Pre-training wall-time limit, minutes.")
    pretrain_data: tuple[str, ...] | None = Field(None, description="Pre-training sources KIND[:PATH][@WEIGHT].")
    exclude: str = Field("eval", description="Frames never used by rgbd sources: 'eval', 'none' or a list.")
    crop: str = Field("288x384", description="Pre-training reference crop HxW.")
    pretrain_lr: float = Field(1e-3, description="Pre-training Adam learning rate.")
    pretrain_sources: int = Field(4, description="Source views per pre-training sample.")
    pretrain_pixels: int = Field(512, description="Ground-truth pixels drawn per scale.")
    pretrain_source_gradients: bool = Field(False, description="Backpropagate through the sources' features too.")
    pretrain_val_every: int = Field(100, description="Pre-training steps between validations.")
    pretrain_val: tuple[str, ...] | None = Field(None, description="Held-out pre-training validation sources.")


@dataclass(frozen=True)
class TrainOutcome:
    """Where a `train` call stopped: REINFORCE steps done (of `target`), whether the time limit
    cut it short, total wall time over all invocations (s), the weights written (None when
    only pre-training ran) and the pre-training weights (None when there was none)."""

    steps: int
    target: int
    stopped_early: bool
    wall_s: float
    weights: Path | None
    pretrain_weights: Path | None


def int_list(text: str, field: str) -> list[int]:
    """'0-63' or '1,2,5' or '0-3,10' -> list of ints (PatchflowInputError naming `field`)."""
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


def exclusion(text: str) -> set[int]:
    """Frames rgbd sources never use: 'eval' (the depth-quality benchmark's frames and their
    neighbours), 'none', or a list like 10-20,57."""
    from patchflow.service.learning.datasets import frame_exclusion

    if text == "eval":
        return frame_exclusion()
    if text == "none":
        return set()
    return set(int_list(text, "--exclude"))


# ----------------------------------------------------------------------------- REINFORCE
def train(cfg: TrainConfig) -> TrainOutcome:
    """Pre-training (when cfg.pretrain_steps > 0), then REINFORCE up to cfg.steps; resumable
    from cfg.out/checkpoint.pt. Writes log.jsonl, validation.json and weights.pt."""
    import torch

    from patchflow.pipeline.networks import save_weights

    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.steps < 0 or (cfg.steps < 1 and cfg.pretrain_steps < 1):
        raise PatchflowInputError("must be >= 1 (or 0 with --pretrain-steps)", field="--steps")
    if cfg.init and not cfg.init.is_file():
        raise PatchflowInputError("weights file does not exist", path=str(cfg.init), field="--init")
    device = torch.device(cfg.device)
    pre = pretrain(cfg, device)
    if cfg.steps == 0:
        return TrainOutcome(0, 0, False, 0.0, None, pre)
    run = _ReinforceRun.start(cfg, device, pre or cfg.init)
    data, val_samples = _reinforce_data(cfg, run.options, device, run.extra)
    print(f"training options: {run.options.model_dump_json()}", file=sys.stderr)
    stopped_early = _reinforce_loop(cfg, run, data, val_samples)
    meta = {
        "steps": run.step, "wall_s": round(run.extra["wall_s"], 1), "data": run.extra.get("data"),
        "train_seeds": run.extra.get("train_seeds"), "val_seeds": run.extra.get("val_seeds"),
        "options": run.options.model_dump(mode="json"),
        "validation": (run.extra.get("history") or [None])[-1],
    }
    save_weights(run.model, cfg.out / "weights.pt", meta=json.loads(json.dumps(meta)))
    if cfg.export:
        save_weights(run.model, Path(cfg.export), meta=json.loads(json.dumps(meta)))
    return TrainOutcome(run.step, cfg.steps, stopped_early, run.extra["wall_s"], cfg.out / "weights.pt", pre)


@dataclass
class _ReinforceRun:
    """Model, optimiser, TrainOptions, next step and `extra` (wall_s, history, data and seeds)
    of a REINFORCE run, saved together in checkpoint.pt."""

    model: Any
    opt: Any
    options: Any
    step: int
    extra: dict
    ckpt: Path
    device: Any

    @classmethod
    def start(cls, cfg: TrainConfig, device, init_weights: Path | None) -> _ReinforceRun:
        """Resume from the checkpoint (its options win) unless cfg.restart, else a fresh run."""
        import torch

        from patchflow.pipeline.networks import PatchflowModel, model_from_file
        from patchflow.pipeline.train import TrainOptions, make_optimizer, restore_state

        ckpt = cfg.out / "checkpoint.pt"
        extra = {"wall_s": 0.0, "history": []}
        if ckpt.is_file() and not cfg.restart:
            state = torch.load(str(ckpt), map_location="cpu", weights_only=True)
            model, opt, step, options = restore_state(state, device)
            print(f"resuming from {ckpt} at step {step} (options from the checkpoint)", file=sys.stderr)
            return cls(model, opt, options, step, dict(state.get("extra") or extra), ckpt, device)
        try:
            options = TrainOptions(
                height=cfg.height, width=cfg.width, iterations=cfg.iterations, adaptive_k=cfg.adaptive_k,
                learning_rate=cfg.lr, seed=cfg.seed, checkpointing=cfg.grad_checkpointing,
            )
        except ValueError as e:
            raise PatchflowInputError(f"invalid training option: {e}", field="train options") from None
        torch.manual_seed(options.seed)
        if init_weights is not None:
            model = model_from_file(init_weights, device)
            print(f"REINFORCE stage starts from {init_weights}", file=sys.stderr)
        else:
            model = PatchflowModel(backbone=cfg.backbone, support=cfg.support).to(device)
        return cls(model, make_optimizer(model, options), options, 0, extra, ckpt, device)

    def save(self) -> None:
        from patchflow.pipeline.train import checkpoint_state
        from patchflow.service.learning.checkpoints import atomic_torch_save

        atomic_torch_save(checkpoint_state(self.model, self.opt, self.step, self.options, self.extra), self.ckpt)


def _synthetic_val(cfg: TrainConfig, options, device) -> list:
    from patchflow.pipeline.train import SyntheticTrainingData

    val_seeds = int_list(cfg.val_seeds, "--val-seeds")
    val_data = SyntheticTrainingData(options.model_copy(update={"seed": options.seed + 7777}), val_seeds)
    return [val_data.sample(i, ref=i % 3, scene_index=i % len(val_seeds)).to(device)
            for i in range(cfg.val_samples)]


def _reinforce_data(cfg: TrainConfig, options, device, extra: dict) -> tuple[Any, list]:
    """(training data with .sample(step), validation samples on `device`) for cfg.data;
    records the data and seeds in `extra`."""
    from patchflow.pipeline.train import SyntheticTrainingData

    extra.setdefault("data", cfg.data)
    if cfg.data == "synthetic":
        train_seeds = int_list(cfg.train_seeds, "--train-seeds")
        val_seeds = int_list(cfg.val_seeds, "--val-seeds")
        if set(train_seeds) & set(val_seeds):
            raise PatchflowInputError("validation seeds must not overlap the training seeds", field="--val-seeds")
        data = SyntheticTrainingData(options, train_seeds)
        val_samples = _synthetic_val(cfg, options, device)
        extra["train_seeds"] = cfg.train_seeds
        extra["val_seeds"] = cfg.val_seeds
        return data, val_samples
    if cfg.data.startswith("rgbd:"):
        from patchflow.service.learning.datasets import RgbdSequenceSet, RgbdTrainingData

        seq = RgbdSequenceSet(cfg.data[len("rgbd:"):], exclude=exclusion(cfg.exclude), num_sources=options.num_sources)
        data = RgbdTrainingData(seq, options)
        val_samples = _synthetic_val(cfg, options, device)
        extra["val_seeds"] = cfg.val_seeds
        return data, val_samples
    from patchflow.service.learning.datasets import MvsnetTrainingSet

    data = MvsnetTrainingSet(cfg.data, options)
    val_samples = []
    if cfg.val_data:
        vset = MvsnetTrainingSet(cfg.val_data, options.model_copy(update={"seed": options.seed + 7777}))
        val_samples = [vset.sample(i).to(device) for i in range(cfg.val_samples)]
    return data, val_samples


def _fmt_val(m: dict) -> str:
    wr = m.get("within_rel", {})
    return (f"abs_rel {m['abs_rel']:.4f}  <1% {wr.get('0.01', 0):.3f}  <2% {wr.get('0.02', 0):.3f}  "
            f"<5% {wr.get('0.05', 0):.3f}  reward {m['reward']:.3f}  ({m['num_gt_pixels']} px)")


def _reinforce_validation(cfg: TrainConfig, run: _ReinforceRun, val_samples: list, tag: str) -> None:
    from patchflow.pipeline.train import validate

    if not val_samples:
        return
    m = validate(run.model, val_samples, run.options)
    print(f"validation @ step {run.step} ({tag}): {_fmt_val(m)}", file=sys.stderr)
    rec = {"step": run.step, **{k: v for k, v in m.items()}}
    run.extra["history"] = list(run.extra.get("history", [])) + [rec]
    (cfg.out / "validation.json").write_text(json.dumps(run.extra["history"], indent=2))


def _reinforce_loop(cfg: TrainConfig, run: _ReinforceRun, data, val_samples: list) -> bool:
    """REINFORCE steps until cfg.steps (or the time limit: returns True); validates and
    checkpoints periodically and at the end."""
    from tqdm import tqdm

    from patchflow.pipeline.train import train_step

    t_start = time.time()
    wall0 = float(run.extra.get("wall_s", 0.0))
    if run.step == 0:
        _reinforce_validation(cfg, run, val_samples, "initial")
    log = open(cfg.out / "log.jsonl", "a", encoding="utf-8")
    bar = tqdm(total=cfg.steps, initial=min(run.step, cfg.steps), desc="train", unit="step", dynamic_ncols=True)
    stopped_early = False
    try:
        while run.step < cfg.steps:
            if cfg.max_minutes is not None and (time.time() - t_start) > 60.0 * cfg.max_minutes:
                stopped_early = True
                break
            sample = data.sample(run.step).to(run.device)
            parts = train_step(run.model, run.opt, sample, run.options, run.step)
            run.step += 1
            run.extra["wall_s"] = wall0 + (time.time() - t_start)
            log.write(json.dumps({"step": run.step, "wall_s": round(run.extra["wall_s"], 2), **parts}) + "\n")
            log.flush()
            bar.update(1)
            bar.set_postfix(loss=f"{parts['loss']:.3f}", reward=f"{parts['reward']:.3f}",
                            abs_rel=f"{parts['abs_rel']:.3f}")
            if run.step % cfg.val_every == 0 or run.step == cfg.steps:
                _reinforce_validation(cfg, run, val_samples, "periodic" if run.step < cfg.steps else "final")
            if run.step % cfg.checkpoint_every == 0 or run.step == cfg.steps:
                run.save()
    finally:
        bar.close()
        log.close()
        run.extra["wall_s"] = wall0 + (time.time() - t_start)
        run.save()
    history = run.extra.get("history") or []
    if stopped_early and (not history or history[-1].get("step") != run.step):
        _reinforce_validation(cfg, run, val_samples, "final, time limit")
        run.save()
    return stopped_early


# ----------------------------------------------------------------------------- supervised
@dataclass
class SupervisedRun:
    """A resumable supervised run (pre-training or adaptation): PretrainOptions, model,
    Adam, next step and `extra` (wall_s, history, ...), saved together in `ckpt`."""

    options: Any
    model: Any
    opt: Any
    step: int
    extra: dict
    ckpt: Path
    resumed: bool = False

    def save(self) -> None:
        from patchflow.service.learning.checkpoints import save_pretrain_checkpoint

        save_pretrain_checkpoint(self.ckpt, self.model, self.opt, self.step, self.options, self.extra)


def start_supervised(ckpt: Path, fresh: Callable[[], tuple[Any, Any]], *, restart: bool, extra: dict,
                     device: Any = "cpu") -> SupervisedRun:
    """Resume the run saved in `ckpt` (unless restart), else start at step 0 from `fresh()`
    -> (PretrainOptions, model) with a new Adam at the options' learning rate."""
    import torch

    from patchflow.service.learning.checkpoints import load_pretrain_checkpoint

    if ckpt.is_file() and not restart:
        po, model, opt, step, extra = load_pretrain_checkpoint(ckpt, device, extra_default=extra)
        return SupervisedRun(po, model, opt, step, extra, ckpt, resumed=True)
    po, model = fresh()
    opt = torch.optim.Adam(model.parameters(), lr=po.learning_rate)
    return SupervisedRun(po, model, opt, 0, extra, ckpt)


def supervised_loop(run: SupervisedRun, draw: Callable[[int], tuple[Any, dict]], *, log_path: Path,
                    stop: Callable[[int, float], bool], checkpoint_every: int,
                    on_step: Callable[[dict, dict], None] | None = None, timed: bool = False,
                    t0: float | None = None) -> None:
    """`pretrain_step`s until stop(step, seconds in this call) says so.

    draw(step) -> (sample on the model's device, fields for the log line); on_step(parts,
    fields) after each step (progress, validation). Each step appends {step, wall_s, *fields,
    step_s (when timed), *losses} to `log_path`; the run is checkpointed every
    `checkpoint_every` steps and when the loop ends, however it ends. t0: the time.time()
    this invocation's clock (wall_s, stop) starts from; default now.
    """
    from patchflow.pipeline.pretrain import pretrain_step

    t0 = time.time() if t0 is None else t0
    wall0 = float(run.extra.get("wall_s", 0.0))
    log = open(log_path, "a", encoding="utf-8")
    try:
        while not stop(run.step, time.time() - t0):
            smp, fields = draw(run.step)
            ts = time.time()
            parts = pretrain_step(run.model, run.opt, smp, run.options, run.step)
            run.step += 1
            run.extra["wall_s"] = wall0 + (time.time() - t0)
            timing = {"step_s": round(time.time() - ts, 3)} if timed else {}
            log.write(json.dumps({"step": run.step, "wall_s": round(run.extra["wall_s"], 2), **fields, **timing,
                                  **parts}) + "\n")
            log.flush()
            if on_step is not None:
                on_step(parts, fields)
            if run.step % checkpoint_every == 0:
                run.save()
    finally:
        log.close()
        run.extra["wall_s"] = wall0 + (time.time() - t0)
        run.save()


# ----------------------------------------------------------------------------- pre-training
def pretrain(cfg: TrainConfig, device) -> Path | None:
    """The supervised stage (resumable from cfg.out/pretrain_checkpoint.pt); returns the path
    of its final weights (None when cfg.pretrain_steps is 0)."""
    from patchflow.pipeline.networks import save_weights
    from patchflow.pipeline.pretrain import PretrainOptions

    total = int(cfg.pretrain_steps)
    if total <= 0:
        return None
    try:
        ch, cw = (int(x) for x in cfg.crop.lower().split("x"))
    except ValueError:
        raise PatchflowInputError(f"'{cfg.crop}' is not like 288x384", field="--crop") from None

    def fresh():
        import torch

        from patchflow.pipeline.networks import PatchflowModel, model_from_file

        try:
            po = PretrainOptions(crop_height=ch, crop_width=cw, learning_rate=cfg.pretrain_lr,
                                 pixels_per_scale=cfg.pretrain_pixels, seed=cfg.seed,
                                 source_gradients=cfg.pretrain_source_gradients)
        except ValueError as e:
            raise PatchflowInputError(f"invalid pre-training option: {e}", field="pretrain options") from None
        torch.manual_seed(po.seed)
        if cfg.init:
            return po, model_from_file(cfg.init, device)
        return po, PatchflowModel(backbone=cfg.backbone, support=cfg.support).to(device)

    ckpt = cfg.out / "pretrain_checkpoint.pt"
    final = cfg.out / "pretrain_weights.pt"
    run = start_supervised(ckpt, fresh, restart=cfg.restart, extra={"wall_s": 0.0, "history": [], "sources": {}},
                           device=device)
    if run.resumed:
        print(f"resuming pre-training from {ckpt} at step {run.step}", file=sys.stderr)
        if run.step >= total and final.is_file():
            return final
    mix, val_samples = _pretrain_data(cfg, run.options, device)
    _pretrain_loop(cfg, run, mix, val_samples, total, device)
    meta = {"stage": "pretrain", "steps": run.step, "wall_s": round(run.extra["wall_s"], 1),
            "data": list(cfg.pretrain_data) if cfg.pretrain_data is not None else None, "exclude": cfg.exclude,
            "samples_per_source": run.extra.get("sources"), "options": run.options.model_dump(mode="json"),
            "validation": (run.extra.get("history") or [None])[-1]}
    save_weights(run.model, final, meta=json.loads(json.dumps(meta)))
    print(f"pre-training: step {run.step}/{total}, wall {run.extra['wall_s'] / 60:.1f} min; weights {final}",
          file=sys.stderr)
    return final


def _pretrain_data(cfg: TrainConfig, po, device) -> tuple[Any, list]:
    """(the weighted mixture of pre-training sources, fixed validation crops on `device`)."""
    from patchflow.pipeline.pretrain import random_crop
    from patchflow.service.learning.datasets import PretrainMixture, SyntheticPretrainSource, build_pretrain_sources

    exclude = exclusion(cfg.exclude)
    ns = int(cfg.pretrain_sources)
    size = (po.crop_height, po.crop_width)
    sources = build_pretrain_sources(list(cfg.pretrain_data or ["synthetic"]), exclude=exclude, num_sources=ns,
                                     synthetic_seeds=int_list(cfg.train_seeds, "--train-seeds")[:8],
                                     synthetic_size=size)
    for label, data, w in sources:
        print(f"pre-training source {label}: {len(data)} references/scenes, weight {w}", file=sys.stderr)
    mix = PretrainMixture(sources, size, seed=po.seed)
    val_seeds = int_list(cfg.val_seeds, "--val-seeds")
    val_sources = build_pretrain_sources(list(cfg.pretrain_val), exclude=exclude, synthetic_seeds=val_seeds,
                                         num_sources=ns, synthetic_size=size
                                         ) if cfg.pretrain_val else [
        ("synthetic-val", SyntheticPretrainSource(val_seeds, po.crop_height, po.crop_width, ns), 1.0)]
    val_samples = []
    for label, data, _ in val_sources:
        for i in range(max(1, cfg.val_samples // len(val_sources))):
            smp = data.sample(10_000 + i, 7777)
            val_samples.append(random_crop(smp, po.crop_height, po.crop_width, np.random.default_rng(i)).to(device))
    return mix, val_samples


def _pretrain_loop(cfg: TrainConfig, run: SupervisedRun, mix, val_samples: list, total: int, device) -> None:
    from tqdm import tqdm

    from patchflow.pipeline.pretrain import pretrain_validate

    def validate(tag: str) -> None:
        m = pretrain_validate(run.model, val_samples, run.options)
        print(f"pre-training validation @ {run.step} ({tag}): ce {m['candidate_ce']:.3f} top1 {m['top1']:.3f} "
              f"view_acc {m['view_acc']:.3f} coplanarity {m['coplanarity']:.4f}", file=sys.stderr)
        run.extra["history"] = list(run.extra.get("history", [])) + [
            {"step": run.step, "wall_s": run.extra.get("wall_s", 0.0), **m}]
        (cfg.out / "pretrain_validation.json").write_text(json.dumps(run.extra["history"], indent=2))

    def draw(step: int):
        smp, label = mix.sample(step)
        return smp.to(device), {"source": label}

    def on_step(parts: dict, fields: dict) -> None:
        src = run.extra.setdefault("sources", {})
        src[fields["source"]] = int(src.get(fields["source"], 0)) + 1
        bar.update(1)
        bar.set_postfix(ce=f"{parts['candidate_ce']:.2f}", top1=f"{parts['top1']:.2f}")
        if run.step % cfg.pretrain_val_every == 0 or run.step == total:
            validate("periodic")

    def stop(step: int, seconds: float) -> bool:
        return step >= total or (cfg.pretrain_minutes is not None and seconds > 60.0 * cfg.pretrain_minutes)

    t0 = time.time()  # the initial validation counts towards this invocation's time
    if run.step == 0:
        validate("initial")
    bar = tqdm(total=total, initial=min(run.step, total), desc="pretrain", unit="sample", dynamic_ncols=True)
    try:
        supervised_loop(run, draw, log_path=cfg.out / "pretrain_log.jsonl", stop=stop,
                        checkpoint_every=cfg.checkpoint_every, on_step=on_step, timed=True, t0=t0)
    finally:
        bar.close()
    hist = run.extra.get("history") or []
    if not hist or hist[-1]["step"] != run.step:
        validate("final")
        run.save()


# ----------------------------------------------------------------------------- comparison
def compare_ncc(cfg: TrainConfig, weights: Path) -> dict:
    """Held-out comparison of the learned scorer (these weights) with ncc through the
    inference engine on cfg.val_samples synthetic samples (cfg.val_seeds, cfg.height x
    cfg.width); returns {'ncc': metrics, 'learned': metrics, 'setup': ...} and writes it to
    cfg.out/compare_ncc.json."""
    import torch

    from patchflow.pipeline.networks import model_from_file
    from patchflow.pipeline.options import PatchMatchOptions
    from patchflow.pipeline.train import SyntheticTrainingData, TrainOptions, engine_depth_metrics

    path = Path(weights)
    if not path.is_file():
        raise PatchflowInputError("weights file does not exist", path=str(path), field="--compare-ncc")
    try:
        model = model_from_file(path, cfg.device)
    except (ValueError, RuntimeError) as e:
        raise PatchflowInputError(str(e), path=str(path), field="--compare-ncc") from None
    cfg.out.mkdir(parents=True, exist_ok=True)
    val_seeds = int_list(cfg.val_seeds, "--val-seeds")
    opts = TrainOptions(height=cfg.height, width=cfg.width, seed=cfg.seed + 7777)
    data = SyntheticTrainingData(opts, val_seeds)
    samples = [data.sample(i, ref=i % 3, scene_index=i % len(val_seeds)) for i in range(cfg.val_samples)]
    rows = {}
    for name, pm, m in (("ncc", PatchMatchOptions(scorer="ncc"), None),
                        ("learned", PatchMatchOptions(scorer="learned"), model)):
        t0 = time.time()
        with torch.no_grad():
            r = engine_depth_metrics(samples, pm, m, cfg.device)
        r["seconds"] = round(time.time() - t0, 1)
        rows[name] = r
    rows["setup"] = {"weights": str(path), "val_seeds": cfg.val_seeds, "samples": cfg.val_samples,
                     "height": cfg.height, "width": cfg.width,
                     "patchmatch": "PatchMatchOptions defaults (scales 1/8,1/4,1/2; iterations 8,3,3), ref view only"}
    (cfg.out / "compare_ncc.json").write_text(json.dumps(rows, indent=2))
    return rows
