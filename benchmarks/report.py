"""patchflow benchmark report: quality, ablations, speed/memory vs size, Ray scaling.

Writes <out>/REPORT.md, <out>/report.json (every raw run) and PNG plots in <out>/figures/ from
the real scenes of the shared data folder (--scene-root, else $PATCHFLOW_SHARED_DATA, else
../shared/data next to the repository):

1. Quality on hololens_000_dev: per-view depth metrics against the sensor depth and the fused
   cloud against a cloud back-projected from the sensor depth of the same frames.
2. Inference ablations: geometric consistency, scorer, adaptive sampling, fused kernel,
   fusion upsampling + median; quality, peak memory and seconds per view for each.
3. Speed and memory vs image size and vs number of source views.
4. Scaling: one job on 1 and 2 Ray nodes, and job time vs number of views.
5. Large scenes: benchmarks/large_scene.py (store of thousands of views, a synthetic job end to
   end with Ray's per-task overhead, the driver's import and plan, view selection with long
   tracks, a model for 10-100 nodes) at the profile's sizes (small ones under --quick).
6. Method: protocol, every raw run, ratios.

Paths in the report (scene root, stores, tracebacks) are printed relative to the checkout
(../shared/data/...), temporary folders as $TMPDIR/..., never as this machine's absolute paths.

Every timed figure is the median of `repeats` (>= 3 unless --tiny) runs after a warm-up, with
min and max; a configuration is measured in its own Python process (peak memory = VmHWM of
that process, or the CUDA allocator peak on a GPU). Each section is a function that can fail
on its own: its error is printed into the report and the other sections still run.

Usage: .venv/bin/python benchmarks/report.py [--quick | --tiny] [--scene-root DIR] [--out DIR]
       [--sections 1,2,3,4,5,6] [--repeats N]
`--quick` finishes in well under 10 minutes on 2 cores (reduced sizes, frames and iterations).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

import numpy as np  # noqa: E402

import common  # noqa: E402  (benchmarks/common.py)

THIS = Path(__file__).resolve()

QUALITY_SCENE = "hololens_000_dev"
SIZE_SCENES = (("hololens_000_dev", 540), ("dtu_scan24", 1600), ("strecha_fountain_p11", 3072))
SOURCES_SCENE = "dtu_scan24"
SCALING_SCENE = "dtu_scan24"
SECTION_TITLES = {
    1: "1. Quality on hololens_000_dev",
    2: "2. Inference ablations",
    3: "3. Speed and memory vs size",
    4: "4. Scaling",
    5: "5. Large scenes",
    6: "6. Method and raw runs",
}
METHOD_SECTION = 6  # runs last: it lists every run of the other sections


# ============================================================================ profiles
@dataclass(frozen=True)
class Profile:
    """Sizes, frames and repeats of one report mode (full, quick, tiny)."""

    name: str
    repeats: int
    warmup: int
    # 'process': a fresh process per configuration; 'section': one process per section with the
    # peak RSS reset between configurations; 'inline': in the report process (tiny/test mode)
    isolate: str
    # index into the sorted image names of the quality scene; the full and quick windows lie inside
    # the training exclusion list (service.learning.datasets.frame_exclusion), so the shipped learned
    # weights never saw them
    quality_start: int
    quality_count: int
    quality_size_px: int
    ablation_start: int
    ablation_count: int
    ablation_size_px: int
    num_sources: int
    size_scale: float  # section 3 sizes as a fraction of the native image size
    sources_counts: tuple[int, ...]
    sources_size_px: int
    scaling_job_views: int
    scaling_views: tuple[int, ...]
    scaling_size_px: int
    options: dict = field(default_factory=dict)  # PatchMatchOptions overrides for every run
    gt_stride: int = 2
    max_cloud_points: int = 400_000
    child_timeout_s: float = 7200.0
    # say whether the quality frames are held out from the shipped weights' training (real scene)
    exclusion_note: bool = True
    # section 5 (benchmarks/large_scene.py on synthetic tiled scenes): store views, end-to-end job
    # views and image size (W, H), driver-only (import + plan) views, read_scene views (two sites),
    # no-op Ray tasks of the per-task overhead; large_job_views 0: the job (and the model built
    # from it) is not run, as in the tiny mode of the tests (a Ray start costs a minute there)
    large_store_views: int = 10_000
    large_job_views: int = 200
    large_job_wh: tuple[int, int] = (40, 30)
    large_plan_views: int = 2_000
    large_select_views: int = 1_000
    large_overhead_tasks: int = 300


PROFILES: dict[str, Profile] = {
    "full": Profile(
        name="full", repeats=3, warmup=1, isolate="process",
        quality_start=27, quality_count=9, quality_size_px=540,  # frames 30-38
        ablation_start=42, ablation_count=4, ablation_size_px=540,  # frames 45-48
        num_sources=4, size_scale=1.0, sources_counts=(2, 4, 8), sources_size_px=800,
        scaling_job_views=10, scaling_views=(10, 20, 40), scaling_size_px=400,
    ),
    "quick": Profile(
        name="quick", repeats=3, warmup=1, isolate="section",
        quality_start=29, quality_count=5, quality_size_px=270,  # frames 32-36
        ablation_start=43, ablation_count=3, ablation_size_px=135,  # frames 46-48
        num_sources=3, size_scale=0.125, sources_counts=(2, 4, 8), sources_size_px=200,
        scaling_job_views=6, scaling_views=(10, 20, 40), scaling_size_px=96,
        options={"scales": (0.125, 0.25, 0.5), "iterations_per_scale": (4, 2, 1)}, gt_stride=4, max_cloud_points=100_000,
        child_timeout_s=900.0, large_store_views=2_000, large_job_views=24, large_plan_views=200,
        large_select_views=200, large_overhead_tasks=100,
    ),
    # for tests/test_report.py on tiny synthetic scenes: single runs, tiny images
    "tiny": Profile(
        name="tiny", repeats=1, warmup=0, isolate="inline",
        quality_start=0, quality_count=3, quality_size_px=64,
        ablation_start=0, ablation_count=3, ablation_size_px=48,
        num_sources=2, size_scale=0.5, sources_counts=(1, 2), sources_size_px=48,
        scaling_job_views=3, scaling_views=(2, 3), scaling_size_px=48,
        options={"scales": (0.125, 0.25, 0.5), "iterations_per_scale": (2, 1, 1)}, gt_stride=2, max_cloud_points=20_000,
        child_timeout_s=300.0, exclusion_note=False, large_store_views=30, large_job_views=0,
        large_job_wh=(32, 24), large_plan_views=8, large_select_views=8, large_overhead_tasks=10,
    ),
}


# ============================================================================ scene helpers
def shared_data_root(arg: str | None = None) -> Path:
    if arg:
        return Path(arg).expanduser().resolve()
    env = os.environ.get("PATCHFLOW_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def portable_path(path: str | Path) -> str:
    """`path` as the report prints it: relative to the checkout when it lies beside it (the
    scene root ../shared/data), else with the temporary folder as $TMPDIR; never this machine's
    absolute prefix."""
    return portable_paths(str(Path(path).resolve()))


def _path_prefixes() -> list[tuple[str, str]]:
    """(absolute prefix, printed form), longest prefix first."""
    pairs = [(str(REPO), "."), (str(REPO.parent), ".."),
             (str(Path(tempfile.gettempdir()).resolve()), "$TMPDIR"), (str(Path.home()), "~")]
    pairs = [(a, b) for a, b in pairs if a not in ("/", "")]
    return sorted(pairs, key=lambda ab: -len(ab[0]))


def portable_paths(text: str) -> str:
    """Every absolute path in `text` under the checkout, its parent, the temporary folder or the
    home folder rewritten relative to the checkout ('/work/shared/data' -> '../shared/data')."""
    import re

    for prefix, short in _path_prefixes():
        # a whole path component only: '/work/x' matches '/work', '/workspace' does not
        text = re.sub(r"(?<![\w.-])" + re.escape(prefix) + r"(?![\w.-])", lambda _m, s=short: s, text)
    return text


def _spec(scene_dir: str | Path, size_px: int, num_sources: int, store: str | Path, pm: dict | None = None,
          ref_views: list[str] | None = None, compute: dict | None = None, fusion: dict | None = None):
    from patchflow.service.job.spec import spec_from_dict

    d: dict[str, Any] = {
        "name": "bench",
        "scene": {"type": "colmap", "path": str(scene_dir)},
        "num_source_views": int(num_sources),
        "max_image_size_px": int(size_px),
        "output": {"store": str(store)},
        "patchmatch": dict(pm or {}),
        "fusion": dict(fusion or {}),
    }
    if ref_views is not None:
        d["ref_views"] = list(ref_views)
    if compute is not None:
        d["compute"] = compute
    return spec_from_dict(d, source="<benchmark>")


def _read(scene_dir: str | Path, size_px: int):
    """The loaded scene of a scene folder at a working size (its spec's store is never written)."""
    from patchflow.service.scenes import read_scene

    return read_scene(_spec(scene_dir, size_px, 32, Path(tempfile.gettempdir()) / "patchflow-bench-unused.zarr"))


def load_subset(scene_dir: str | Path, size_px: int, views: list[int] | None = None,
                names: list[str] | None = None, num_sources: int = 4, ref_only: bool = False):
    """A self-contained sub-scene (SceneMeta re-indexed to the chosen views) and its images.

    views: indices into the scene's sorted image names (or `names` directly). Sources of each
    view are its best-scored sources inside the subset (geometric fallback: nearest index).
    ref_only: the first view is the only reference (sources chosen from the whole scene).
    Returns (meta, images (list of (H, W, 3) uint8), loaded scene, subset indices in the scene).
    """
    from patchflow.pipeline.types import SceneMeta
    from patchflow.service.scenes import load_working_image

    scene = _read(scene_dir, size_px)
    meta = scene.meta
    order = sorted(range(meta.num_views), key=lambda i: meta.names[i])
    if names is not None:
        by_name = {n: i for i, n in enumerate(meta.names)}
        chosen = [by_name[n] for n in names]
    else:
        chosen = [order[i] for i in (views or [])]
    if ref_only:
        ref = chosen[0]
        chosen = [ref] + [j for j in meta.sources(ref) if j != ref][:num_sources]
    idx = {v: k for k, v in enumerate(chosen)}
    n = len(chosen)
    S = max(1, min(num_sources, n - 1))
    pairs = np.full((n, S), -1, np.int64)
    scores = np.zeros((n, S))
    for k, v in enumerate(chosen):
        if ref_only and k > 0:
            continue
        srcs = [idx[j] for j in meta.sources(v) if j in idx and j != v]
        for j in sorted(range(n), key=lambda j: abs(j - k)):  # fallback: neighbours in the subset
            if len(srcs) >= S:
                break
            if j != k and j not in srcs:
                srcs.append(j)
        srcs = srcs[:S]
        pairs[k, : len(srcs)] = srcs
        scores[k, : len(srcs)] = 1.0
    sub = SceneMeta(
        names=[meta.names[v] for v in chosen],
        K=meta.K[chosen], cam_T_world=meta.cam_T_world[chosen], sizes=meta.sizes[chosen],
        original_sizes=meta.original_sizes[chosen], depth_ranges=meta.depth_ranges[chosen],
        pairs=pairs, pair_scores=scores, ref_views=[0] if ref_only else list(range(n)),
        points3d=None,
    )
    images = [load_working_image(scene, v) for v in chosen]
    return sub, images, scene, chosen


def load_gt_depth(scene_dir: Path, name: str) -> np.ndarray | None:
    """Sensor depth (H, W) float64 metres from depth_gt/<stem>.png (uint16 mm), or None."""
    import cv2

    p = Path(scene_dir) / "depth_gt" / (Path(name).stem + ".png")
    if not p.is_file():
        return None
    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    return None if d is None else d.astype(np.float64) / 1000.0


def gt_cloud(meta, gts: list[np.ndarray | None], stride: int, max_points: int, seed: int = 0) -> np.ndarray:
    """World points (P, 3) back-projected from the sensor depth of each view (every stride-th pixel)."""
    from patchflow.pipeline.camera import scale_intrinsics

    pts = []
    for v, gt in enumerate(gts):
        if gt is None:
            continue
        h, w = (int(x) for x in meta.sizes[v])
        gh, gw = gt.shape
        K = scale_intrinsics(meta.K[v], gw / w, gh / h)
        vv, uu = np.mgrid[0:gh:stride, 0:gw:stride]
        d = gt[vv, uu]
        ok = d > 0
        uvw = np.stack([uu[ok], vv[ok], np.ones(ok.sum())], axis=1).astype(np.float64)
        x_cam = (uvw @ np.linalg.inv(K).T) * d[ok][:, None]
        world_T_cam = np.linalg.inv(meta.cam_T_world[v])
        pts.append(x_cam @ world_T_cam[:3, :3].T + world_T_cam[:3, 3])
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    return _subsample(P, max_points, seed)


def _subsample(P: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if len(P) <= n:
        return P
    return P[np.random.default_rng(seed).choice(len(P), n, replace=False)]


def _maps_np(maps) -> dict:
    return {"depth": maps.depth.detach().cpu().numpy(), "normal": maps.normal.detach().cpu().numpy()}


def _model_for(pm: dict, device: str):
    if pm.get("scorer", "ncc") != "learned":
        return None
    from patchflow.pipeline.networks import load_pretrained

    return load_pretrained(device=device)


def learned_available() -> tuple[bool, str]:
    """Whether the shipped weights load (the learned scorer can run)."""
    try:
        from patchflow.pipeline.networks import load_pretrained

        load_pretrained("cpu")
        return True, ""
    except Exception as e:  # noqa: BLE001
        return False, f"{type(e).__name__}: {e}"


# ============================================================================ measured work
# These run inside a child process (common.run_measured): prepare(...) -> run() -> dict.
def prepare_pipeline(scene_dir: str, views: list[int], size_px: int, num_sources: int, pm: dict,
                     fusion: dict, device: str = "cpu", gt_stride: int = 2,
                     max_cloud_points: int = 400_000, per_view: bool = False):
    """Reconstruct + fuse a window of views and score it against the sensor depth (if any)."""
    import cv2
    import torch

    from patchflow.pipeline.evaluation import DepthMetrics, cloud_metrics, depth_metrics
    from patchflow.pipeline.fusion import fuse_view
    from patchflow.pipeline.options import FusionOptions, PatchMatchOptions
    from patchflow.pipeline.patchmatch import reconstruct_views

    torch.manual_seed(0)
    meta, images, _, _ = load_subset(scene_dir, size_px, views=views, num_sources=num_sources)
    opts = PatchMatchOptions(**pm)
    fopts = FusionOptions(**fusion)
    model = _model_for(pm, device)
    gts = [load_gt_depth(Path(scene_dir), n) for n in meta.names]
    has_gt = any(g is not None for g in gts)
    gt_pts = gt_cloud(meta, gts, gt_stride, max_cloud_points) if has_gt else None
    thresholds = (0.02, 0.05, 0.10)

    def run() -> dict:
        t0 = time.perf_counter()
        maps = reconstruct_views(opts, meta, images, model=model, device=device)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t1 = time.perf_counter()
        np_maps = {v: _maps_np(m) for v, m in maps.items()}
        pts = [fuse_view(v, meta, lambda j: np_maps.get(j), lambda j: images[j], fopts)[0]
               for v in meta.ref_views]
        cloud = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
        t2 = time.perf_counter()
        out: dict[str, Any] = {"engine_s": t1 - t0, "fusion_s": t2 - t1, "num_views": len(maps),
                               "num_points": int(len(cloud)),
                               "working_hw": [int(x) for x in meta.sizes[0]]}
        if has_gt:
            acc = DepthMetrics(thresholds)
            rows = []
            errs = []
            for v in meta.ref_views:
                gt = gts[v]
                if gt is None:
                    continue
                pred = cv2.resize(np_maps[v]["depth"], (gt.shape[1], gt.shape[0]),
                                  interpolation=cv2.INTER_NEAREST)
                acc.add(pred, gt)
                if per_view:
                    m = depth_metrics(pred, gt, thresholds)
                    rows.append({"name": meta.names[v], **m})
                ok = (gt > 0)
                e = np.where(pred[ok] > 0, np.abs(pred[ok] - gt[ok]), np.inf)
                errs.append(e)
            out["depth"] = acc.result()
            out["per_view"] = rows
            if per_view and errs:
                e = np.concatenate(errs)
                grid = np.linspace(0, 0.3, 61)
                out["error_curve"] = {"t": grid.tolist(),
                                      "frac": [float(np.mean(e <= t)) for t in grid]}
            sub = _subsample(cloud.astype(np.float64), max_cloud_points, 1)
            out["cloud"] = cloud_metrics(sub, gt_pts, (0.02, 0.05))
            out["num_gt_points"] = int(len(gt_pts))
        return out

    return run


def prepare_single_view(scene_dir: str, size_px: int, num_sources: int, pm: dict, device: str = "cpu",
                        ref_position: float = 0.5):
    """One reference view (at `ref_position` of the sorted names) with its best sources."""
    import torch

    from patchflow.pipeline.options import PatchMatchOptions
    from patchflow.pipeline.patchmatch import reconstruct_views
    from patchflow.service.scenes import read_scene

    spec = _spec(scene_dir, size_px, num_sources, Path(tempfile.gettempdir()) / "patchflow-bench-unused.zarr")
    names = sorted(read_scene(spec).meta.names)
    ref = names[min(len(names) - 1, int(ref_position * len(names)))]
    meta, images, _, _ = load_subset(scene_dir, size_px, names=[ref], num_sources=num_sources,
                                     ref_only=True)
    opts = PatchMatchOptions(**pm)
    model = _model_for(pm, device)

    def run() -> dict:
        maps = reconstruct_views(opts, meta, images, model=model, views=[0], device=device)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        h, w = (int(x) for x in meta.sizes[0])
        return {"h": h, "w": w, "num_sources": len(meta.sources(0)), "ref": ref,
                "valid": float((maps[0].depth > 0).float().mean())}

    return run


# ============================================================================ running configs
class Runner:
    """Measures configurations as the profile says (own process each, or batched)."""

    def __init__(self, profile: Profile, device: str, log: Callable[[str], None]):
        self.profile = profile
        self.device = device
        self.log = log
        self.runs: list[dict] = []  # every measured configuration, for section 5 / report.json

    def measure(self, section: int, label: str, func: str, kwargs: dict,
                repeats: int | None = None, warmup: int | None = None) -> common.Measured:
        p = self.profile
        kwargs = {**kwargs, "device": self.device}
        reps = p.repeats if repeats is None else repeats
        warm = p.warmup if warmup is None else warmup
        self.log(f"  [{section}] {label} ...")
        m = common.run_measured(THIS, func, kwargs, repeats=reps, warmup=warm,
                                timeout_s=p.child_timeout_s)
        self._record(section, label, m)
        return m

    def measure_batch(self, section: int, items: list[tuple[str, str, dict]],
                      repeats: int | None = None, warmup: int | None = None) -> list[common.Measured]:
        """items: (label, func, kwargs). Isolated profiles use one process per item."""
        p = self.profile
        reps = p.repeats if repeats is None else repeats
        warm = p.warmup if warmup is None else warmup
        if p.isolate == "process":
            return [self.measure(section, lab, f, kw, reps, warm) for lab, f, kw in items]
        batch = [{"func": f, "kwargs": {**kw, "device": self.device}} for _, f, kw in items]
        if p.isolate == "inline":
            self.log(f"  [{section}] {len(items)} configurations in the report process")
            res = batch_child(batch, reps, warm)()
            ms = common.Measured(True, common.Timing([]), res)
            return self._unpack(section, items, ms)
        self.log(f"  [{section}] {len(items)} configurations in one process: "
                 + ", ".join(lab for lab, _, _ in items))
        ms = common.run_measured(THIS, "batch_child", {"items": batch, "repeats": reps, "warmup": warm},
                                 repeats=1, warmup=0, timeout_s=p.child_timeout_s * max(1, len(items)))
        return self._unpack(section, items, ms)

    def _unpack(self, section: int, items: list, ms: common.Measured) -> list[common.Measured]:
        out = []
        if not ms.ok:
            for lab, _, _ in items:
                m = common.Measured(False, common.Timing([]), {}, error=ms.error)
                self._record(section, lab, m)
                out.append(m)
            return out
        for (lab, _, _), r in zip(items, ms.result["items"]):
            m = common.Measured(
                bool(r["ok"]), common.Timing(r.get("times", []), r.get("warmup_times", [])),
                r.get("result") or {}, peak_rss_mb=r.get("peak_rss_mb"),
                baseline_rss_mb=r.get("baseline_rss_mb"), cuda_peak_mb=r.get("cuda_peak_mb"),
                error=r.get("error", ""))
            self._record(section, lab, m)
            out.append(m)
        return out

    def _record(self, section: int, label: str, m: common.Measured) -> None:
        if not m.ok:
            self.log(f"    failed: {m.error.splitlines()[0] if m.error else '?'}")
        else:
            self.log(f"    {m.timing.fmt()} s, peak {_mb(m.peak_mb)}")
        self.runs.append({"section": section, "label": label, "ok": m.ok, "error": m.error,
                          "timing": m.timing.as_dict(), "peak_rss_mb": m.peak_rss_mb,
                          "baseline_rss_mb": m.baseline_rss_mb, "cuda_peak_mb": m.cuda_peak_mb,
                          "result": m.result})


def batch_child(items: list[dict], repeats: int, warmup: int, device: str = "cpu"):
    """Child-side batch: prepare every item, then run them round-robin in this process.

    Round k runs every configuration once, so a change of machine load hits all of them alike
    and their ratios stay fair. Before each timed call the peak RSS (and CUDA peak) is reset;
    an item's peak memory is the largest peak over its calls (it includes the small prepared
    inputs of the other items, the same for every item).
    """

    def _fail(e: BaseException) -> dict:
        return {"ok": False, "error": f"{type(e).__name__}: {e}\n"
                + "".join(traceback.format_exc().splitlines(keepends=True)[-4:])}

    def _cuda_reset() -> None:
        try:
            import torch

            if torch.cuda.is_available() and torch.cuda.is_initialized():
                torch.cuda.empty_cache()
                torch.cuda.reset_peak_memory_stats()
        except Exception:  # noqa: BLE001
            pass

    def _cuda_peak() -> float | None:
        try:
            import torch

            if torch.cuda.is_available() and torch.cuda.is_initialized():
                return torch.cuda.max_memory_allocated() / 2**20
        except Exception:  # noqa: BLE001
            pass
        return None

    def run() -> dict:
        import gc

        common.fixed_mmap_threshold()
        state: list[dict] = []
        for it in items:
            try:
                fn = globals()[it["func"]](**it["kwargs"])
                state.append({"fn": fn, "ok": True, "times": [], "warmup_times": [], "peak": None,
                              "cuda": None, "base": None, "result": None})
            except Exception as e:  # noqa: BLE001
                state.append(_fail(e))
        rounds = [("warmup_times", k) for k in range(warmup)] + [("times", k) for k in range(repeats)]
        for key, _ in rounds:
            for st in state:
                if not st.get("ok"):
                    continue
                gc.collect()
                _trim_heap()
                reset = _reset_peak_rss()
                _cuda_reset()
                base = common.rss_mb()
                try:
                    t0 = time.perf_counter()
                    res = st["fn"]()
                    st[key].append(time.perf_counter() - t0)
                except Exception as e:  # noqa: BLE001
                    st.clear()
                    st.update(_fail(e))
                    continue
                st["result"] = res
                st["base"] = base if st["base"] is None else min(st["base"], base)
                if reset:
                    pk = common.peak_rss_mb()
                    st["peak"] = pk if st["peak"] is None else max(st["peak"], pk)
                cp = _cuda_peak()
                if cp is not None:
                    st["cuda"] = cp if st["cuda"] is None else max(st["cuda"], cp)
        out = []
        for st in state:
            if not st.get("ok"):
                out.append(st)
                continue
            out.append({"ok": True, "times": st["times"], "warmup_times": st["warmup_times"],
                        "result": common._jsonable(st["result"]), "peak_rss_mb": st["peak"],
                        "baseline_rss_mb": st["base"], "cuda_peak_mb": st["cuda"]})
        return {"items": out}

    return run


def _trim_heap() -> None:
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except Exception:  # noqa: BLE001
        pass


def _reset_peak_rss() -> bool:
    """Reset this process's VmHWM to its current RSS (Linux clear_refs '5'); False if impossible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# ============================================================================ formatting
def _mb(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.0f} MiB"


def _delta(m: common.Measured) -> str:
    """Peak memory above the process's resident size before the measured calls (on CUDA the
    allocator peak is already the work alone)."""
    if m.cuda_peak_mb is not None:
        return _mb(m.cuda_peak_mb)
    if m.peak_rss_mb is None or m.baseline_rss_mb is None:
        return "n/a"
    return _mb(max(0.0, m.peak_rss_mb - m.baseline_rss_mb))


def _pct(x: float | None) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _num(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and (math.isnan(x) or math.isinf(x))):
        return "n/a"
    return f"{x:.{digits}f}"


def table(headers: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        return str(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def _err_line(m: common.Measured) -> str:
    first = (m.error or "failed").strip().splitlines()[0]
    return f"failed: {first[:160]}"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_figure(fig, ctx: "Context", name: str) -> Path:
    """Lay out `fig`, write it as figures/<name> (110 dpi), close it; returns the file."""
    fig.tight_layout()
    path = ctx.fig(name)
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def _errbar(ax, x, timings: list[common.Timing], **kw):
    med = [t.median for t in timings]
    lo = [t.median - t.min for t in timings]
    hi = [t.max - t.median for t in timings]
    ax.errorbar(x, med, yerr=[lo, hi], capsize=4, marker="o", **kw)


# ============================================================================ sections
@dataclass
class Context:
    profile: Profile
    root: Path
    out: Path
    figures: Path
    device: str
    runner: Runner
    base_pm: dict
    learned_ok: bool
    learned_error: str
    log: Callable[[str], None]
    ratios: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def scene(self, name: str) -> Path:
        p = self.root / name
        if not p.is_dir():
            raise FileNotFoundError(f"scene {name} not found under {self.root}")
        return p

    def fig(self, name: str) -> Path:
        self.figures.mkdir(parents=True, exist_ok=True)
        return self.figures / name

    def rel(self, path: Path) -> str:
        return os.path.relpath(path, self.out)


def _image_names(scene: Path, views: list[int]) -> list[str]:
    """Names of `views`, indices into the scene's sorted image names as load_subset takes them."""
    names = sorted(_read(scene, 64).meta.names)
    return [names[v] for v in views if v < len(names)]


def unseen_note(names: list[str]) -> str:
    """Whether the frames are ones the shipped learned weights never trained on: all of them lie in
    the training exclusion list of hololens_000_dev (service.learning.datasets.frame_exclusion)."""
    from patchflow.service.learning.datasets import _frame_number, frame_exclusion

    excluded = frame_exclusion()
    nums = [k for k in map(_frame_number, names) if k is not None]
    if not nums:  # not frame-numbered (a synthetic test scene)
        return ""
    seen = [n for n in nums if n not in excluded]
    if not seen and len(nums) == len(names):
        return (f"All {len(names)} frames are in the training exclusion list: the shipped learned "
                f"weights never saw them.")
    return (f"**{len(seen)} of these {len(names)} frames were training frames of the shipped learned "
            f"weights** (not in service.learning.datasets.frame_exclusion): their learned figures are not "
            f"held-out figures.")


def section_quality(ctx: Context) -> str:
    p = ctx.profile
    scene = ctx.scene(QUALITY_SCENE)
    views = list(range(p.quality_start, p.quality_start + p.quality_count))
    configs = [("baseline (" + ctx.base_pm["scorer"] + ", geometric consistency)", ctx.base_pm)]
    if ctx.base_pm["scorer"] == "learned":
        configs.append(("ncc, geometric consistency", {**ctx.base_pm, "scorer": "ncc"}))
    items = [(lab, "prepare_pipeline",
              dict(scene_dir=str(scene), views=views, size_px=p.quality_size_px,
                   num_sources=p.num_sources, pm=pm, fusion={}, gt_stride=p.gt_stride,
                   max_cloud_points=p.max_cloud_points, per_view=True))
             for lab, pm in configs]
    ms = ctx.runner.measure_batch(1, items, repeats=1, warmup=0)
    out = []
    base = ms[0]
    if not base.ok:
        raise RuntimeError(f"baseline run failed: {base.error}")
    r = base.result
    h, w = r["working_hw"]
    out.append(f"Frames: {r['num_views']} consecutive views of {QUALITY_SCENE} starting at sorted "
               f"index {p.quality_start} ({', '.join(v['name'] for v in r.get('per_view', [])[:1])} "
               f"onwards), working size {w}x{h}, {p.num_sources} source views each (best by shared "
               f"sparse points inside the window). Predictions are nearest-upsampled to the "
               f"sensor depth grid; a valid sensor pixel without a prediction counts as a miss. "
               f"The reference cloud is the sensor depth of the same frames back-projected with "
               f"the ground-truth poses (pixel stride {p.gt_stride}, {r.get('num_gt_points', 0)} "
               f"points). {unseen_note([v['name'] for v in r.get('per_view', [])]) if p.exclusion_note else ''}\n")
    if "depth" not in r:
        raise RuntimeError(f"{QUALITY_SCENE} has no depth_gt/ folder")
    rows = []
    for v in r["per_view"]:
        rows.append([v["name"], _pct(v["within"]["0.02"]), _pct(v["within"]["0.05"]),
                     _pct(v["within"]["0.1"]), _num(v["abs_rel"]), _num(v["median_abs_error"]),
                     _pct(v["completeness"])])
    for lab, m in zip([c[0] for c in configs], ms):
        if not m.ok:
            rows.append([f"**all ({lab})**", _err_line(m), "", "", "", "", ""])
            continue
        d = m.result["depth"]
        rows.append([f"**all ({lab})**", _pct(d["within"]["0.02"]), _pct(d["within"]["0.05"]),
                     _pct(d["within"]["0.1"]), _num(d["abs_rel"]), _num(d["median_abs_error"]),
                     _pct(d["completeness"])])
    out.append("Per-view depth (baseline), % of valid sensor pixels:\n")
    out.append(table(["view", "<2 cm %", "<5 cm %", "<10 cm %", "AbsRel", "median err [m]",
                      "completeness %"], rows))
    rows = []
    for lab, m in zip([c[0] for c in configs], ms):
        if not m.ok:
            rows.append([lab, _err_line(m)] + [""] * 7)
            continue
        c = m.result["cloud"]["thresholds"]
        rows.append([lab, m.result["num_points"], _pct(c["0.02"]["accuracy"]),
                     _pct(c["0.02"]["completeness"]), _pct(c["0.02"]["f1"]),
                     _pct(c["0.05"]["accuracy"]), _pct(c["0.05"]["completeness"]),
                     _pct(c["0.05"]["f1"]), _num(m.result["engine_s"] / max(1, m.result["num_views"]), 2)])
    out.append("\nFused cloud against the sensor cloud (accuracy: fused points within t of the "
               "sensor cloud; completeness: sensor points within t of the fused cloud):\n")
    out.append(table(["config", "points", "acc 2 cm %", "comp 2 cm %", "F1 2 cm %", "acc 5 cm %",
                      "comp 5 cm %", "F1 5 cm %", "s/view (single run)"], rows))
    # plot: cumulative depth error
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for lab, m in zip([c[0] for c in configs], ms):
        if m.ok and "error_curve" in m.result:
            ec = m.result["error_curve"]
            ax.plot(np.array(ec["t"]) * 100, np.array(ec["frac"]) * 100, label=lab)
    for t in (2, 5, 10):
        ax.axvline(t, color="0.8", lw=0.8)
    ax.set_xlabel("depth error threshold [cm]")
    ax.set_ylabel("% of valid sensor pixels within")
    ax.set_title(f"{QUALITY_SCENE}: depth error ({r['num_views']} views)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    path = _save_figure(fig, ctx, "quality_depth_error.png")
    out.append(f"\n![cumulative depth error]({ctx.rel(path)})")
    return "\n".join(out)


def _ablation_configs(ctx: Context) -> list[tuple[str, dict, dict]]:
    b = ctx.base_pm
    other = "ncc" if b["scorer"] == "learned" else "learned"
    rows = [
        (f"baseline: {b['scorer']}, geometric consistency on, k=8, fused kernel auto, median on", b, {}),
        ("geometric consistency off", {**b, "geometric_consistency": False}, {}),
        (f"scorer {other}", {**b, "scorer": other}, {}),
        ("adaptive sampling k=3", {**b, "adaptive_sampling_k": 3}, {}),
        ("adaptive sampling k=5", {**b, "adaptive_sampling_k": 5}, {}),
        ("fused kernel on", {**b, "fused_kernel": "on"}, {}),
        ("plain PyTorch (fused kernel off)", {**b, "fused_kernel": "off"}, {}),
        ("fusion without upsampling + median", b, {"upsample_median": False}),
    ]
    return rows


def section_ablations(ctx: Context) -> str:
    p = ctx.profile
    scene = ctx.scene(QUALITY_SCENE)
    views = list(range(p.ablation_start, p.ablation_start + p.ablation_count))
    configs = _ablation_configs(ctx)
    items = []
    for lab, pm, fu in configs:
        if pm.get("scorer") == "learned" and not ctx.learned_ok:
            items.append(None)
            continue
        items.append((lab, "prepare_pipeline",
                      dict(scene_dir=str(scene), views=views, size_px=p.ablation_size_px,
                           num_sources=p.num_sources, pm=pm, fusion=fu, gt_stride=p.gt_stride,
                           max_cloud_points=p.max_cloud_points)))
    ms_iter = iter(ctx.runner.measure_batch(2, [it for it in items if it is not None]))
    ms: list[common.Measured | None] = [None if it is None else next(ms_iter) for it in items]
    base = ms[0]
    rows = []
    per_view: dict[str, common.Timing] = {}
    hw = None
    for (lab, pm, fu), m in zip(configs, ms):
        if m is None:
            rows.append([lab, f"n/a: learned weights unavailable ({ctx.learned_error[:90]})"] + [""] * 8)
            continue
        if not m.ok:
            rows.append([lab, _err_line(m)] + [""] * 8)
            continue
        r = m.result
        hw = r["working_hw"]
        nv = max(1, r["num_views"])
        t = m.timing.scaled(1.0 / nv)
        per_view[lab] = t
        d = r.get("depth", {})
        c = r.get("cloud", {}).get("thresholds", {})
        rows.append([lab, _pct(d.get("within", {}).get("0.05")), _num(d.get("abs_rel")),
                     _pct(d.get("completeness")), _pct(c.get("0.05", {}).get("f1")),
                     _pct(c.get("0.02", {}).get("f1")), r.get("num_points", "n/a"), _mb(m.peak_mb),
                     _delta(m), t.fmt(2)])
    out = [f"{p.ablation_count} consecutive views of {QUALITY_SCENE} (sorted index "
           f"{p.ablation_start}..), working size {hw[1] if hw else '?'}x{hw[0] if hw else '?'}, "
           f"{p.num_sources} sources each; options {_opts_text(ctx.base_pm)}. Depth figures "
           f"against the sensor depth, F1 of the fused cloud against the sensor cloud; "
           f"seconds per view = (inference + fusion) / views, median [min-max] of "
           f"{p.repeats} runs after {p.warmup} warm-up; peak memory = "
           f"{'CUDA allocator peak' if ctx.device.startswith('cuda') else 'peak RSS of the measuring process'}"
           f", peak - runtime = that peak minus the process's resident size before the call "
           f"(Python, torch, inputs). {unseen_note(_image_names(scene, views)) if p.exclusion_note else ''}\n"]
    out.append(table(["configuration", "<5 cm %", "AbsRel", "completeness %", "F1 5 cm %",
                      "F1 2 cm %", "fused points", "peak memory", "peak - runtime", "s/view"], rows))
    base_lab = configs[0][0]
    if base_lab in per_view:
        for lab in per_view:
            if lab != base_lab:
                ctx.ratios.append((f"ablation: {lab} vs baseline (time per view)",
                                   f"{per_view[lab].median / per_view[base_lab].median:.2f}x"))
    if "fused kernel on" in per_view and "plain PyTorch (fused kernel off)" in per_view:
        sp = per_view["plain PyTorch (fused kernel off)"].median / per_view["fused kernel on"].median
        out.append(f"\nFused kernel speed-up over plain PyTorch in this run: {sp:.2f}x.")
    # plot
    plt = _plt()
    labs = [lab for lab, _, _ in configs if lab in per_view]
    if labs:
        fig, ax = plt.subplots(figsize=(7, 3.8))
        y = np.arange(len(labs))
        med = [per_view[lab].median for lab in labs]
        err = [[per_view[lab].median - per_view[lab].min for lab in labs],
               [per_view[lab].max - per_view[lab].median for lab in labs]]
        ax.barh(y, med, xerr=err, capsize=3, color="tab:blue")
        ax.set_yticks(y)
        ax.set_yticklabels([lab.split(":")[0][:40] for lab in labs], fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("seconds per view (median, min-max)")
        ax.set_title("Inference ablations")
        path = _save_figure(fig, ctx, "ablations.png")
        out.append(f"\n![ablations]({ctx.rel(path)})")
    if base is None or not base.ok:
        raise RuntimeError("the baseline configuration failed; see the table")
    return "\n".join(out)


def _opts_text(pm: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in pm.items()) or "defaults"


def section_size(ctx: Context) -> str:
    p = ctx.profile
    items = []
    labels = []
    for name, native in SIZE_SCENES:
        size = max(16, int(round(native * p.size_scale)))
        try:
            sdir = ctx.scene(name)
        except FileNotFoundError as e:
            ctx.notes.append(str(e))
            continue
        lab = f"{name} @ {size} px"
        labels.append((lab, name, "size"))
        items.append((lab, "prepare_single_view",
                      dict(scene_dir=str(sdir), size_px=size, num_sources=p.num_sources, pm=ctx.base_pm)))
    src_dir = ctx.scene(SOURCES_SCENE)
    for s in p.sources_counts:
        lab = f"{SOURCES_SCENE} @ {p.sources_size_px} px, {s} sources"
        labels.append((lab, SOURCES_SCENE, "sources"))
        items.append((lab, "prepare_single_view",
                      dict(scene_dir=str(src_dir), size_px=p.sources_size_px, num_sources=s,
                           pm=ctx.base_pm)))
    ms = ctx.runner.measure_batch(3, items)
    size_rows, src_rows = [], []
    size_pts, src_pts = [], []
    for (lab, name, kind), m in zip(labels, ms):
        if not m.ok:
            (size_rows if kind == "size" else src_rows).append([lab, _err_line(m), "", "", "", "", ""])
            continue
        r = m.result
        mp = r["h"] * r["w"] / 1e6
        row = [name, f"{r['w']}x{r['h']}", r["num_sources"], m.timing.fmt(2), _mb(m.peak_mb),
               _delta(m), _num(m.timing.median / max(mp, 1e-9), 2)]
        if kind == "size":
            size_rows.append(row)
            size_pts.append((mp, m, f"{r['w']}x{r['h']}"))
        else:
            src_rows.append(row)
            src_pts.append((r["num_sources"], m))
    hdr = ["scene", "working size", "sources", "s/view", "peak memory", "peak - runtime",
           "s per megapixel"]
    note = ("" if p.size_scale == 1.0 else
            f" (this mode scales the native sizes 540x360 / 1600x1200 / 3072x2048 by {p.size_scale:g})")
    out = [f"One reference view (the middle of the sorted names) with its best {p.num_sources} "
           f"sources; options {_opts_text(ctx.base_pm)}; s/view is median [min-max] of "
           f"{p.repeats} runs after {p.warmup} warm-up{note}.\n",
           "By image size:\n", table(hdr, size_rows),
           f"\nBy number of source views ({SOURCES_SCENE}, longest side {p.sources_size_px} px):\n",
           table(hdr, src_rows)]
    plt = _plt()
    for pts, fname, xlabel, title in (
        (size_pts, "speed_vs_size.png", "megapixels (working image)", "Time and memory vs image size"),
        (src_pts, "speed_vs_sources.png", "source views", "Time and memory vs number of source views"),
    ):
        if not pts:
            continue
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        xs = [q[0] for q in pts]
        _errbar(ax, xs, [q[1].timing for q in pts], color="tab:blue", label="s/view")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("seconds per view", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(xs, [q[1].peak_mb or 0 for q in pts], "s--", color="tab:red", label="peak memory")
        ax2.set_ylabel("peak memory [MiB]", color="tab:red")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        path = _save_figure(fig, ctx, fname)
        out.append(f"\n![{title}]({ctx.rel(path)})")
    if len(size_pts) >= 2:
        a, b = size_pts[0], size_pts[-1]
        ctx.ratios.append((f"size: {b[2]} vs {a[2]} time per view ({b[0] / a[0]:.1f}x the pixels)",
                           f"{b[1].timing.median / a[1].timing.median:.2f}x"))
    if len(src_pts) >= 2:
        a, b = src_pts[0], src_pts[-1]
        ctx.ratios.append((f"sources: {b[0]} vs {a[0]} source views, time per view",
                           f"{b[1].timing.median / a[1].timing.median:.2f}x"))
    if not size_pts and not src_pts:
        raise RuntimeError("every configuration failed; see the tables")
    return "\n".join(out)


def section_scaling(ctx: Context) -> str:
    """run_job on a Ray cluster of 1 then 2 nodes (1 CPU each, same machine), and vs views."""
    import ray
    from ray.cluster_utils import Cluster

    from patchflow.service.job.runner import run_job
    from patchflow.service.scenes import read_scene

    p = ctx.profile
    scene = ctx.scene(SCALING_SCENE)
    tmp = Path(tempfile.mkdtemp(prefix="patchflow-bench-"))
    names = sorted(read_scene(_spec(scene, p.scaling_size_px, p.num_sources, tmp / "x.zarr")).meta.names)
    pm = ctx.base_pm
    cluster = None
    counter = [0]

    def job(n_views: int, address: str) -> Callable[[], dict]:
        def run() -> dict:
            counter[0] += 1
            store = tmp / f"job{counter[0]}.zarr"
            spec = _spec(scene, p.scaling_size_px, p.num_sources, store, pm=pm,
                         ref_views=names[:n_views],
                         compute={"mode": "ray", "address": address, "num_cpus_per_task": 1})
            summary = run_job(spec, address=address, progress=False, overwrite=True).to_summary()
            shutil.rmtree(store, ignore_errors=True)
            if summary.get("state") != "done":
                raise RuntimeError(f"job ended {summary.get('state')}")
            return summary

        return run

    results: dict[str, tuple[common.Timing, dict]] = {}
    try:
        ctx.log("  [4] starting a 1-node Ray cluster (1 CPU)")
        cluster = Cluster(initialize_head=True,
                          head_node_args={"num_cpus": 1, "num_gpus": 0, "include_dashboard": False})
        addr = cluster.address
        if ray.is_initialized():
            ray.shutdown()
        # One driver for the whole section: run_job reuses the connection (and Ray's warm
        # worker processes) instead of starting a new Ray job, so worker start-up is paid in
        # the warm-up jobs, not in the timed runs.
        ray.init(address=addr, logging_level="WARNING", log_to_driver=False)
        warm_views = min(p.scaling_views + (p.scaling_job_views,))
        if p.warmup:
            t_warm, _ = common.time_call(job(warm_views, addr), 1, 0)
            ctx.log(f"    warm-up job {t_warm.median:.1f} s")
        t1, s1 = common.time_call(job(p.scaling_job_views, addr), p.repeats, 0)
        results["1 node"] = (t1, s1)
        ctx.log(f"    1 node: {t1.fmt()} s")
        ctx.log("  [4] adding a second node (1 CPU)")
        cluster.add_node(num_cpus=1, num_gpus=0)
        cluster.wait_for_nodes()
        if p.warmup:
            t_warm2, _ = common.time_call(job(p.scaling_job_views, addr), 1, 0)  # warms the new node
            ctx.log(f"    warm-up job {t_warm2.median:.1f} s")
        t2, s2 = common.time_call(job(p.scaling_job_views, addr), p.repeats, 0)
        results["2 nodes"] = (t2, s2)
        ctx.log(f"    2 nodes: {t2.fmt()} s")
        # views sweep, round-robin over the sizes so load changes hit every size alike
        sweep = [min(n, len(names)) for n in p.scaling_views]
        vals: dict[int, list[float]] = {n: [] for n in sweep}
        last: dict[int, dict] = {}
        for _ in range(p.repeats):
            for n in sweep:
                t, last[n] = common.time_call(job(n, addr), 1, 0)
                vals[n] += t.values
        for n in sweep:
            results[f"{n} views"] = (common.Timing(vals[n]), last[n])
            ctx.log(f"    {n} views: {results[f'{n} views'][0].fmt()} s")
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if cluster is not None:
            cluster.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    for lab, (t, s) in results.items():
        ctx.runner.runs.append({"section": 4, "label": lab, "ok": True, "error": "",
                                "timing": t.as_dict(), "result": common._jsonable(s)})
    rows = []
    for lab in ("1 node", "2 nodes"):
        t, s = results[lab]
        rows.append([lab, p.scaling_job_views, t.fmt(2), _num(t.median / p.scaling_job_views, 2),
                     _stage_times(s)])
    sp = results["1 node"][0].median / results["2 nodes"][0].median
    ctx.ratios.append(("scaling: 1 node / 2 nodes wall time (speed-up)", f"{sp:.2f}x"))
    out = [f"`service.job.runner.run_job` on {SCALING_SCENE} (longest side {p.scaling_size_px} px, "
           f"{p.num_sources} sources, options {_opts_text(pm)}) against a Ray cluster started "
           f"with `ray.cluster_utils.Cluster` on this machine: one node, then two nodes, each "
           f"with 1 CPU (every task asks for 1 CPU). Wall time of the whole job (scene import, "
           f"all tasks, fusion, PLY), median [min-max] of {p.repeats} runs "
           + ("after a warm-up job (one per cluster shape, so every node has warm workers)"
              if p.warmup else "without warm-up")
           + "; one driver stays connected, each run writes a fresh store.\n",
           table(["cluster", "views", "wall s", "s/view", "task groups (s from graph start)"], rows),
           f"\nSpeed-up of 2 nodes over 1 node in this run: {sp:.2f}x.\n",
           "Total time vs number of reconstructed views (2 nodes):\n"]
    rows, xs, ts = [], [], []
    for n in p.scaling_views:
        lab = f"{min(n, len(names))} views"
        t, s = results[lab]
        nv = min(n, len(names))
        rows.append([nv, t.fmt(2), _num(t.median / nv, 2), _stage_times(s)])
        xs.append(nv)
        ts.append(t)
    out.append(table(["views", "wall s", "s/view", "task groups (s from graph start)"], rows))
    if len(ts) >= 2:
        ctx.ratios.append((f"scaling: {xs[-1]} vs {xs[0]} views wall time ({xs[-1] / xs[0]:.1f}x the views)",
                           f"{ts[-1].median / ts[0].median:.2f}x"))
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8.5, 3.4))
    _errbar(axes[0], xs, ts, color="tab:blue")
    axes[0].set_xlabel("views")
    axes[0].set_ylabel("job wall time [s]")
    axes[0].set_title("Job time vs views (2 nodes)")
    axes[0].grid(alpha=0.3)
    tn = [results["1 node"][0], results["2 nodes"][0]]
    axes[1].bar([0, 1], [t.median for t in tn],
                yerr=[[t.median - t.min for t in tn], [t.max - t.median for t in tn]], capsize=4,
                color=["tab:gray", "tab:blue"])
    axes[1].set_xticks([0, 1])
    axes[1].set_xticklabels(["1 node", "2 nodes"])
    axes[1].set_ylabel("job wall time [s]")
    axes[1].set_title(f"{p.scaling_job_views} views: 1 vs 2 Ray nodes")
    path = _save_figure(fig, ctx, "scaling.png")
    out.append(f"\n![scaling]({ctx.rel(path)})")
    return "\n".join(out)


LARGE_SCRIPT = REPO / "benchmarks" / "large_scene.py"
MIB = 2 ** 20


def large_scene_commands(p: Profile) -> list[tuple[str, list[str]]]:
    """(result key, benchmarks/large_scene.py arguments) of section 5 at the profile's sizes."""
    size = "x".join(str(x) for x in p.large_job_wh)
    tile = max(2, p.large_select_views // 2)
    job = [("job", ["job", "--views", str(p.large_job_views), "--size", size,
                    "--overhead-tasks", str(p.large_overhead_tasks)])] if p.large_job_views else []
    return [
        ("store", ["store", "--views", str(p.large_store_views)]),
        *job,
        ("plan", ["plan", "--plan-views", str(p.large_plan_views), "--size", size]),
        ("select", ["select", "--views", str(p.large_select_views), "--views-per-tile", str(tile),
                    "--size", size]),
    ]


def run_large_scene(args: list[str], work: Path, timeout_s: float) -> tuple[dict, float]:
    """`benchmarks/large_scene.py ARGS --workdir work --json work/result.json` in a fresh
    process; returns (its results, wall seconds). Raises with the tail of its stderr."""
    import subprocess

    work.mkdir(parents=True, exist_ok=True)
    out = work / "result.json"
    cmd = [sys.executable, str(LARGE_SCRIPT), *args, "--workdir", str(work), "--json", str(out)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=REPO)
    wall = time.perf_counter() - t0
    if proc.returncode != 0 or not out.is_file():
        raise RuntimeError(f"large_scene.py {' '.join(args)} exited {proc.returncode}: "
                           f"{proc.stderr.strip()[-1500:]}")
    return json.loads(out.read_text()), wall


def section_large(ctx: Context) -> str:
    """benchmarks/large_scene.py store, job (+ Ray overhead), plan, select and the node model."""
    import large_scene  # benchmarks/large_scene.py

    p = ctx.profile
    tmp = Path(tempfile.mkdtemp(prefix="patchflow-bench-large-"))
    res: dict[str, dict] = {}
    failed: dict[str, str] = {}
    load0 = os.getloadavg()
    try:
        for key, args in large_scene_commands(p):
            ctx.log(f"  [5] large_scene.py {' '.join(args)} ...")
            label = f"large_scene.py {' '.join(args)}"
            try:
                r, wall = run_large_scene(args, tmp / key, p.child_timeout_s)
            except Exception as e:  # noqa: BLE001 - one command failing leaves the others
                failed[key] = f"{type(e).__name__}: {e}"
                ctx.log(f"    failed: {failed[key].splitlines()[0][:200]}")
                ctx.runner.runs.append({"section": 5, "label": label, "ok": False,
                                        "error": failed[key], "timing": {}, "result": {}})
                continue
            res.update(r)
            peak = {"job": r.get("job", {}).get("driver_peak_rss"),
                    "plan": r.get("plan", {}).get("driver_peak_rss"),
                    "select": r.get("select", {}).get("peak_rss")}.get(key)
            ctx.log(f"    {wall:.1f} s")
            ctx.runner.runs.append({"section": 5, "label": label, "ok": True, "error": "",
                                    "timing": common.Timing([wall]).as_dict(),
                                    "peak_rss_mb": None if peak is None else peak / MIB,
                                    "result": common._jsonable(r)})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    if {"job", "overhead", "plan"} <= set(res):
        ov = res["overhead"]
        res["model"] = large_scene.model(res["job"], ov, res["plan"],
                                         driver_s_per_unit=ov["wall_s"] / ov["tasks"])
    w, h = p.large_job_wh
    out = [f"`benchmarks/large_scene.py` on synthetic tiled scenes "
           f"(`pipeline.synthetic.make_tiled_scene`: sites of 20 views 25 m apart, {w}x{h} px, "
           f"300 sparse points per site), preset `fast`, local mode with 2 CPUs; each command in "
           f"a fresh process, one run each (load average {load0[0]:.1f} before, {load1[0]:.1f} "
           f"after), so the seconds follow the machine's load; memory and counts do not. The "
           f"multi-node speed-up is measured in section 4 (`large_scene.py nodes` is not run here).\n"]
    for key, args in large_scene_commands(p):
        cmd = f"`large_scene.py {' '.join(args)}`"
        if key in failed:
            out.append(f"{cmd}: **failed**: `{failed[key].splitlines()[0][:300]}`\n")
        else:
            out.append(LARGE_FORMATTERS[key](cmd, res, ctx))
    if not p.large_job_views:
        out.append(f"The end-to-end job and the node model built from it are not run in mode "
                   f"`{p.name}`.\n")
    if "model" in res:
        out.append(large_model_text(res["model"], ctx))
    if len(failed) == len(large_scene_commands(p)):
        raise RuntimeError("every large_scene.py command failed; see above")
    return "\n".join(out)


def large_store_text(cmd: str, res: dict, ctx: Context) -> str:
    r = res["store"]
    rows = [["`JobStore.open`", _num(r["open_s"]), ""],
            [f"`read_scene` ({r['views']} cameras)", _num(r["read_scene_s"]), ""],
            ["`completed()` (done views per stage)", _num(r["completed_s"]), _num(r["completed_no_index_s"])],
            ["`inspect_store`", _num(r["inspect_s"]), ""],
            ["`plan_job` (complete tasks marked)", _num(r["plan_s"]), ""]]
    ratio = r["completed_no_index_s"] / max(r["completed_s"], 1e-9)
    ctx.ratios.append((f"large scenes: completed() of {r['views']} views, node by node / done index",
                       f"{ratio:.1f}x"))
    return (f"Store of {r['views']} views ({cmd}; {r['map_hw'][1]}x{r['map_hw'][0]} maps, "
            f"{r['sources']} sources, one stage; best of 3 calls, seconds):\n\n"
            + table(["query", "done index [s]", "node by node [s]"], rows)
            + f"\n\nPer view and stage: {r['files_per_view_stage']} files, "
            f"{r['logical_bytes_per_view_stage'] / 1024:.0f} KiB of data, "
            f"{r['bytes_per_view_stage'] / 1024:.0f} KiB on disk; `write_maps` "
            f"{r['write_maps_ms_per_view']:.1f} ms per view; the store {r['store_files']} files, "
            f"{r['store_bytes'] / MIB:.1f} MiB on disk.\n")


def large_job_text(cmd: str, res: dict, ctx: Context) -> str:
    r, ov = res["job"], res["overhead"]
    st, fu = r["costs"]["stages"], r["costs"]["fusion"]
    units = r["ray_units"] or r["tasks"]
    work = sum(c["sum_s"] for c in st.values()) + fu["sum_s"]
    share = units * ov["cpu_s_per_task"] / max(units * ov["cpu_s_per_task"] + work, 1e-9)
    ctx.ratios.append(("large scenes: Ray's per-unit cost / (that + task work) of the job",
                       f"{100 * share:.1f} %"))
    rows = [["wall", f"{r['wall_s']:.1f} s ({1e3 * r['s_per_view']:.0f} ms/view), import "
             f"{r['timings'].get('import', 0):.1f} s"],
            ["driver peak RSS", _mb(r["driver_peak_rss"] / MIB)],
            ["largest Ray worker RSS", _mb(r["worker_peak_rss"] / MIB)],
            ["store", f"{r['store_bytes'] / MIB:.1f} MiB on disk, {r['bytes_per_view'] / 1024:.0f} "
             f"KiB/view, {r['store_files']} files"],
            ["tasks", f"{r['tasks']} in {units} Ray units, window {r['window']}"],
            ["work per task", ", ".join(f"stage{k} {1e3 * c['mean_s']:.1f} ms" for k, c in sorted(st.items()))
             + f", fusion part {1e3 * fu['mean_s']:.1f} ms ({fu['n']} parts)"],
            ["fused points", r["fused_points"]],
            ["Ray overhead", f"{1e3 * ov['cpu_s_per_task']:.1f} ms CPU per task ({ov['tasks']} no-op "
             f"tasks with a stage task's arguments); {100 * share:.1f} % of the job's CPU time"]]
    return (f"Job of {r['views']} views end to end ({cmd}: `patchflow run` in a subprocess, "
            f"{r['size'][0]}x{r['size'][1]} px):\n\n" + table(["", ""], rows) + "\n")


def large_plan_text(cmd: str, res: dict, ctx: Context) -> str:
    r = res["plan"]
    return (f"Driver of a {r['views']}-view job ({cmd}: import and plan, no task run): import "
            f"{r['import_s']:.1f} s ({1e3 * r['import_s_per_view']:.1f} ms/view, serial in the "
            f"driver), plan + units {r['plan_s']:.2f} s; {r['tasks']} tasks in {r['units']} Ray "
            f"units with batching ({r['units_unbatched']} without), critical path "
            f"{r['critical_path_tasks']} tasks; driver peak RSS {_mb(r['driver_peak_rss'] / MIB)} "
            f"(imports and scene included).\n")


def large_select_text(cmd: str, res: dict, ctx: Context) -> str:
    r = res["select"]
    return (f"View selection with long tracks ({cmd}: `read_scene` in a fresh process, "
            f"{r['views']} views in sites of {r['views_per_tile']}, {r['points']} sparse points, "
            f"tracks of {r['track_mean']:.0f} views on average and {r['track_max']} at most, "
            f"{r['observation_pairs'] / 1e6:.2f} M observation pairs): {r['read_scene_s']:.2f} s, "
            f"peak RSS {_mb(r['peak_rss'] / MIB)} ({_mb(r['rss_after_imports'] / MIB)} after the "
            f"imports).\n")


LARGE_FORMATTERS: dict[str, Callable[[str, dict, Context], str]] = {
    "store": large_store_text, "job": large_job_text, "plan": large_plan_text, "select": large_select_text,
}


def large_model_text(m: dict, ctx: Context) -> str:
    """The node model's table and plot (large_scene.model: measured per-task costs, the plan)."""
    rows = [[r["nodes"], _num(r["wall_s"], 1), f"{100 * r['efficiency']:.0f} %", _num(r["graph_s"], 1),
             f"{100 * r['graph_efficiency']:.0f} %"] for r in m["rows"]]
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    nodes = [r["nodes"] for r in m["rows"]]
    ax.plot(nodes, [100 * r["efficiency"] for r in m["rows"]], "o-", label="whole job")
    ax.plot(nodes, [100 * r["graph_efficiency"] for r in m["rows"]], "s--", label="task graph")
    ax.set_xscale("log")
    ax.set_xlabel(f"nodes ({m['cpus_per_node']} CPUs each)")
    ax.set_ylabel("predicted efficiency [%]")
    ax.set_title(f"Model: {m['views']}-view job")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    path = _save_figure(fig, ctx, "large_scene_model.png")
    return (f"Model for more nodes (`large_scene.model`, from the job's per-task costs, Ray's "
            f"per-unit cost and the {m['views']}-view plan; {m['cpus_per_node']} CPUs per node): "
            f"T(N) = import + max(W / (N c), ceil(U / (N c)) W / U, L, U d) + PLY with W = "
            f"{m['work_cpu_s']:.0f} CPU s of task work and Ray cost, U = {m['units']} units, "
            f"L = {m['critical_path_s']:.2f} s critical path, d = {1e3 * m['driver_s_per_unit']:.1f} "
            f"ms driver time per unit, import {m['import_s']:.1f} s serial; store bandwidth and "
            f"scheduler latency assumed not to saturate.\n\n"
            + table(["nodes", "predicted s", "efficiency (job)", "task graph s", "efficiency (graph)"], rows)
            + f"\n\n![large-scene model]({ctx.rel(path)})\n")


def _stage_times(summary: dict) -> str:
    t = summary.get("timings", {}) if isinstance(summary, dict) else {}
    keys = [k for k in t if k not in ("total",)]
    return ", ".join(f"{k} {t[k]:.1f}" for k in keys)


def section_method(ctx: Context) -> str:
    p = ctx.profile
    out = [
        f"Mode `{p.name}`: {p.repeats} timed run(s) per configuration after {p.warmup} warm-up "
        f"run(s) (section 4: one warm-up job per cluster shape); figures are the median with "
        f"[min-max]. Configurations are measured "
        + {"process": "each in a fresh Python process",
           "section": "one section per Python process, configurations run round-robin "
           "(round k runs each once, so load changes hit all alike) with the peak RSS reset "
           "(/proc/self/clear_refs) before each call",
           "inline": "inside the report process, round-robin, with the peak RSS reset "
           "(/proc/self/clear_refs) before each call"}[p.isolate]
        + "; glibc serves allocations of 128 KiB and more by mmap (fixed M_MMAP_THRESHOLD) so "
        "the resident size follows live memory; peak memory is VmHWM of that process (it "
        "includes the Python/torch runtime, "
        "given as baseline below), or torch's CUDA allocator peak on a GPU. Quality figures "
        "(section 1) are deterministic (seeded) single runs. Ratios are between figures "
        "measured in this same report run.",
        "",
    ]
    if ctx.ratios:
        out.append(table(["ratio", "value"], [[a, b] for a, b in ctx.ratios]))
        out.append("")
    rows = []
    for r in ctx.runner.runs:
        t = r.get("timing", {})
        vals = ", ".join(f"{v:.2f}" for v in t.get("values", []))
        warm = ", ".join(f"{v:.2f}" for v in t.get("warmup", []))
        if not r.get("ok"):
            rows.append([r["section"], r["label"], "failed", "", "", ""])
            continue
        rows.append([r["section"], r["label"], vals or "n/a", warm or "-",
                     _mb(r.get("cuda_peak_mb") if r.get("cuda_peak_mb") is not None else r.get("peak_rss_mb")),
                     _mb(r.get("baseline_rss_mb"))])
    out.append("Every measured configuration (seconds per call of the whole measured unit):\n")
    out.append(table(["section", "configuration", "timed runs [s]", "warm-up [s]", "peak memory",
                      "baseline RSS"], rows))
    if ctx.notes:
        out.append("\nNotes: " + "; ".join(ctx.notes))
    return "\n".join(out)


SECTIONS: dict[int, Callable[[Context], str]] = {
    1: section_quality,
    2: section_ablations,
    3: section_size,
    4: section_scaling,
    5: section_large,
    METHOD_SECTION: section_method,
}


# ============================================================================ main
def build_report(profile: Profile, root: Path, out: Path, sections: list[int] | None = None,
                 device: str | None = None, log: Callable[[str], None] = print) -> Path:
    """Run the sections and write out/REPORT.md, out/report.json and out/figures/*.png."""
    out.mkdir(parents=True, exist_ok=True)
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    if device is None:
        try:
            import torch

            device = "cuda" if torch.cuda.is_available() else "cpu"
        except Exception:  # noqa: BLE001
            device = "cpu"
    info = common.machine_info()
    learned_ok, learned_err = learned_available()
    base_pm = {**profile.options, "scorer": "learned" if learned_ok else "ncc",
               "geometric_consistency": True, "adaptive_sampling_k": 8, "fused_kernel": "auto"}
    runner = Runner(profile, device, log)
    ctx = Context(profile, root, out, figures, device, runner, base_pm, learned_ok, learned_err, log)
    chosen = sorted(sections or SECTIONS)
    bodies: dict[int, str] = {}
    times: dict[int, float] = {}
    t_all = time.perf_counter()
    for k in chosen:
        if k == METHOD_SECTION:
            continue
        log(f"section {SECTION_TITLES[k]}")
        t0 = time.perf_counter()
        try:
            bodies[k] = SECTIONS[k](ctx)
        except Exception as e:  # noqa: BLE001 - a failing section is reported, not fatal
            tb = traceback.format_exc()
            log(f"  section {k} failed: {type(e).__name__}: {e}")
            bodies[k] = (f"**This section failed:** `{type(e).__name__}: {str(e)[:300]}`\n\n"
                         f"```\n{tb[-2500:]}\n```")
        times[k] = time.perf_counter() - t0
    if METHOD_SECTION in chosen:
        t0 = time.perf_counter()
        try:
            bodies[METHOD_SECTION] = section_method(ctx)
        except Exception as e:  # noqa: BLE001
            bodies[METHOD_SECTION] = f"**This section failed:** `{type(e).__name__}: {e}`"
        times[METHOD_SECTION] = time.perf_counter() - t0
    total = time.perf_counter() - t_all
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    head = [
        "# patchflow benchmark report",
        "",
        f"Generated {now} by `benchmarks/report.py{'' if profile.name == 'full' else ' --' + profile.name}` "
        f"in {total:.0f} s (device `{device}`), scenes from `{portable_path(root)}`.",
        "",
        "## Machine",
        "",
        common.machine_header(info),
        "",
        f"Base options (every row unless it says otherwise): {_opts_text(base_pm)}."
        + ("" if learned_ok else f" The learned scorer is unavailable here ({learned_err[:160]}), "
           "so the baseline uses the ncc scorer."),
        "",
    ]
    body = []
    for k in chosen:
        body += [f"## {SECTION_TITLES[k]}", "", bodies[k], "",
                 f"_Section time: {times.get(k, 0):.0f} s._", ""]
    path = out / "REPORT.md"
    path.write_text(portable_paths("\n".join(head + body)))
    # paths inside the raw runs (stores of section 4, tracebacks) are made relative the same way
    (out / "report.json").write_text(portable_paths(json.dumps(common._jsonable({
        "profile": dataclasses.asdict(profile), "machine": info, "device": device,
        "base_options": base_pm, "runs": runner.runs, "ratios": ctx.ratios,
        "section_seconds": times, "total_seconds": total,
    }), indent=1)))
    log(f"wrote {path} ({total:.0f} s)")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true",
                      help="reduced sizes, frames and iterations (< 10 min on 2 cores)")
    mode.add_argument("--tiny", action="store_true",
                      help="single runs on tiny images (for tests on synthetic scenes)")
    ap.add_argument("--scene-root", default=None,
                    help="folder with hololens_000_dev, dtu_scan24, strecha_fountain_p11 "
                    "(default: $PATCHFLOW_SHARED_DATA or ../shared/data)")
    ap.add_argument("--out", default=str(REPO / "benchmarks"),
                    help="output folder for REPORT.md, report.json and figures/ (default: benchmarks/)")
    ap.add_argument("--sections", default=",".join(map(str, SECTIONS)),
                    help="comma-separated section numbers (default: all, 1-6)")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per configuration")
    ap.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    args = ap.parse_args(argv)
    profile = PROFILES["quick" if args.quick else "tiny" if args.tiny else "full"]
    if args.repeats is not None:
        profile = dataclasses.replace(profile, repeats=max(1, args.repeats))
    root = shared_data_root(args.scene_root)
    if not root.is_dir():
        print(f"error: scene root {root} does not exist (use --scene-root or PATCHFLOW_SHARED_DATA)",
              file=sys.stderr)
        return 2
    try:
        sections = [int(s) for s in args.sections.split(",") if s.strip()]
    except ValueError:
        print(f"error: --sections must be numbers 1-{max(SECTIONS)}, got {args.sections!r}",
              file=sys.stderr)
        return 2
    if not sections or any(s not in SECTIONS for s in sections):
        print(f"error: --sections must be numbers 1-{max(SECTIONS)}, got {args.sections!r}",
              file=sys.stderr)
        return 2
    build_report(profile, root, Path(args.out).resolve(), sections, args.device,
                 log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
