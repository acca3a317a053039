"""Scene readers on the real scenes of ../shared/data and on small synthetic scenes in tmp_path.

Also home of the tiny scene builders (`make_colmap_scene`, `make_mvsnet_scene`) that
tests/test_bad_input.py breaks in many ways.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.camera import camera_center, scale_intrinsics
from service.errors import PatchflowInputError
from service.scene import (
    _covisible_sources,
    _geometric_scores,
    _read_colmap,
    load_working_image,
    read_mvsnet_cam,
    read_scene,
    working_size,
)
from service.spec import spec_from_dict
from tests.conftest import require_scene

# ------------------------------------------------------------------------------ builders


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)


def synthetic_rig(n: int = 3, h: int = 24, w: int = 32, baseline: float = 0.5):
    """Cameras on the x axis looking along +z at points 4-6 units away.

    Returns K (3,3) (0,0)-convention, list of cam_T_world (4,4), points (P,3).
    """
    f = 0.9 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    poses = []
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = -(i - (n - 1) / 2) * baseline  # centre at x = (i - mid) * baseline
        poses.append(T)
    rng = np.random.default_rng(0)
    z = rng.uniform(4.0, 6.0, 40)
    x = rng.uniform(-0.3, 0.3, 40) * z
    y = rng.uniform(-0.25, 0.25, 40) * z
    return K, poses, np.stack([x, y, z], axis=1)


def _rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = (R[2, 1] - R[1, 2]) / (4 * w)
    y = (R[0, 2] - R[2, 0]) / (4 * w)
    z = (R[1, 0] - R[0, 1]) / (4 * w)
    return np.array([w, x, y, z])


def make_colmap_scene(
    root: Path,
    n: int = 3,
    h: int = 24,
    w: int = 32,
    points: bool = True,
    camera_line: str | None = None,
    image_ext: str = ".png",
) -> Path:
    """A COLMAP text model (cameras.txt, images.txt, points3D.txt) with tiny textured images."""
    K, poses, pts = synthetic_rig(n, h, w)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "sparse").mkdir(exist_ok=True)
    cam = camera_line or f"1 PINHOLE {w} {h} {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}"
    (root / "sparse" / "cameras.txt").write_text("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n" + cam + "\n")
    img_lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[]"]
    tracks: dict[int, list[tuple[int, int]]] = {}
    for i, T in enumerate(poses):
        name = f"im{i:02d}{image_ext}"
        cv2.imwrite(str(root / "images" / name), _texture(h, w, i))
        q = _rotmat_to_qvec(T[:3, :3])
        t = T[:3, 3]
        obs = []
        if points:
            for pid, X in enumerate(pts):
                x = K @ (T[:3, :3] @ X + t)
                u, v = x[0] / x[2] + 0.5, x[1] / x[2] + 0.5
                if 0 <= u < w and 0 <= v < h:
                    tracks.setdefault(pid + 1, []).append((i + 1, len(obs)))
                    obs.append(f"{u} {v} {pid + 1}")
        img_lines.append(f"{i + 1} {q[0]} {q[1]} {q[2]} {q[3]} {t[0]} {t[1]} {t[2]} 1 {name}")
        img_lines.append(" ".join(obs))
    (root / "sparse" / "images.txt").write_text("\n".join(img_lines) + "\n")
    pt_lines = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]"]
    for pid, tr in tracks.items():
        X = pts[pid - 1]
        tr_s = " ".join(f"{a} {b}" for a, b in tr)
        pt_lines.append(f"{pid} {X[0]} {X[1]} {X[2]} 128 128 128 0.5 {tr_s}")
    (root / "sparse" / "points3D.txt").write_text("\n".join(pt_lines) + "\n")
    return root


def make_mvsnet_scene(root: Path, n: int = 3, h: int = 24, w: int = 32) -> Path:
    """An MVSNet folder: images/%08d.png, cams/%08d_cam.txt, pair.txt."""
    K, poses, _ = synthetic_rig(n, h, w)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "cams").mkdir(exist_ok=True)
    for i, T in enumerate(poses):
        cv2.imwrite(str(root / "images" / f"{i:08d}.png"), _texture(h, w, i))
        ext = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in T)
        intr = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in K)
        (root / "cams" / f"{i:08d}_cam.txt").write_text(
            f"extrinsic\n{ext}\n\nintrinsic\n{intr}\n\n3.0 0.05 64 6.15\n"
        )
    lines = [str(n)]
    for i in range(n):
        src = [j for j in range(n) if j != i]
        lines.append(str(i))
        lines.append(f"{len(src)} " + " ".join(f"{j} {100 - abs(i - j)}" for j in src))
    (root / "pair.txt").write_text("\n".join(lines) + "\n")
    return root


def colmap_spec(root: Path, **kw):
    return spec_from_dict(
        {"name": "t", "scene": {"type": "colmap", "path": str(root)}, "output": {"store": str(root / "o.zarr")}, **kw}
    )


def mvsnet_spec(root: Path, **kw):
    return spec_from_dict(
        {"name": "t", "scene": {"type": "mvsnet", "path": str(root)}, "output": {"store": str(root / "o.zarr")}, **kw}
    )


# ------------------------------------------------------------------------------ checks


def _check_meta(meta, n_views: int, max_px: int):
    assert meta.num_views == n_views and len(set(meta.names)) == n_views
    assert meta.K.shape == (n_views, 3, 3) and meta.cam_T_world.shape == (n_views, 4, 4)
    assert np.all(meta.sizes.max(axis=1) <= max_px)
    assert np.all(meta.K[:, 0, 0] > 0) and np.all(meta.K[:, 1, 1] > 0)
    # principal point inside the working image
    assert np.all((meta.K[:, 0, 2] > 0) & (meta.K[:, 0, 2] < meta.sizes[:, 1]))
    assert np.all((meta.K[:, 1, 2] > 0) & (meta.K[:, 1, 2] < meta.sizes[:, 0]))
    R = meta.cam_T_world[:, :3, :3]
    assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-6
    assert np.all(meta.depth_ranges[:, 0] > 0) and np.all(meta.depth_ranges[:, 1] > meta.depth_ranges[:, 0])
    for v in range(n_views):
        src = meta.sources(v)
        assert v not in src and len(set(src)) == len(src)
        assert all(0 <= j < n_views for j in src)
        sc = meta.pair_scores[v, : len(src)]
        assert np.all(sc > 0) and np.all(np.diff(sc) <= 0), "scores best first"


REAL = [
    # name, type, views, (H, W), depth hint (1st, 99th percentile of sparse depths)
    ("middlebury_temple_sparse", "colmap", 16, (480, 640), (0.515, 0.596)),
    ("middlebury_dino_sparse", "colmap", 16, (480, 640), (0.621, 0.678)),
    ("dtu_scan24", "colmap", 49, (1200, 1600), (524.0, 814.0)),
    ("dtu_scan24_mvsnet", "mvsnet", 49, (1200, 1600), (524.0, 814.0)),
    ("strecha_fountain_p11", "colmap", 11, (2048, 3072), (4.6, 13.1)),
    ("hololens_000_dev", "colmap", 187, (360, 540), (1.13, 6.14)),
]


def _real_spec(root: Path, kind: str, **kw):
    scene = {"type": kind, "path": str(root)}
    if kind == "mvsnet":
        scene["images_dir"] = "../dtu_scan24/images"
    return spec_from_dict({"name": "real", "scene": scene, "output": {"store": "/tmp/unused.zarr"}, **kw})


@pytest.mark.parametrize("name, kind, n, hw, hint", REAL, ids=[r[0] for r in REAL])
def test_real_scene_reads(shared_data, name, kind, n, hw, hint):
    root = require_scene(shared_data, name)
    scene = read_scene(_real_spec(root, kind, max_image_size_px=400, num_source_views=5))
    meta = scene.meta
    _check_meta(meta, n, 400)
    assert tuple(meta.original_sizes[0]) == hw
    assert tuple(meta.sizes[0]) == working_size(hw[0], hw[1], 400)
    assert all(p.is_file() for p in scene.image_paths)
    assert meta.ref_views == list(range(n))
    # The per-view ranges cover the scene's sparse depth span from the README.
    assert meta.depth_ranges[:, 0].min() <= hint[0] and meta.depth_ranges[:, 1].max() >= hint[1]
    assert np.median(meta.depth_ranges[:, 0]) < hint[0] * 1.2
    assert np.all(meta.pairs[:, 0] >= 0), "every view has a source"


def test_colmap_pixel_centre_and_scaling(shared_data):
    """cx, cy lose COLMAP's 0.5 and scale with the image (strecha 3072 -> 768)."""
    root = require_scene(shared_data, "strecha_fountain_p11")
    full = read_scene(_real_spec(root, "colmap", max_image_size_px=3072)).meta
    fx, fy, cx, cy = 2759.48, 2764.16, 1521.19, 1007.31  # sparse/cameras.txt
    np.testing.assert_allclose(full.K[0], [[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]], atol=1e-9)
    small = read_scene(_real_spec(root, "colmap", max_image_size_px=768)).meta
    assert tuple(small.sizes[0]) == (512, 768)
    np.testing.assert_allclose(small.K[0], scale_intrinsics(full.K[0], 0.25, 0.25), atol=1e-12)
    np.testing.assert_allclose(small.K[0, 0, 2], (cx - 0.5 + 0.5) * 0.25 - 0.5)
    np.testing.assert_array_equal(small.cam_T_world, full.cam_T_world)


