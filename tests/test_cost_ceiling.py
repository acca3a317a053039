"""benchmarks/cost_ceiling.py's sensor-depth planes: the normals of a known plane, facing the
camera, and the engine's plane where the sensor has none."""
from __future__ import annotations

import numpy as np

from tests.benchmark_modules import load_benchmark


def _load():
    return load_benchmark("cost_ceiling")


def test_sensor_planes_recover_a_slanted_plane():
    mod = _load()
    H, W = 60, 80
    K = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])
    n_true = np.array([0.4, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)  # plane n . X = c, facing the camera (n_z < 0)
    c = n_true @ np.array([0, 0, 2.5])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)])
    depth = c / np.tensordot(n_true, rays, axes=1)  # z along each ray
    gt = depth.astype(np.float32).copy()
    gt[10:14, 20:24] = 0  # invalid sensor pixels take the fallback plane
    fallback_d = np.full((H, W), 7.0, np.float32)
    fallback_n = np.zeros((3, H, W), np.float32)
    fallback_n[2] = -1.0
    d, n = mod.sensor_planes(gt, fallback_d, fallback_n, K)
    assert d.shape == (H, W) and n.shape == (3, H, W)
    assert np.all(d[10:14, 20:24] == 7.0)
    assert np.allclose(d[gt > 0], gt[gt > 0])
    assert np.all(n[:, 10:14, 20:24] == fallback_n[:, 10:14, 20:24])
    inner = np.zeros((H, W), bool)
    inner[3:-3, 3:-3] = True
    inner[5:19, 15:29] = False  # away from the hole and the borders
    cos = np.einsum("chw,c->hw", n, n_true)[inner]
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0
    assert np.allclose(np.linalg.norm(n, axis=0), 1.0, atol=1e-4)
    assert np.all(np.einsum("chw,chw->hw", n, rays) < 0)  # every normal faces the camera
