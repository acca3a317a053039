"""benchmarks/real_scenes.py's sparse-point agreement: a depth map that is the true depth of the
scene's sparse points at their observed pixels agrees everywhere, one that is 3 % too deep
nowhere within 2 %, and views without maps are left out."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from patchflow.pipeline.types import StageMaps
from patchflow.service.job.importer import import_scene
from patchflow.service.job.spec import spec_hash
from patchflow.storage.store import JobStore
from tests.benchmark_modules import load_benchmark
from tests.scene_builders import colmap_spec, make_colmap_scene, synthetic_rig


def _load():
    return load_benchmark("real_scenes")


def _maps(depth: np.ndarray) -> StageMaps:
    h, w = depth.shape
    normal = torch.zeros(3, h, w)
    normal[2] = -1
    return StageMaps(torch.from_numpy(depth.astype(np.float32)), normal, torch.ones(2, h, w), torch.zeros(h, w))


def test_sparse_agreement_scores_maps_at_the_observed_pixels(tmp_path: Path):
    mod = _load()
    h, w = 24, 32
    root = make_colmap_scene(tmp_path / "scene", n=3, h=h, w=w)
    spec = colmap_spec(root)
    store = JobStore.create(spec.output.store, spec.model_dump_json(), spec_hash(spec))
    meta = import_scene(spec, store)
    assert tuple(meta.sizes[0]) == (h, w)
    K, poses, pts = synthetic_rig(3, h, w)

    def true_depth(v: int) -> tuple[np.ndarray, int, int]:
        """Each observed point's z splatted at its pixel, elsewhere far too deep (the score must
        read only the observations' pixels); also the number of observations in the image and
        of those alone on their pixel (where points share a pixel, the nearest one wins)."""
        d = np.full((h, w), 50.0)
        x = pts @ poses[v][:3, :3].T + poses[v][:3, 3]
        u = np.round(K[0, 0] * x[:, 0] / x[:, 2] + K[0, 2]).astype(int)
        r = np.round(K[1, 1] * x[:, 1] / x[:, 2] + K[1, 2]).astype(int)
        ok = (u >= 0) & (u < w) & (r >= 0) & (r < h)
        order = np.argsort(-x[ok, 2])
        d[r[ok][order], u[ok][order]] = x[ok, 2][order]
        _, counts = np.unique(r[ok] * w + u[ok], return_counts=True)
        return d, int(ok.sum()), int((counts == 1).sum())

    n_obs = n_alone = 0
    for v in (0, 1):
        d, n, alone = true_depth(v)
        store.write_maps(0, v, _maps(d))
        n_obs, n_alone = n_obs + n, n_alone + alone
    exact = mod.sparse_agreement(spec, store, [0, 1, 2], stage=0)  # view 2 has no maps
    assert exact["observations"] == n_obs > 20
    assert exact["within_0.2pct"] >= n_alone / n_obs > 0.5 and exact["median_rel"] < 1e-6

    for v in (0, 1):
        store.write_maps(0, v, _maps(true_depth(v)[0] * 1.03), overwrite=True)
    off = mod.sparse_agreement(spec, store, [0, 1], stage=0)
    assert off["observations"] == exact["observations"]
    assert off["within_2pct"] < 0.1 and abs(off["median_rel"] - 0.03) < 1e-3


def test_spec_for_adapted_weights(tmp_path: Path, shared_data):
    """`--weights F --tag T` gives a learned spec that names the file and its own store, and the
    new scenes resolve to shared-data folders; bad combinations are refused before any run."""
    import pytest

    rs = _load()
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"x")
    for key in ("temple", "dino", "fountain", "dtu24"):
        assert (shared_data / rs.scene_config(key, 4, 200)["dir"]).is_dir(), key
    spec, path = rs.make_spec("dino", rs.scene_config("dino", 4, 200), tmp_path, "none", "learned",
                              weights, "adapted")
    assert spec.name == "dino_learned_adapted" and path.name == "dino_learned_adapted.yaml"
    assert spec.learned_weights == str(weights.resolve()) and spec.patchmatch.scorer == "learned"
    assert Path(spec.output.store).name == "dino_learned_adapted.zarr"
    plain, _ = rs.make_spec("dino", rs.scene_config("dino", 4, 200), tmp_path, "none", "learned")
    assert plain.learned_weights is None and plain.output.store != spec.output.store
    for argv in (["--weights", str(weights), "--tag", "a"],  # scorer ncc
                 ["--scorer", "learned", "--weights", str(weights)],  # no tag
                 ["--scorer", "learned", "--weights", str(tmp_path / "missing.pt"), "--tag", "a"]):
        with pytest.raises(SystemExit):
            rs.main(argv + ["--work", str(tmp_path / "w")])
