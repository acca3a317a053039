"""Synthetic scenes: determinism, shapes, exact geometry, and the COLMAP/MVSNet writers."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from patchflow.pipeline.camera import look_at
from patchflow.pipeline.synthetic import (
    KINDS,
    Primitive,
    cast_depth,
    cast_rays,
    make_scene,
    sample_surface,
    view_pairs,
)
from patchflow.service.scenes.demo import (
    rotmat_to_qvec,
    write_colmap_scene,
    write_demo_job,
    write_depth_png_mm,
    write_mvsnet_scene,
)

H, W = 48, 64


@pytest.fixture(scope="module")
def demo():
    return make_scene("demo", num_views=5, height=H, width=W, seed=0)


def _backproject(scene, i, uv, d):
    x_cam = (np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(scene.K[i]).T) * d[:, None]
    world_T_cam = np.linalg.inv(scene.cam_T_world[i])
    return x_cam @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]


def _project(scene, j, X):
    x = X @ scene.cam_T_world[j, :3, :3].T + scene.cam_T_world[j, :3, 3]
    p = x @ scene.K[j].T
    return p[:, :2] / p[:, 2:3], x[:, 2]


@pytest.mark.parametrize("kind", KINDS)
def test_shapes_dtypes_and_determinism(kind):
    a = make_scene(kind, num_views=3, height=H, width=W, seed=3)
    b = make_scene(kind, num_views=3, height=H, width=W, seed=3)
    assert a.images.shape == (3, H, W, 3) and a.images.dtype == np.uint8
    assert a.K.shape == (3, 3, 3) and a.K.dtype == np.float64
    assert a.cam_T_world.shape == (3, 4, 4) and a.cam_T_world.dtype == np.float64
    assert a.depth.shape == (3, H, W) and a.depth.dtype == np.float32
    assert a.normal.shape == (3, H, W, 3) and a.normal.dtype == np.float32
    assert a.points.ndim == 2 and a.points.shape[1] == 3 and a.points.dtype == np.float32
    assert a.point_normals.shape == a.points.shape
    assert a.depth_ranges.shape == (3, 2)
    assert len(a.obs_ids) == 3 and len(a.obs_uv) == 3
    for name in ("images", "depth", "normal", "points", "sparse_points", "K", "cam_T_world"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    # most pixels see a surface, and the image is textured (not flat)
    assert (a.depth > 0).mean() > 0.8
    assert a.images.reshape(-1, 3).std(axis=0).min() > 10
    # the principal point is the image centre in the (0, 0) convention
    np.testing.assert_allclose(a.K[0, :2, 2], [(W - 1) / 2, (H - 1) / 2])


def test_seeds_differ_for_training_layouts():
    a = make_scene("training", num_views=2, height=H, width=W, seed=0)
    b = make_scene("training", num_views=2, height=H, width=W, seed=1)
    assert not np.array_equal(a.depth, b.depth)
    with pytest.raises(ValueError):
        make_scene("nope")


def test_rotations_are_proper_and_cameras_look_at_scene(demo):
    for T in demo.cam_T_world:
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    # centre pixel depth is positive in every view
    assert (demo.depth[:, H // 2, W // 2] > 0).all()


def test_look_at_axes_and_looking_along_up():
    T = look_at([0, -4.0, 1.0], [0, 0, 1.0])  # on -y, level, world up +z
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [0, -4.0, 1.0] + T[:3, 3], 0, atol=1e-12)  # centre -> origin
    down = look_at([1.0, 2.0, 5.0], [1.0, 2.0, 0.0])  # straight down along -up: any x axis
    R = down[:3, :3]
    assert np.isfinite(down).all()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[2], [0, 0, -1.0], atol=1e-12)
    np.testing.assert_allclose(down[:3, :3] @ [1.0, 2.0, 0.0] + down[:3, 3], [0, 0, 5.0], atol=1e-12)


def test_depth_reprojects_consistently_between_views(demo):
    """A pixel of view i at its exact depth lands in view j on the surface j sees there."""
    vv, uu = np.mgrid[0:H, 0:W]
    uv = np.c_[uu.ravel(), vv.ravel()].astype(np.float64)
    for i, j in [(0, 1), (2, 4), (3, 0)]:
        d = demo.depth[i].ravel().astype(np.float64)
        ok = d > 0
        X = _backproject(demo, i, uv[ok], d[ok])
        uv_j, z_j = _project(demo, j, X)
        inside = (z_j > 0) & (uv_j[:, 0] >= 0) & (uv_j[:, 0] <= W - 1) & (uv_j[:, 1] >= 0) & (
            uv_j[:, 1] <= H - 1)
        dj = cast_depth(demo, j, uv_j[inside])
        rel = np.abs(dj - z_j[inside]) / z_j[inside]
        # float32 depth storage: ~1e-7 relative; occluded points are the only misses
        visible = rel < 1e-5
        assert visible.mean() > 0.75, (i, j, visible.mean())
        # and the stored depth map of j agrees with interpolation on smooth surfaces
        px = np.round(uv_j[inside][visible]).astype(int)
        stored = demo.depth[j][px[:, 1], px[:, 0]]
        assert np.median(np.abs(stored - z_j[inside][visible]) / z_j[inside][visible]) < 0.02


def test_depth_map_matches_ray_cast_at_pixel_centres(demo):
    uv = np.array([[0, 0], [W - 1, H - 1], [W // 2, H // 2], [10, 30]], np.float64)
    d = cast_depth(demo, 1, uv)
    np.testing.assert_allclose(d, demo.depth[1][uv[:, 1].astype(int), uv[:, 0].astype(int)],
                               rtol=1e-6)


def test_normals_unit_and_facing_camera(demo):
    vv, uu = np.mgrid[0:H, 0:W]
    for i in range(demo.num_views):
        ok = demo.depth[i] > 0
        n = demo.normal[i][ok]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        rays = np.c_[uu[ok], vv[ok], np.ones(ok.sum())] @ np.linalg.inv(demo.K[i]).T
        assert (np.einsum("pi,pi->p", n, rays) < 0).all()
        assert (demo.normal[i][~ok] == 0).all()


def test_ground_plane_normal_is_world_up(demo):
    """Pixels on the ground (primitive 0) have normal +z in the world."""
    for i in range(demo.num_views):
        m = demo.primitive_id[i] == 0
        assert m.sum() > 50
        n_world = demo.normal[i][m] @ demo.cam_T_world[i, :3, :3]
        np.testing.assert_allclose(n_world, np.tile([0, 0, 1.0], (m.sum(), 1)), atol=1e-5)


def test_primitives_known_values():
    """Ray casting against each primitive kind gives hand-computed depths and normals."""
    T = look_at([0, 0, 5.0], [0, 0, 0], up=(0, 1, 0))  # camera on +z looking down -z
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    centre = np.array([[50.0, 50.0]])
    eye = np.eye(4)
    cases = [
        (Primitive("rect", eye, (1, 1, 0)), 5.0),
        (Primitive("sphere", eye, (1, 0, 0)), 4.0),
        (Primitive("box", eye, (1, 1, 0.5)), 4.5),
        (Primitive("cylinder", eye, (1, 0, 2)), 3.0),
    ]
    for prim, expect in cases:
        d, n, pid = cast_rays([prim], K, T, centre)
        assert d[0] == pytest.approx(expect), prim.kind
        np.testing.assert_allclose(n[0], [0, 0, -1], atol=1e-9)
        assert pid[0] == 0
    # a pixel that misses everything has depth 0
    d, _, pid = cast_rays([Primitive("sphere", eye, (0.1, 0, 0))], K, T, np.array([[0.0, 0.0]]))
    assert d[0] == 0 and pid[0] == -1


def test_surface_samples_lie_on_surfaces(demo):
    pts, nrm = sample_surface(demo, 500, seed=1)
    assert pts.shape == (500, 3) and nrm.shape == (500, 3)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    # every sample projects into view 0 or is seen by some view at its own depth
    seen = np.zeros(len(pts), bool)
    for j in range(demo.num_views):
        uv, z = _project(demo, j, pts.astype(np.float64))
        inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (
            uv[:, 1] <= H - 0.5)
        dz = np.zeros(len(pts))
        dz[inside] = cast_depth(demo, j, uv[inside])
        seen |= inside & (np.abs(dz - z) < 1e-4 * z)
    assert seen.all()


def test_sparse_observations_are_exact_projections(demo):
    assert len(demo.sparse_points) > 100
    for i in range(demo.num_views):
        ids, uv = demo.obs_ids[i], demo.obs_uv[i]
        assert len(ids) > 50
        proj, z = _project(demo, i, demo.sparse_points[ids])
        np.testing.assert_allclose(proj, uv, atol=1e-9)
        assert (z > 0).all()
    pairs, scores = view_pairs(demo, num_sources=3)
    assert pairs.shape == (5, 3) and (pairs >= 0).all()
    assert (pairs != np.arange(5)[:, None]).all()
    assert (np.diff(scores, axis=1) <= 0).all()


def test_qvec_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = pycolmap.Rotation3d(np.r_[q[1:], q[0]]).matrix()  # pycolmap takes (x, y, z, w)
        out = rotmat_to_qvec(R)
        assert np.allclose(out, q) or np.allclose(out, -q)


def test_colmap_text_round_trip_through_pycolmap(demo, tmp_path):
    names = [f"view_{i}.png" for i in range(demo.num_views)]
    root = write_colmap_scene(demo, tmp_path / "scene", image_names=names)
    assert sorted(p.name for p in (root / "images").iterdir()) == sorted(names)
    rec = pycolmap.Reconstruction(str(root / "sparse"))
    assert rec.num_images() == demo.num_views
    assert rec.num_points3D() == len(demo.sparse_points)
    by_name = {im.name: im for im in rec.images.values()}
    for i, name in enumerate(names):
        im = by_name[name]
        cam = rec.cameras[im.camera_id]
        assert (cam.width, cam.height) == (W, H)
        K = cam.calibration_matrix()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        np.testing.assert_allclose(K, demo.K[i], atol=1e-9)
        np.testing.assert_allclose(im.cam_from_world().matrix(), demo.cam_T_world[i, :3],
                                   atol=1e-9)
        # observations: pycolmap's keypoints are ours + 0.5, linked to 3D points
        xy = np.array([p.xy for p in im.points2D]) - 0.5
        np.testing.assert_allclose(xy, demo.obs_uv[i], atol=1e-5)
        pid = np.array([p.point3D_id for p in im.points2D])
        np.testing.assert_allclose(
            np.array([rec.points3D[k].xyz for k in pid]), demo.sparse_points[demo.obs_ids[i]],
            atol=1e-9)
    # images are lossless
    import cv2

    back = cv2.cvtColor(cv2.imread(str(root / "images" / names[2])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, demo.images[2])


def _read_pfm(path):
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    return np.flipud(data.reshape(h, w))


def test_mvsnet_layout(demo, tmp_path):
    root = write_mvsnet_scene(demo, tmp_path / "mvs", num_sources=3)
    lines = (root / "pair.txt").read_text().split("\n")
    assert int(lines[0]) == demo.num_views
    assert lines[1] == "0" and int(lines[2].split()[0]) == 3
    cam = (root / "cams" / "00000002_cam.txt").read_text().split("\n")
    assert cam[0] == "extrinsic" and cam[6] == "intrinsic"
    E = np.array([[float(x) for x in cam[k].split()] for k in range(1, 5)])
    K = np.array([[float(x) for x in cam[k].split()] for k in range(7, 10)])
    np.testing.assert_allclose(E, demo.cam_T_world[2])
    np.testing.assert_allclose(K, demo.K[2])
    dmin, interval, nd, dmax = cam[11].split()
    assert float(dmin) == pytest.approx(demo.depth_ranges[2, 0])
    assert float(dmax) == pytest.approx(demo.depth_ranges[2, 1])
    assert float(interval) == pytest.approx((float(dmax) - float(dmin)) / (int(nd) - 1))
    np.testing.assert_array_equal(_read_pfm(root / "depths" / "00000002.pfm"), demo.depth[2])
    assert (root / "images" / "00000004.png").is_file()


def test_demo_job_loads_as_spec(tmp_path):
    from patchflow.service.job.spec import load_spec

    path = write_demo_job(tmp_path / "demo", preset="fast", num_views=3, height=H, width=W)
    spec = load_spec(path)
    assert spec.scene.type == "colmap"
    assert spec.scene.path == str((tmp_path / "demo" / "scene").resolve())
    assert spec.output.store == str((tmp_path / "demo" / "job.zarr").resolve())
    assert spec.patchmatch.iterations_per_scale == (4, 2, 1)  # the fast preset applied
    rec = pycolmap.Reconstruction(str(tmp_path / "demo" / "scene" / "sparse"))
    assert rec.num_images() == 3


def test_depth_png_in_millimetres(demo, tmp_path):
    import cv2

    out = write_depth_png_mm(demo, tmp_path / "depth_gt", image_names=[f"{i:05d}.jpg" for i in range(5)])
    d = cv2.imread(str(out / "00003.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (H, W)
    np.testing.assert_allclose(d / 1000.0, demo.depth[3], atol=5e-4 + 1e-7)
    assert ((d == 0) == (demo.depth[3] == 0)).all()
