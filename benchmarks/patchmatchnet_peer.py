"""PatchmatchNet as a peer in the same run: its code and pretrained weights are imported from
`../shared/peers/PatchmatchNet` (MIT; never copied into this project), with the settings of
its own eval.py (interval scales 0.005/0.0125/0.025, ranges 6/4/2, iterations 1/2/2, samples
8/8/16, propagation 0/8/16, evaluation 9/9/9).

`load()` builds the network once; `depth(...)` runs one reference view with its sources and
returns the refined depth at the image size. Used by benchmarks/engine_speed.py (scorer
`patchmatchnet`: per-view time and peak memory next to ours, one subprocess per configuration)
and benchmarks/depth_quality.py (config `patchmatchnet`: its depth on the same frames, sources
and depth ranges). Both skip it with a clear message where the peer folder is absent.

Usage (alone, one view of hololens_000_dev): .venv/bin/python benchmarks/patchmatchnet_peer.py
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PEER = Path(os.environ.get("PATCHFLOW_PEERS", REPO.parent / "shared" / "peers")) / "PatchmatchNet"
CHECKPOINT = PEER / "checkpoints" / "params_000007.ckpt"
EVAL_SETTINGS = dict(  # PatchmatchNet eval.py defaults
    patchmatch_interval_scale=[0.005, 0.0125, 0.025], propagation_range=[6, 4, 2],
    patchmatch_iteration=[1, 2, 2], patchmatch_num_sample=[8, 8, 16],
    propagate_neighbors=[0, 8, 16], evaluate_neighbors=[9, 9, 9],
)


def unavailable_reason() -> str | None:
    """Why the peer cannot run here (None when it can)."""
    if not (PEER / "models" / "net.py").is_file():
        return f"PatchmatchNet code not found at {PEER} (set PATCHFLOW_PEERS)"
    if not CHECKPOINT.is_file():
        return f"PatchmatchNet weights not found at {CHECKPOINT}"
    return None


def load():
    """The pretrained PatchmatchNet in eval mode on the CPU."""
    import torch

    reason = unavailable_reason()
    if reason:
        raise FileNotFoundError(reason)
    if str(PEER) not in sys.path:
        sys.path.insert(0, str(PEER))
    from models.net import PatchmatchNet  # noqa: PLC0415 - the peer's own package

    net = PatchmatchNet(**EVAL_SETTINGS)
    state = torch.load(CHECKPOINT, map_location="cpu", weights_only=False)["model"]
    # its checkpoint was saved from nn.DataParallel: keys start with "module."
    net.load_state_dict({k.removeprefix("module."): v for k, v in state.items()}, strict=False)
    return net.eval()


def depth(net, images: list[np.ndarray], K: list[np.ndarray], cam_T_world: list[np.ndarray],
          depth_range: tuple[float, float]) -> np.ndarray:
    """Refined depth (H, W) float32 of images[0] with sources images[1:].

    images (H, W, 3) uint8 RGB, K (3, 3) with (0, 0) pixel centres at the image size,
    cam_T_world (4, 4) world-to-camera, depth_range (min, max) in scene units.
    """
    import torch

    with torch.no_grad():
        imgs = [torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).float()[None] / 255.0 for im in images]
        intr = torch.from_numpy(np.stack(K).astype(np.float32))[None]
        extr = torch.from_numpy(np.stack(cam_T_world).astype(np.float32))[None]
        dmin = torch.tensor([depth_range[0]], dtype=torch.float32)
        dmax = torch.tensor([depth_range[1]], dtype=torch.float32)
        d, _, _ = net(imgs, intr, extr, dmin, dmax)
    return d[0, 0].numpy()


def main() -> int:
    sys.path.insert(0, str(REPO / "benchmarks"))
    import cv2
    from depth_quality import depth_range, read_colmap

    scene = REPO.parent / "shared" / "data" / "hololens_000_dev"
    names, K, T, sparse, size = read_colmap(scene)
    index = {n: i for i, n in enumerate(names)}
    views = [index[f"{84 + d:05d}.png"] for d in (0, -1, -2, -3, 1)]
    imgs = [cv2.cvtColor(cv2.imread(str(scene / "images" / names[v])), cv2.COLOR_BGR2RGB) for v in views]
    net = load()
    t = time.perf_counter()
    d = depth(net, imgs, [K[v] for v in views], [T[v] for v in views], depth_range(sparse[views[0]]))
    print(f"PatchmatchNet {d.shape} in {time.perf_counter() - t:.2f} s, median depth {np.median(d):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
