"""Masks and regions of interest (service/job/masks.py, pipeline/masking.py, pipeline/roi.py) on the
synthetic demo scene, whose geometry is exact: masked pixels and points outside the ROI give no
points, masked pixels get no depth, the reconstructed area (and so the time) shrinks, missing
masks are a clear error. The steps run directly on a real Zarr store (no Ray needed)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from patchflow.pipeline.masking import stage_mask
from patchflow.pipeline.roi import RoiBox, RoiOptions, box_from_points, clip_depth_ranges, ray_box_mask, resolve_roi
from patchflow.pipeline.synthetic import make_scene
from patchflow.service.job import steps
from patchflow.service.job.fusion_step import fusion_step
from patchflow.service.job.plan import job_plan
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.spec import spec_from_dict
from patchflow.storage.store import JobStore

REPO = Path(__file__).resolve().parents[1]
SPHERE = 5  # index of the sphere in the demo layout (pipeline/synthetic.py `_layout_demo`)
SPHERE_C = np.array([0.05, -0.2, 0.32])
SPHERE_R = 0.32


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from patchflow.service.scenes.demo import write_colmap_scene

    root = tmp_path_factory.mktemp("masks")
    scene = make_scene("demo", num_views=6, height=96, width=128, seed=0)
    write_colmap_scene(scene, root / "scene")
    masks = root / "masks"
    masks.mkdir()
    W = scene.hw[1]
    for name, pid in zip(scene.names, scene.primitive_id):
        m = np.full(pid.shape, 255, np.uint8)
        m[pid == SPHERE] = 0  # the sphere is masked in every view
        m[:, : W // 2] = 0  # and the left half of every image
        cv2.imwrite(str(masks / f"{name}.png"), m)  # COLMAP's <image name>.png
    return scene, root


def job(root: Path, store: str, **over):
    d = {
        "name": "m",
        "scene": {"type": "colmap", "path": str(root / "scene")},
        "num_source_views": 3,
        "max_image_size_px": 128,
        "patchmatch": {"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [2, 1, 1], "scorer": "ncc", "fused_kernel": "off"},
        "fusion": {"min_consistent_views": 1},
        "output": {"store": str(root / store)},
    }
    d.update(over)
    return spec_from_dict(d, source="<test>")


def run_steps(spec) -> tuple[JobStore, dict]:
    """import, every stage task, fusion in groups of 4 (what the DAG runs), in this process."""
    store = JobStore.create(spec.output.store, spec.model_dump_json())
    steps.import_step(spec, store)
    meta = store.read_scene()
    computed = total = unmasked = 0
    for k, views in enumerate(job_plan(spec, meta).stage_views):
        for v in views:
            steps.stage_step(spec, store, k, v)
            rec = store.marker("maps", k, v)
            h, w = store.read_maps(k, v).depth.shape
            total += h * w
            computed += rec.get("pixels_computed", h * w)
            unmasked += rec.get("pixels_unmasked", h * w)
    refs = list(meta.ref_views)
    for p, i in enumerate(range(0, len(refs), 4)):
        fusion_step(spec, store, refs[i:i + 4], p)
    return store, {"computed_px": computed, "total_px": total, "unmasked_px": unmasked}


def fused_points(store: JobStore) -> np.ndarray:
    return np.concatenate([p for p, _, _ in store.iter_fused()]).astype(np.float64)


def on_sphere(points: np.ndarray, scene=None, tol: float = 0.015) -> np.ndarray:
    """(P,) bool: points lying on the sphere's exact surface: within tol of it radially and, in
    some view, on the ray-cast sphere pixel at the same depth (exact ray casting)."""
    from patchflow.pipeline.synthetic import cast_rays

    scene = scene or make_scene("demo", num_views=6, height=96, width=128, seed=0)
    near = np.abs(np.linalg.norm(points - SPHERE_C, axis=1) - SPHERE_R) < tol
    hit = np.zeros(len(points), bool)
    H, W = scene.hw
    for i in range(scene.num_views):
        T = scene.cam_T_world[i]
        x = points @ T[:3, :3].T + T[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (x @ scene.K[i].T)[:, :2] / x[:, 2:3]
        ok = (x[:, 2] > 0) & np.all(np.isfinite(uv), axis=1)
        d, _, pid = cast_rays(scene.primitives, scene.K[i], T, uv[ok])
        hit[ok] |= (pid == SPHERE) & (np.abs(d - x[ok, 2]) < tol)
    return near & hit


@pytest.fixture(scope="module")
def baseline(demo):
    scene, root = demo
    return run_steps(job(root, "plain.zarr"))


def test_masked_pixels_get_no_depth_and_no_points_and_less_work(demo, baseline):
    scene, root = demo
    plain, plain_work = baseline
    assert on_sphere(fused_points(plain), scene).sum() > 5  # without masks the sphere is reconstructed
    spec = job(root, "masked.zarr", masks={"path": str(root / "masks")})
    store, work = run_steps(spec)
    meta = store.read_scene()
    for v in range(meta.num_views):
        m = store.read_mask(v)
        assert m is not None and m.shape == tuple(meta.sizes[v])
        assert not m[:, :64].any() and not m[scene.primitive_id[v] == SPHERE].any()
        for k in range(3):
            d = store.read_maps(k, v).depth.numpy()
            h, w = d.shape
            sm = stage_mask(m, (h, w)).numpy()  # the mask at this stage's resolution
            assert (d[~sm] == 0).all() and (d[sm] > 0).mean() > 0.99, (k, v)
            assert (d[:, : w // 2] == 0).all()
    pts = fused_points(store)
    assert len(pts) > 500
    assert on_sphere(pts, scene).sum() == 0  # masked in every view: no point on the sphere
    # work: the masked left half is cropped away, about half of the pixels are computed
    assert work["computed_px"] < 0.65 * plain_work["computed_px"], (work, plain_work)


def test_missing_masks_are_an_error_naming_the_image_or_unmasked(demo, tmp_path):
    scene, root = demo
    masks = tmp_path / "some_masks"
    masks.mkdir()
    for name in scene.names[1:]:
        (masks / f"{name}.png").write_bytes((root / "masks" / f"{name}.png").read_bytes())
    spec = job(root, "x.zarr", masks={"path": str(masks)}, output={"store": str(tmp_path / "x.zarr")})
    store = JobStore.create(spec.output.store, spec.model_dump_json())
    with pytest.raises(PatchflowInputError, match=scene.names[0]) as err:
        steps.import_step(spec, store)
    assert err.value.field == "masks.path" and "missing_masks: unmasked" in str(err.value)
    assert not store.scene_done()  # nothing was written
    spec = job(root, "y.zarr", masks={"path": str(masks), "missing_masks": "unmasked"},
               output={"store": str(tmp_path / "y.zarr")})
    store = JobStore.create(spec.output.store, spec.model_dump_json())
    steps.import_step(spec, store)
    assert store.read_mask(0).all() and not store.read_mask(1).all()
    # a mask of the wrong size names its file
    bad = tmp_path / "bad_masks"
    bad.mkdir()
    for name in scene.names:
        cv2.imwrite(str(bad / f"{name}.png"), np.zeros((10, 10), np.uint8))
    spec = job(root, "z.zarr", masks={"path": str(bad)}, output={"store": str(tmp_path / "z.zarr")})
    with pytest.raises(PatchflowInputError, match="mask is 10x10 but its image is 128x96") as err:
        steps.import_step(spec, JobStore.create(spec.output.store, spec.model_dump_json()))
    assert scene.names[0] in str(err.value)
    # a missing folder
    spec = job(root, "w.zarr", masks={"path": str(tmp_path / "nope")}, output={"store": str(tmp_path / "w.zarr")})
    with pytest.raises(PatchflowInputError, match="mask folder does not exist"):
        steps.import_step(spec, JobStore.create(spec.output.store, spec.model_dump_json()))


# Objects in front of the back wall, above the ground: the wall, most of the ground and the
# wall panel are outside.
BOX = {"min_xyz": [-1.2, -0.8, 0.05], "max_xyz": [1.4, 1.3, 1.2]}


def test_roi_box_drops_outside_points_clips_ranges_and_skips_pixels(demo, baseline):
    scene, root = demo
    plain, plain_work = baseline
    box = RoiBox(np.array([0.1, 0.25, 0.625]), np.array([1.3, 1.05, 0.575]), np.eye(3))
    outside_before = ~box.contains(fused_points(plain))
    assert outside_before.mean() > 0.3  # the wall and the ground are a large part of the cloud
    spec = job(root, "roi.zarr", roi=BOX)
    store, work = run_steps(spec)
    pts = fused_points(store)
    assert len(pts) > 500 and box.contains(pts).all()
    meta, meta0 = store.read_scene(), plain.read_scene()
    assert (meta.depth_ranges[:, 0] >= meta0.depth_ranges[:, 0] - 1e-9).all()
    assert (meta.depth_ranges[:, 1] <= meta0.depth_ranges[:, 1] + 1e-9).all()
    assert (meta.depth_ranges[:, 1] - meta.depth_ranges[:, 0] < meta0.depth_ranges[:, 1] - meta0.depth_ranges[:, 0]).any()
    # pixels whose ray misses the box get no depth; only the crop to their bounding box saves
    # time, and the box covers most of these wide views (the temple's ROI crops far more)
    assert work["unmasked_px"] < 0.85 * work["total_px"] and work["computed_px"] <= work["total_px"], work
    r = subprocess.run([sys.executable, "-m", "patchflow", "inspect", str(store.path)], capture_output=True,
                       text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "roi       box: axis-aligned box" in r.stdout and "world bounds (-1.2, -0.8, 0.05) .. (1.4, 1.3, 1.2)" in r.stdout


def test_roi_auto_is_a_robust_percentile_box_of_the_sparse_points():
    rng = np.random.default_rng(0)
    inlier = rng.uniform([-1, -2, 0], [1, 2, 0.5], size=(2000, 3))
    stray = np.array([[50.0, 0, 0], [0, -80.0, 0], [0, 0, 99.0]])
    box = box_from_points(np.vstack([inlier, stray]), percentile=2.0, margin=0.1)
    lo, hi = box.corners().min(axis=0), box.corners().max(axis=0)
    assert np.all(lo < [-0.9, -1.8, 0.04]) and np.all(lo > [-1.3, -2.6, -0.1])
    assert np.all(hi > [0.9, 1.8, 0.45]) and np.all(hi < [1.3, 2.6, 0.6])  # strays ignored
    with pytest.raises(ValueError, match="sparse points"):
        resolve_roi(RoiOptions(type="auto"), None)
    spec = {"name": "a", "scene": {"type": "colmap", "path": "/x"}, "output": {"store": "/x.zarr"}}
    assert spec_from_dict({**spec, "roi": "auto"}).roi.type == "auto"
    with pytest.raises(PatchflowInputError) as err:
        spec_from_dict({**spec, "roi": {"min_xyz": [0, 0, 0], "max_xyz": [1, -1, 1]}})
    assert err.value.field == "roi"
    with pytest.raises(PatchflowInputError):
        spec_from_dict({**spec, "roi": {"center_xyz": [0, 0, 0], "half_extent_xyz": [1, 1, 1],
                                        "box_R_world": [[1, 0, 0], [0, 1, 0], [0, 1, 1]]}})


def test_roi_geometry_oriented_box_ray_mask_and_depth_clip():
    c = np.cos(np.pi / 4)
    R = np.array([[c, c, 0], [-c, c, 0], [0, 0, 1]])  # box axes rotated 45 degrees about z
    box = resolve_roi(RoiOptions(type="oriented", center_xyz=(0, 0, 5), half_extent_xyz=(1, 1, 1),
                                 box_R_world=tuple(map(tuple, R))), None)
    assert box.contains(np.array([[1.3, 0, 5]])).all()  # inside along the diagonal
    assert not box.contains(np.array([[1.0, 1.0, 5]])).any()
    # a camera at the origin looking along +z: the box's image is a centred diamond
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    m = ray_box_mask(box, K, np.eye(4), (101, 101))
    assert m[50, 50] and not m[0, 0] and not m[50, 0]
    # pixels at the diamond's tips are inside (x = 1.41 at depth 4 -> u = 50 + 100 * 1.41 / 4)
    assert m[50, 50 + 34] and not m[50, 50 + 40]
    r = clip_depth_ranges(box, np.eye(4)[None], np.array([[0.5, 100.0]]))
    np.testing.assert_allclose(r[0], [4.0, 6.0], atol=1e-9)
    r = clip_depth_ranges(box, np.eye(4)[None], np.array([[0.5, 4.5]]))
    np.testing.assert_allclose(r[0], [4.0, 4.5], atol=1e-9)
