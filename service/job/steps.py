"""The job's steps: import, features, one PatchMatch stage of one view (fusion is
`service/job/fusion_step.py`, the mesh `service/job/mesh_step.py`).

Each step is a plain function `step(spec, store, ..., overwrite=False) -> dict`: it reads its
inputs from the job store, calls a pure `pipeline` function, writes its outputs and writes
their done-marker last. A step whose outputs are complete returns at once (unless
`overwrite`), so a restarted job redoes only unfinished work. Steps know nothing about Ray;
`service/job/dag.py` wraps them in tasks. They return small dicts (never arrays), which travel
as Ray results.
"""
from __future__ import annotations

import logging
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from patchflow.pipeline.masking import computed_pixels, run_stage_masked, stage_mask
from patchflow.pipeline.camera import nearest_network_scale
from patchflow.pipeline.networks import load_pretrained, model_from_file
from patchflow.pipeline.context import make_view_tensors
from patchflow.pipeline.patchmatch import stage_generator, stage_seed
from patchflow.pipeline.types import StageMaps, StageProblem
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.importer import import_scene
from patchflow.service.job.spec import JobSpec, RayCompute

log = logging.getLogger(__name__)

__all__ = [
    "import_step",
    "features_step",
    "stage_step",
    "stage_seed",
    "task_record",
    "select_device",
    "spec_wants_gpu",
    "get_model",
]

# Per-process caches: a Ray worker runs many tasks of the same job.
_LOCK = threading.Lock()
_MODELS: dict[str, Any] = {}
_SCENES: dict[tuple[str, str], Any] = {}


def task_record(run_id: str | None, **extra: Any) -> dict:
    """Who computed an output: run id, pid, host, time (stored with the output's done-marker)."""
    rec = {
        "run_id": run_id or "",
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "time": time.time(),
    }
    rec.update(extra)
    return rec


def _in_ray_worker() -> bool:
    try:
        import ray  # noqa: PLC0415 - only inside Ray; steps also run without it (tests, benchmarks)

        return bool(ray.is_initialized()) and ray.get_runtime_context().worker.mode == ray.WORKER_MODE
    except Exception:  # noqa: BLE001 - Ray missing or not started
        return False


def spec_wants_gpu(spec: JobSpec) -> bool:
    """Whether the job may use GPUs: cluster mode with num_gpus_per_task > 0, or local mode
    (which hands tasks a share of the machine's GPUs when it has any)."""
    c = spec.compute
    if isinstance(c, RayCompute):
        return c.num_gpus_per_task > 0
    return True


def select_device(spec: JobSpec) -> str:
    """torch device of an image task: 'cuda' when the spec asks for GPUs, CUDA is available and
    (inside a Ray task) Ray gave this task a GPU; else 'cpu'.

    Ray normally hides GPUs from tasks that did not ask for one, but not always (e.g.
    RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES), so the task's own GPU ids decide.
    """
    if not spec_wants_gpu(spec) or not torch.cuda.is_available():
        return "cpu"
    if _in_ray_worker():
        import ray  # noqa: PLC0415 - see _in_ray_worker

        return "cuda" if ray.get_gpu_ids() else "cpu"
    return "cuda"


_MODEL_LOADS: dict[str, int] = {}


ADAPTED_WEIGHTS = "adapted"
"""`learned_weights` value naming the weights `patchflow adapt` wrote into the job store."""


def adapt_dir(store_path) -> Path:
    """Folder of `patchflow adapt` inside a job store: weights.pt, checkpoint.pt, log, labels."""
    return Path(store_path) / "adapt"


def resolve_weights(spec: JobSpec):
    """Path of the learned weights the spec selects, or None for the shipped ones. Raises
    PatchflowInputError (field learned_weights) when the selected file does not exist."""
    lw = spec.learned_weights
    if lw is None:
        return None
    if lw == ADAPTED_WEIGHTS:
        p = adapt_dir(spec.output.store) / "weights.pt"
        if not p.is_file():
            raise PatchflowInputError(
                "no adapted weights in the job store: run `patchflow adapt` on this spec first",
                path=str(p), field="learned_weights")
        return p
    p = Path(lw)
    if not p.is_file():
        raise PatchflowInputError("weights file does not exist", path=str(p), field="learned_weights")
    return p


def get_model(device: str, weights=None):
    """The learned scorer, loaded once per process, device and weights file (None = shipped).
    A weights file rewritten since it was loaded (a new `patchflow adapt`) is loaded again."""
    key = device if weights is None else f"{device}|{weights}|{os.stat(weights).st_mtime_ns}"
    with _LOCK:
        model = _MODELS.get(key)
        if model is None:
            if weights is None:
                model = load_pretrained(device=device)
            else:
                model = model_from_file(weights, device)
            _MODELS[key] = model
            _MODEL_LOADS[device] = _MODEL_LOADS.get(device, 0) + 1
        return model