def test_dtu_colmap_and_mvsnet_agree(shared_data):
    a_root = require_scene(shared_data, "dtu_scan24")
    b_root = require_scene(shared_data, "dtu_scan24_mvsnet")
    for max_px in (1600, 800):
        a = read_scene(_real_spec(a_root, "colmap", max_image_size_px=max_px)).meta
        b = read_scene(_real_spec(b_root, "mvsnet", max_image_size_px=max_px)).meta
        assert a.names == b.names
        np.testing.assert_array_equal(a.sizes, b.sizes)
        np.testing.assert_allclose(a.K, b.K, rtol=0, atol=1e-6)
        np.testing.assert_allclose(a.cam_T_world, b.cam_T_world, rtol=0, atol=1e-6)
    # Both apply the same view-selection rule: the same best source views.
    np.testing.assert_array_equal(a.pairs[:, :3], b.pairs[:, :3])
    # Same depth-range rule (MVSNet's from its cam files): close for most views.
    rel = np.abs(a.depth_ranges - b.depth_ranges) / b.depth_ranges
    assert np.median(rel) < 0.01


def test_hololens_neighbours_are_temporal(shared_data):
    root = require_scene(shared_data, "hololens_000_dev")
    meta = read_scene(_real_spec(root, "colmap", max_image_size_px=270, num_source_views=4)).meta
    frame = np.array([int(Path(nm).stem) for nm in meta.names])
    assert np.all(np.diff(frame) > 0)  # sorted by name
    gaps = np.array([abs(frame[meta.pairs[v, 0]] - frame[v]) for v in range(meta.num_views)])
    assert np.median(gaps) <= 15 and np.mean(gaps <= 30) > 0.9, np.percentile(gaps, [50, 90, 100])
    # Geometric fallback (no points) also prefers temporal neighbours.
    geo = _geometric_scores(meta.cam_T_world, meta.depth_ranges)
    best = geo.argmax(axis=1)
    g2 = np.abs(frame[best] - frame)
    assert np.median(g2) <= 20 and np.all(np.diag(geo) == 0)


