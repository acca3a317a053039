"""One timed reconstruction of one reference view, shared by benchmarks/engine_speed.py and
benchmarks/gpu_check.py: the learned features of every image (learned scorer), then every stage
of `opts` with the previous stage's maps as the reference's and (geometric consistency) as each
source's, the way engine_speed has always timed a view. Imports patchflow.pipeline only (no
service/, Ray or Zarr), so it runs on a bare device machine too.
"""
from __future__ import annotations

import time


def time_view(opts, model, images: dict, K, T, depth_range: tuple[float, float], ref: int, srcs: list[int],
              device: str = "cpu") -> dict:
    """Wall and process CPU seconds of view `ref` with sources `srcs` (features and all stages).

    images: view -> (H, W, 3) uint8 RGB; K, T: indexable by view ((3, 3) intrinsics, (4, 4)
    world-to-camera). On CUDA the device is synchronised around each timed part.
    Returns seconds_per_view, cpu_seconds_per_view, feature_seconds and stage_seconds (per stage).
    """
    import torch

    from patchflow.pipeline.camera import nearest_network_scale
    from patchflow.pipeline.context import make_view_tensors
    from patchflow.pipeline.patchmatch import run_stage
    from patchflow.pipeline.types import StageProblem

    def sync():
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()

    feats = {}
    sync()
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    if opts.scorer == "learned":
        with torch.no_grad():
            for v, im in images.items():
                x = torch.from_numpy(im).to(device).permute(2, 0, 1).float()[None] / 255
                f, c = model.extract(x)
                feats[v] = ([a[0] for a in f], [a[0] for a in c])
        sync()
    t_feat = time.perf_counter() - t0
    prev = None
    stage_s = []
    for stage, scale in enumerate(opts.scales):
        si = nearest_network_scale(scale) if opts.scorer == "learned" else None  # as reconstruct_views

        def vt(v):
            f = c = None
            if si is not None:
                f, c = feats[v][0][si], feats[v][1][si]
            return make_view_tensors(images[v], K[v], T[v], scale, f, c, device)

        ts = time.perf_counter()
        pb = StageProblem(
            stage=stage, ref=vt(ref), sources=[vt(v) for v in srcs], depth_range=depth_range, prev_ref=prev,
            prev_sources=[prev] * len(srcs) if (prev is not None and opts.geometric_consistency) else None,
        )
        prev = run_stage(opts, pb, model)
        sync()
        stage_s.append(time.perf_counter() - ts)
    return {"seconds_per_view": time.perf_counter() - t0, "cpu_seconds_per_view": time.process_time() - cpu0,
            "feature_seconds": t_feat, "stage_seconds": stage_s}


def best_of(runs: list[dict]) -> dict:
    """The fastest of several `time_view`-like results, with the median wall time and the count."""
    best = min(runs, key=lambda r: r["seconds_per_view"])
    walls = sorted(r["seconds_per_view"] for r in runs)
    return {**best, "median_seconds_per_view": walls[len(walls) // 2], "runs": len(runs)}
