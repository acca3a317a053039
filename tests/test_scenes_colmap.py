"""COLMAP models (`service/scenes/colmap.py`): pixel-centre convention and scaling, text and
binary models and the 0/ subfolder, radial distortion undone, fisheye refused with advice."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from patchflow.pipeline.camera import scale_intrinsics
from patchflow.service.errors import PatchflowInputError
from patchflow.service.scenes import load_working_image, read_scene
from tests.conftest import require_scene
from tests.scene_builders import check_meta, colmap_spec, make_colmap_scene, real_spec, synthetic_rig, texture


def test_colmap_pixel_centre_and_scaling(shared_data):
    """cx, cy lose COLMAP's 0.5 and scale with the image (strecha 3072 -> 768)."""
    root = require_scene(shared_data, "strecha_fountain_p11")
    full = read_scene(real_spec(root, "colmap", max_image_size_px=3072)).meta
    fx, fy, cx, cy = 2759.48, 2764.16, 1521.19, 1007.31  # sparse/cameras.txt
    np.testing.assert_allclose(full.K[0], [[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]], atol=1e-9)
    small = read_scene(real_spec(root, "colmap", max_image_size_px=768)).meta
    assert tuple(small.sizes[0]) == (512, 768)
    np.testing.assert_allclose(small.K[0], scale_intrinsics(full.K[0], 0.25, 0.25), atol=1e-12)
    np.testing.assert_allclose(small.K[0, 0, 2], (cx - 0.5 + 0.5) * 0.25 - 0.5)
    np.testing.assert_array_equal(small.cam_T_world, full.cam_T_world)


def test_synthetic_colmap_text_bin_and_subfolder(tmp_path: Path):
    root = make_colmap_scene(tmp_path / "s", n=4)
    meta = read_scene(colmap_spec(root, num_source_views=2)).meta
    check_meta(meta, 4, 1600)
    K, poses, pts = synthetic_rig(4)
    np.testing.assert_allclose(meta.K[0], K, atol=1e-9)
    np.testing.assert_allclose(meta.cam_T_world[1], poses[1], atol=1e-9)
    assert meta.points3d is not None and len(meta.points3d) > 10
    # depth range: 1st/99th percentile of the view's point depths widened by 0.75/1.25
    assert 2.5 < meta.depth_ranges[0, 0] < 3.2 and 7.0 < meta.depth_ranges[0, 1] < 7.7
    # The same model as binary in sparse/0 reads the same.
    import pycolmap

    rec = pycolmap.Reconstruction(str(root / "sparse"))
    shutil.rmtree(root / "sparse")
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    meta2 = read_scene(colmap_spec(root, num_source_views=2)).meta
    np.testing.assert_allclose(meta2.K, meta.K, atol=1e-12)
    np.testing.assert_allclose(meta2.cam_T_world, meta.cam_T_world, atol=1e-12)
    np.testing.assert_array_equal(meta2.pairs, meta.pairs)
    np.testing.assert_allclose(meta2.depth_ranges, meta.depth_ranges, rtol=1e-12)
    np.testing.assert_allclose(meta2.points3d, meta.points3d, atol=1e-12)


def test_distorted_camera_is_undistorted(tmp_path: Path):
    h, w = 48, 64
    f, cx, cy, k1 = 40.0, 31.5, 23.5, -0.25
    root = make_colmap_scene(
        tmp_path / "s", n=3, h=h, w=w, camera_line=f"1 SIMPLE_RADIAL {w} {h} {f} {cx + 0.5} {cy + 0.5} {k1}"
    )
    # Distort an ideal image with the model: distorted pixel -> ideal pixel via undistortPoints.
    ideal = cv2.GaussianBlur(cv2.resize(texture(12, 16, 3), (w, h), interpolation=cv2.INTER_NEAREST), (5, 5), 1.5)
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    dist = np.array([k1, 0, 0, 0])
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, dist, P=K).reshape(h, w, 2).astype(np.float32)
    distorted = cv2.remap(ideal, und[..., 0], und[..., 1], cv2.INTER_LINEAR)
    cv2.imwrite(str(root / "images" / "im00.png"), cv2.cvtColor(distorted, cv2.COLOR_RGB2BGR))
    scene = read_scene(colmap_spec(root))
    np.testing.assert_allclose(scene.meta.K[0], K)
    out = load_working_image(scene, 0).astype(np.float64)
    # Compare where the undistorted image has data (the corners map outside the file).
    dpts = cv2.projectPoints(
        np.concatenate([(pts.reshape(-1, 2) - [cx, cy]) / f, np.ones((h * w, 1))], 1), np.zeros(3), np.zeros(3), K, dist
    )[0].reshape(h, w, 2)
    c = (dpts[..., 0] > 2) & (dpts[..., 0] < w - 3) & (dpts[..., 1] > 2) & (dpts[..., 1] < h - 3)
    assert c.mean() > 0.5
    err_fixed = np.abs(out[c] - ideal[c]).mean()
    err_raw = np.abs(distorted[c].astype(np.float64) - ideal[c]).mean()
    assert err_fixed < 0.2 * err_raw and err_fixed < 6, (err_fixed, err_raw)


def test_fisheye_is_rejected_with_advice(tmp_path: Path):
    root = make_colmap_scene(
        tmp_path / "s", n=3, camera_line="1 OPENCV_FISHEYE 32 24 28 28 16 12 0.1 0 0 0"
    )
    with pytest.raises(PatchflowInputError, match="image_undistorter") as ei:
        read_scene(colmap_spec(root))
    assert "cameras.txt" in str(ei.value)