def test_hololens_depth_range_covers_sensor_depth(shared_data):
    root = require_scene(shared_data, "hololens_000_dev")
    meta = read_scene(_real_spec(root, "colmap", max_image_size_px=270)).meta
    inside = []
    for v in range(0, meta.num_views, 23):
        gt = cv2.imread(str(root / "depth_gt" / meta.names[v]), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
        d = gt[gt > 0]
        lo, hi = meta.depth_ranges[v]
        inside.append(np.mean((d >= lo) & (d <= hi)))
    assert np.mean(inside) > 0.85, inside


def test_ref_views_by_name(shared_data):
    root = require_scene(shared_data, "middlebury_temple_sparse")
    spec = _real_spec(root, "colmap", ref_views=["templeSR0010.png", "templeSR0003.png"], max_image_size_px=320)
    meta = read_scene(spec).meta
    assert [meta.names[i] for i in meta.ref_views] == ["templeSR0010.png", "templeSR0003.png"]
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(_real_spec(root, "colmap", ref_views=["templeSR0003.jpg"]))
    assert ei.value.field == "ref_views[0]" and "templeSR0003.png" in str(ei.value)  # suggests the real name


def test_working_image_and_depth_override(shared_data):
    root = require_scene(shared_data, "middlebury_temple_sparse")
    scene = read_scene(_real_spec(root, "colmap", max_image_size_px=320, depth_range=[0.4, 0.8]))
    img = load_working_image(scene, 2)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    ref = cv2.cvtColor(cv2.imread(str(scene.image_paths[2])), cv2.COLOR_BGR2RGB)
    ref = cv2.resize(ref, (320, 240), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(img, ref)
    np.testing.assert_array_equal(scene.meta.depth_ranges, np.tile([0.4, 0.8], (16, 1)))


# ------------------------------------------------------------------------------ synthetic


def test_synthetic_colmap_text_bin_and_subfolder(tmp_path: Path):
    root = make_colmap_scene(tmp_path / "s", n=4)
    meta = read_scene(colmap_spec(root, num_source_views=2)).meta
    _check_meta(meta, 4, 1600)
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


def test_no_points_uses_geometry_and_spec_range(tmp_path: Path):
    root = make_colmap_scene(tmp_path / "s", n=4, points=False)
    with pytest.raises(PatchflowInputError, match="depth_range"):
        read_scene(colmap_spec(root))
    meta = read_scene(colmap_spec(root, depth_range=[3.0, 7.0], num_source_views=2)).meta
    assert meta.points3d is None
    # Geometric fallback at depth 5: triangulation angles 5.7, 11.4, 17 degrees to the cameras
    # 1, 2, 3 units of 0.5 away; the rule prefers angles near 10 degrees.
    assert meta.sources(0) == [2, 3] and meta.sources(3) == [1, 0]
    assert meta.sources(1)[0] == 3


def test_mvsnet_reader(tmp_path: Path):
    root = make_mvsnet_scene(tmp_path / "m", n=4)
    meta = read_scene(mvsnet_spec(root, num_source_views=2)).meta
    _check_meta(meta, 4, 1600)
    np.testing.assert_allclose(meta.depth_ranges[0], [3.0, 6.15])
    assert meta.names == [f"{i:08d}.png" for i in range(4)]
    assert meta.sources(0) == [1, 2]
    # Depth line with min, interval, num only: max = min + interval * (num - 1).
    cam = root / "cams" / "00000000_cam.txt"
    cam.write_text(cam.read_text().replace("3.0 0.05 64 6.15", "3.0 0.05 61"))
    _, _, dr = read_mvsnet_cam(cam)
    assert dr == pytest.approx((3.0, 6.0))


def test_image_formats_to_rgb_uint8(tmp_path: Path):
    root = make_colmap_scene(tmp_path / "s", n=3, h=24, w=32)
    rgb = _texture(24, 32, 7)
    cv2.imwrite(str(root / "images" / "im00.png"), (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)))
    cv2.imwrite(str(root / "images" / "im01.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    scene = read_scene(colmap_spec(root))
    g = load_working_image(scene, 0)
    assert g.shape == (24, 32, 3) and g.dtype == np.uint8 and np.array_equal(g[..., 0], g[..., 2])
    c = load_working_image(scene, 1)
    np.testing.assert_array_equal(c, rgb)  # 16-bit -> 8-bit, BGR -> RGB


def test_distorted_camera_is_undistorted(tmp_path: Path):
    h, w = 48, 64
    f, cx, cy, k1 = 40.0, 31.5, 23.5, -0.25
    root = make_colmap_scene(
        tmp_path / "s", n=3, h=h, w=w, camera_line=f"1 SIMPLE_RADIAL {w} {h} {f} {cx + 0.5} {cy + 0.5} {k1}"
    )
    # Distort an ideal image with the model: distorted pixel -> ideal pixel via undistortPoints.
    ideal = cv2.GaussianBlur(cv2.resize(_texture(12, 16, 3), (w, h), interpolation=cv2.INTER_NEAREST), (5, 5), 1.5)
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


def test_geometric_scores_camera_centres():
    # Three cameras on a line plus one facing away: the far-facing one scores 0.
    T = np.tile(np.eye(4), (4, 1, 1))
    for i in range(3):
        T[i, 0, 3] = -0.875 * i  # 10 and 20 degrees at depth 5
    T[3, :3, :3] = np.diag([-1.0, 1.0, -1.0])
    s = _geometric_scores(T, np.tile([3.0, 7.0], (4, 1)))
    assert s[0, 1] > s[0, 2] > 0 and s[0, 3] == 0 and s[3, 0] == 0
    assert np.allclose(camera_center(T[2]), [1.75, 0, 0])
    # A baseline under 1 degree gives no triangulation: score 0.
    T2 = np.tile(np.eye(4), (2, 1, 1))
    T2[1, 0, 3] = -0.05
    assert _geometric_scores(T2, np.tile([3.0, 7.0], (2, 1)))[0, 1] == 0


# ------------------------------------------------------------------------------ co-visible sources


def reference_sources(obs_view, obs_point, points, centers, S, min_deg=1.0):
    """The rule written out pair by pair: score = shared sparse points when the 75th
    percentile of their triangulation angles is >= min_deg; per view the S best, ties by index."""
    N = len(centers)
    seen = [set() for _ in range(N)]
    for v, p in zip(obs_view.tolist(), obs_point.tolist()):
        seen[v].add(p)
    score = np.zeros((N, N))
    for a in range(N):
        for b in range(a + 1, N):
            shared = sorted(seen[a] & seen[b])
            if not shared:
                continue
            X = points[shared]
            ra, rb = X - centers[a], X - centers[b]
            cos = (ra * rb).sum(1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
            if np.percentile(np.degrees(np.arccos(np.clip(cos, -1, 1))), 75) >= min_deg:
                score[a, b] = score[b, a] = len(shared)
    pairs, scores = np.full((N, S), -1), np.zeros((N, S))
    for v in range(N):
        best = [j for j in sorted(range(N), key=lambda j: (-score[v, j], j)) if score[v, j] > 0][:S]
        pairs[v, : len(best)] = best
        scores[v, : len(best)] = score[v, best]
    return pairs, scores


def _random_tracks(rng, N: int, P: int, spread: float):
    """Cameras within `spread` of the origin, points ~5 ahead; tracks of every length from 0
    to N views (a fifth with a repeated observation), shuffled."""
    centers = rng.normal(size=(N, 3)) * spread
    points = rng.normal(size=(P, 3)) * 2 + np.array([0.0, 0.0, 5.0])
    ov, op = [], []
    for p in range(P):
        L = int(rng.integers(0, N + 1)) if rng.random() < 0.7 else int(rng.integers(0, min(N, 3) + 1))
        views = rng.choice(N, L, replace=False)
        if L and rng.random() < 0.2:
            views = np.r_[views, views[:1]]
        ov += views.tolist()
        op += [p] * len(views)
    perm = rng.permutation(len(ov))
    return np.asarray(ov, np.int64)[perm], np.asarray(op, np.int64)[perm], points, centers


@pytest.mark.parametrize("seed", range(6))
def test_covisible_sources_match_the_pairwise_rule(seed):
    """Sparse counting and lazily evaluated angle percentiles select exactly what the rule
    written pair by pair selects, on scenes where many, some or no pairs fail the 1-degree test."""
    rng = np.random.default_rng(seed)
    for spread in (0.02, 0.08, 1.0):
        N, P, S = int(rng.integers(2, 40)), int(rng.integers(1, 300)), int(rng.integers(1, 9))
        ov, op, pts, centers = _random_tracks(rng, N, P, spread)
        got = _covisible_sources(ov, op, pts, centers, S)
        want = reference_sources(ov, op, pts, centers, S)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_covisible_sources_on_a_real_model(shared_data):
    """hololens_000_dev (187 views, 15 703 tracks of 2 to 36 views): the same sources as the rule."""
    root = require_scene(shared_data, "hololens_000_dev")
    spec = _real_spec(root, "colmap")
    raw = _read_colmap(spec.scene, root)
    centers = np.stack([camera_center(T) for T in raw.cam_T_world])
    lengths = np.bincount(raw.obs_point)
    assert lengths.max() > 30 and lengths[lengths > 0].min() <= 3  # tracks of varied lengths
    got = _covisible_sources(raw.obs_view, raw.obs_point, raw.points3d, centers, 6)
    want = reference_sources(raw.obs_view, raw.obs_point, raw.points3d, centers, 6)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


# ------------------------------------------------------------------------------ importer


def test_import_scene_writes_and_resumes(tmp_path: Path):
    from service.importer import import_scene
    from service.spec import spec_hash
    from storage.store import JobStore

    root = make_colmap_scene(tmp_path / "s", n=4, h=48, w=64)
    spec = colmap_spec(root, max_image_size_px=32)
    store = JobStore.create(tmp_path / "job.zarr", spec.model_dump_json(), spec_hash(spec))
    scene = read_scene(spec)
    meta = import_scene(spec, store)
    assert store.scene_done() and meta.names == scene.meta.names
    np.testing.assert_allclose(meta.K, scene.meta.K)
    for v in range(4):
        img = store.read_image(v)
        assert img.shape == (24, 32, 3) and img.dtype == np.uint8
        np.testing.assert_array_equal(img, load_working_image(scene, v))
    stamps = [store.marker("image", v)["done_at"] for v in range(4)]
    # Simulate a crash that lost image 2: the rerun rewrites only that one.
    shutil.rmtree(tmp_path / "job.zarr" / "scene" / "images" / "v00002")
    assert not store.image_done(2)
    import_scene(spec, store)
    assert store.image_done(2)
    after = [store.marker("image", v)["done_at"] for v in range(4)]
    assert after[0] == stamps[0] and after[3] == stamps[3] and after[2] != stamps[2]
    # overwrite rewrites everything
    import_scene(spec, store, overwrite=True)
    assert all(store.marker("image", v)["done_at"] > after[v] for v in range(4))
    # Scene files changed under a complete store: refused rather than mixed.
    cam = root / "sparse" / "cameras.txt"
    line = cam.read_text().splitlines()[1]
    tok = line.split()
    tok[4] = str(float(tok[4]) * 1.1)
    cam.write_text(cam.read_text().replace(line, " ".join(tok)))
    with pytest.raises(PatchflowInputError, match="differ"):
        import_scene(spec, store)


# ------------------------------------------------------------------------------ MVSNet folders as tools write them
def make_frame_mvsnet_scene(root: Path, frames=(3, 7, 12, 20), h: int = 24, w: int = 32, ext: str = ".jpg") -> Path:
    """An MVSNet folder numbered by frame (00000003.jpg, 00000003_cam.txt, ...), whose
    pair.txt lists all frames but the last and gives the third zero sources (as PatchmatchNet
    and colmap2mvsnet writers do)."""
    K, poses, _ = synthetic_rig(len(frames), h, w)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "cams").mkdir(exist_ok=True)
    for k, (fid, T) in enumerate(zip(frames, poses)):
        cv2.imwrite(str(root / "images" / f"{fid:08d}{ext}"), _texture(h, w, k))
        ext_m = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in T)
        intr = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in K)
        (root / "cams" / f"{fid:08d}_cam.txt").write_text(f"extrinsic\n{ext_m}\n\nintrinsic\n{intr}\n\n3.0 0.05 64 6.15\n")
    a, b, c, d = frames
    (root / "pair.txt").write_text(
        f"3\n{a}\n3 {b} 90 {c} 80 {d} 70\n{b}\n3 {a} 90 {c} 85 {d} 60\n{c}\n0\n"
    )
    return root


def test_mvsnet_frame_ids_partial_pairs_and_zero_sources(tmp_path: Path):
    """Frame-numbered views, a pair.txt listing a subset, a zero-source row: read (before,
    the first two were refused), the zero-source and unlisted views are sources only."""
    from service.steps import needed_views

    root = make_frame_mvsnet_scene(tmp_path / "m")
    spec = mvsnet_spec(root, num_source_views=3)
    meta = read_scene(spec).meta
    assert meta.names == ["00000003.jpg", "00000007.jpg", "00000012.jpg", "00000020.jpg"]
    assert meta.ref_views == [0, 1]  # frame 12 has no sources, frame 20 is not listed
    assert meta.sources(0) == [1, 2, 3] and meta.sources(1) == [0, 2, 3]
    assert meta.sources(2) == [] and meta.sources(3) == []
    # Geometric consistency never asks for maps of a view that cannot be reconstructed.
    assert needed_views(meta, spec) == [[0, 1]] * len(spec.patchmatch.scales)
    # ref_views naming them: the error names pair.txt (and its line), not sparse points.
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(mvsnet_spec(root, ref_views=["00000003.jpg", "00000012.jpg"]))
    msg = str(ei.value)
    assert ei.value.field == "ref_views[1]" and ei.value.path.endswith("pair.txt"), msg
    assert "pair.txt (line 7) lists no source views" in msg and "sparse points" not in msg, msg
    with pytest.raises(PatchflowInputError, match="pair.txt does not list it") as ei:
        read_scene(mvsnet_spec(root, ref_views=["00000020.jpg"]))
    assert ei.value.field == "ref_views[0]"
    # A pair.txt naming a frame without a camera file names the line.
    (root / "pair.txt").write_text("1\n5\n1 3 10\n")
    with pytest.raises(PatchflowInputError, match="line 2: view 5 has no camera file") as ei:
        read_scene(spec)
    assert ei.value.field == "view id"


def test_zero_source_view_is_left_out_of_the_task_graph(tmp_path: Path):
    """Before: a view with a zero-source pair.txt row that another view uses as a source got
    stage tasks (geometric consistency wants its maps), which crashed in Ray with
    'StageProblem needs at least one source view'."""
    from service import dag, steps

    root = make_mvsnet_scene(tmp_path / "m", n=3)
    lines = (root / "pair.txt").read_text().splitlines()
    lines[lines.index("2") + 1] = "0"  # view 2: no sources; views 0 and 1 still use it
    (root / "pair.txt").write_text("\n".join(lines) + "\n")
    spec = mvsnet_spec(root)
    meta = read_scene(spec).meta
    assert 2 in meta.sources(0) and meta.sources(2) == []
    need = steps.needed_views(meta, spec)
    assert all(2 not in views for views in need) and need[-1] == [0, 1]

    from service.importer import import_scene
    from service.spec import spec_hash
    from storage.store import JobStore

    store = JobStore.create(spec.output.store, spec.model_dump_json(), spec_hash(spec))
    meta = import_scene(spec, store)
    plan = dag.plan_job(spec, meta, store)
    deps = dag.task_deps(plan)
    assert all(t.index != 2 for t in deps if t.kind == "stage")
    assert all(not (d.kind == "stage" and d.index == 2) for ds in deps.values() for d in ds)


def _dtu_frame_folder(shared_data: Path, out: Path) -> Path:
    """Frames 10, 11, 12, 13, 27 of dtu_scan24 (real photos and cameras) as an MVSNet folder
    numbered by frame: pair.txt lists 10, 11 and 13 (sources and scores as in the real
    pair.txt), gives 12 zero sources and leaves 27 out."""
    mv = require_scene(shared_data, "dtu_scan24_mvsnet")
    imgs = require_scene(shared_data, "dtu_scan24") / "images"
    (out / "images").mkdir(parents=True)
    (out / "cams").mkdir()
    for fid in (10, 11, 12, 13, 27):
        shutil.copy(imgs / f"{fid:08d}.jpg", out / "images" / f"{fid:08d}.jpg")
        shutil.copy(mv / "cams" / f"{fid:08d}_cam.txt", out / "cams" / f"{fid:08d}_cam.txt")
    (out / "pair.txt").write_text(
        "4\n10\n4 12 1094 11 767 13 730 27 674\n11\n4 12 1252 27 1053 10 767 13 629\n"
        "13\n4 12 977 10 730 27 686 11 629\n12\n0\n"
    )
    return out


def test_mvsnet_frame_ids_end_to_end(shared_data, tmp_path: Path):
    """`patchflow spec ... > job.yaml` then `patchflow run job.yaml --preset fast` (the --help
    example) on real DTU photos in a frame-numbered MVSNet folder with a partial pair.txt and
    a zero-source view that the others use as a source (geometric consistency on): the run
    ends 'done', the preset's values are used, the three listed views have maps and points,
    the two others have no maps; `spec --check` with the zero-source view in ref_views exits 2
    naming pair.txt."""
    import os
    import subprocess
    import sys

    from storage.store import JobStore

    scene = _dtu_frame_folder(shared_data, tmp_path / "dtu_frames")
    repo = Path(__file__).resolve().parents[1]
    exe = repo / ".venv" / "bin" / "patchflow"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"]
    env = {**os.environ, "PYTHONPATH": str(repo)}

    def cli(*args, timeout=600):
        return subprocess.run(cmd + list(args), capture_output=True, text=True, env=env, cwd=tmp_path,
                              timeout=timeout)

    res = cli("spec", "--scene-type", "mvsnet", "--scene", "dtu_frames", "--store", "out/job.zarr")
    assert res.returncode == 0, res.stderr
    text = res.stdout.replace("# max_image_size_px: 1600", "max_image_size_px: 320")
    # Set one nested field by uncommenting its block and line (no JIT build in a test).
    text = text.replace("\n# patchmatch:\n", "\npatchmatch:\n").replace("#   fused_kernel: auto", "  fused_kernel: 'off'")
    assert "max_image_size_px: 320" in text and "fused_kernel: 'off'" in text
    (tmp_path / "job.yaml").write_text(text)
    res = cli("run", "job.yaml", "--preset", "fast", "--no-progress", "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr and "warning: job.yaml" not in res.stderr, res.stderr
    store = JobStore.open(tmp_path / "out" / "job.zarr")
    assert store.get_state() == "done"
    import json

    job = json.loads(store.job_json)
    assert job["patchmatch"]["iterations_per_scale"] == [4, 2, 1] and job["num_source_views"] == 4
    assert job["patchmatch"]["geometric_consistency"] is True and job["max_image_size_px"] == 320
    meta = store.read_scene()
    assert list(meta.names) == [f"{i:08d}.jpg" for i in (10, 11, 12, 13, 27)]
    assert list(meta.ref_views) == [0, 1, 3]
    stages = range(len(job["patchmatch"]["scales"]))
    assert all(store.maps_done(k, v) for k in stages for v in (0, 1, 3))
    assert not any(store.maps_done(k, v) for k in stages for v in (2, 4))
    last = stages[-1]
    for v in (0, 1, 3):
        depth = np.asarray(store.read_maps(last, v).depth)
        lo, hi = meta.depth_ranges[v]
        valid = depth[depth > 0]
        assert valid.size > 0.5 * depth.size and lo <= np.median(valid) <= hi
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    ply = Path(summary["ply"])
    header = ply.read_bytes()[:400].decode("latin-1")
    n_points = int(header.split("element vertex ")[1].split()[0])
    assert n_points > 100, header
    # ref_views naming the zero-source view: refused before any work, naming pair.txt.
    (tmp_path / "bad.yaml").write_text(text + "ref_views: ['00000012.jpg']\n")
    res = cli("spec", "--check", "bad.yaml", timeout=300)
    assert res.returncode == 2 and "pair.txt" in res.stderr and "ref_views[0]" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