def model_loads(device: str) -> int:
    """How many times this process loaded the model on `device` (1 when the cache works)."""
    return _MODEL_LOADS.get(device, 0)


def _scene(store) -> Any:
    """SceneMeta of the store, read once per process (it never changes within a job)."""
    key = (str(store.path), str(store.job_json))
    with _LOCK:
        meta = _SCENES.get(key)
    if meta is None:
        meta = store.read_scene()
        with _LOCK:
            if len(_SCENES) > 8:
                _SCENES.clear()
            _SCENES[key] = meta
    return meta


def _kernel_record(opts, device: str) -> dict:
    """Which supporting-pixel path a stage used on CPU: 'fused' (the C++ extension loaded in
    this process), 'plain', or 'plain (<why the build/load failed>)'. Never triggers a build."""
    if opts.fused_kernel == "off":
        return {"kernel": "plain"}
    if device != "cpu":
        return {}
    mod = sys.modules.get("patchflow.pipeline.kernels.cpu")
    if mod is None:
        return {"kernel": "plain"}
    err = mod.load_error()
    if err is None and mod.load_seconds() is not None:
        return {"kernel": "fused"}
    return {"kernel": f"plain ({err})" if err else "plain"}


# ----------------------------------------------------------------------------- steps
def import_step(spec: JobSpec, store, overwrite: bool = False) -> dict:
    """Write cameras and working-size images to the store (resumable; see service/job/importer)."""
    t0 = time.perf_counter()
    meta = import_scene(spec, store, overwrite=overwrite)
    return {
        "step": "import",
        "num_views": int(meta.num_views),
        "ref_views": [int(v) for v in meta.ref_views],
        "seconds": time.perf_counter() - t0,
    }


def features_step(
    spec: JobSpec, store, view: int, overwrite: bool = False, *, run_id: str | None = None,
    extra: dict | None = None,
) -> dict:
    """Features + coplanarity of one image at the 3 network scales, stored float16.

    Only the learned scorer uses them; with `scorer='ncc'` this is a no-op.
    """
    out = {"step": "features", "view": int(view), "skipped": False, "computed": False}
    if spec.patchmatch.scorer != "learned":
        out["skipped"] = True
        out["reason"] = "ncc scorer needs no features"
        return out
    if not overwrite and store.features_done(view):
        out["skipped"] = True
        return out
    t0 = time.perf_counter()
    device = select_device(spec)
    model = get_model(device, resolve_weights(spec))
    rgb = store.read_image(view)  # (H, W, 3) uint8
    x = torch.from_numpy(np.ascontiguousarray(rgb)).to(device)
    x = x.permute(2, 0, 1).unsqueeze(0).float().div_(255.0)  # 1 x 3 x H x W
    t_engine = time.perf_counter()
    with torch.no_grad():
        feats, cops = model.extract(x)
    engine = time.perf_counter() - t_engine
    record = task_record(run_id, device=device, model_loads=model_loads(device),
                         seconds=time.perf_counter() - t0, **(extra or {}))
    for s, (f, c) in enumerate(zip(feats, cops)):
        store.write_features(s, view, f[0].to(torch.float16).cpu().numpy(), attrs=record,
                             overwrite=overwrite)
        store.write_coplanarity(s, view, c[0].to(torch.float16).cpu().numpy(), attrs=record,
                                overwrite=overwrite)
    out["computed"] = True
    out["seconds"] = out["task_seconds"] = time.perf_counter() - t0
    out["engine_seconds"] = engine
    return out


def _as_tensor(a, device: str, dtype=None):
    if a is None:
        return None
    t = a if isinstance(a, torch.Tensor) else torch.from_numpy(np.asarray(a))
    if dtype is not None:
        t = t.to(dtype)
    return t.to(device)


def _maps_to(maps, device: str):
    """StageMaps with float32 tensors on `device` (the store may hand back numpy arrays)."""
    if maps is None:
        return None
    return StageMaps(
        depth=_as_tensor(maps.depth, device, torch.float32),
        normal=_as_tensor(maps.normal, device, torch.float32),
        visibility=_as_tensor(maps.visibility, device, torch.float32),
        score=_as_tensor(maps.score, device, torch.float32),
    )


def _maps_to_cpu(maps):
    def cpu(t):
        return t.detach().to("cpu", torch.float32).contiguous() if isinstance(t, torch.Tensor) else t

    return StageMaps(depth=cpu(maps.depth), normal=cpu(maps.normal),
                     visibility=cpu(maps.visibility), score=cpu(maps.score))


def _stage_view_tensors(store, meta, j: int, scale: float, device: str, net_scale: int | None):
    """ViewTensors of view `j` at `scale`: its image and camera, the learned features and
    coplanarity of network scale `net_scale` (None: the NCC scorer, no features), and its
    pixel mask (masks / ROI, service/job/masks.py) when the job has one."""
    feats = cop = None
    if net_scale is not None:
        feats = _as_tensor(store.read_features(net_scale, j), device, torch.float32)
        cop = _as_tensor(store.read_coplanarity(net_scale, j), device, torch.float32)
    vt = make_view_tensors(
        store.read_image(j),
        np.asarray(meta.K[j]),
        np.asarray(meta.cam_T_world[j]),
        scale,
        features=feats,
        coplanarity=cop,
        device=device,
    )
    mask = store.read_mask(j)  # None when the job has no masks / ROI
    if mask is not None:
        vt.mask = stage_mask(mask, vt.hw, device)
    return vt


def _stage_problem(opts, store, meta, stage: int, view: int, device: str, net_scale: int | None) -> StageProblem:
    """The StageProblem of `view` at `stage`: the reference's and its sources' view tensors,
    its depth range, and from stage 1 on its previous-stage maps (and, with geometric
    consistency, the sources' previous-stage maps, None where a source has none)."""
    scale = float(opts.scales[stage])
    sources = meta.sources(view)
    prev_ref = prev_sources = None
    if stage > 0:
        prev_ref = _maps_to(store.read_maps(stage - 1, view), device)
        if opts.geometric_consistency:
            prev_sources = [
                _maps_to(store.read_maps(stage - 1, j), device) if store.maps_done(stage - 1, j) else None
                for j in sources
            ]
    return StageProblem(
        stage=int(stage),
        ref=_stage_view_tensors(store, meta, view, scale, device, net_scale),
        sources=[_stage_view_tensors(store, meta, j, scale, device, net_scale) for j in sources],
        depth_range=(float(meta.depth_ranges[view][0]), float(meta.depth_ranges[view][1])),
        prev_ref=prev_ref,
        prev_sources=prev_sources,
        extra={"view": int(view)},
    )


def _stage_extra(opts, device: str, problem: StageProblem, learned: bool, extra: dict | None) -> dict:
    """What a stage's record adds to `task_record`: the kernel path, the caller's `extra`, the
    pixels computed (masks / ROI) and the model loads of this process (learned scorer)."""
    out = {**_kernel_record(opts, device), **(extra or {})}
    if problem.ref.mask is not None:  # masks / ROI: how much of the view was reconstructed
        out["pixels_computed"] = computed_pixels(problem.ref.mask, problem.ref.hw)
        out["pixels_unmasked"] = int(problem.ref.mask.sum())
    if learned:
        out["model_loads"] = model_loads(device)
    return out


def stage_step(
    spec: JobSpec,
    store,
    stage: int,
    view: int,
    overwrite: bool = False,
    *,
    run_id: str | None = None,
    extra: dict | None = None,
) -> dict:
    """One PatchMatch stage of one reference view: read inputs, `run_stage`, write StageMaps.

    Reads the view's and its sources' images (and features for the learned scorer), their
    cameras, this view's stage-1 maps and (geometric consistency) the sources' stage-1 maps.
    Writes the maps with a record of who computed them (run id, pid, host, time, plus
    `extra`, e.g. the Ray node id) and the done-marker last.
    """
    out = {"step": "stage", "stage": int(stage), "view": int(view), "skipped": False,
           "computed": False}
    if not overwrite and store.maps_done(stage, view):
        out["skipped"] = True
        return out
    t0 = time.perf_counter()
    opts = spec.patchmatch
    meta = _scene(store)
    device = select_device(spec)
    learned = opts.scorer == "learned"
    net_scale = nearest_network_scale(float(opts.scales[stage])) if learned else None
    if not meta.sources(view):
        raise PatchflowInputError(
            f"view '{meta.names[view]}' has no source view and cannot be reconstructed (it can "
            "only serve as a source of other views)", field="ref_views")
    problem = _stage_problem(opts, store, meta, stage, view, device, net_scale)
    seed = stage_seed(opts.seed, stage, view)  # the library's derivation (run_stage's default)
    generator = stage_generator(opts, stage, device, view)
    model = get_model(device, resolve_weights(spec)) if learned else None
    t_engine = time.perf_counter()
    with torch.no_grad():
        maps = run_stage_masked(opts, problem, model=model, generator=generator)
        maps = _maps_to_cpu(maps)
    engine = time.perf_counter() - t_engine
    seconds = time.perf_counter() - t0
    record = task_record(run_id, seconds=seconds, seed=seed, device=device,
                         **_stage_extra(opts, device, problem, learned, extra))
    store.write_maps(stage, view, maps, attrs=record, overwrite=overwrite)
    # seconds: inputs read + engine; engine_seconds: run_stage alone; task_seconds: with the write
    out.update(computed=True, seconds=seconds, engine_seconds=engine, task_seconds=time.perf_counter() - t0,
               pid=record["pid"])
    return out
