"""Tests of pipeline/fusion.py on an exact analytic scene (sphere on a ground plane, ring of
cameras): accuracy of fused points, chunked == whole-image filtering, consistency rejection,
zarr arrays as inputs, colour averaging."""
from __future__ import annotations

import numpy as np
import pytest

from patchflow.pipeline.camera import camera_center, look_at, scale_intrinsics
from patchflow.pipeline.evaluation import cloud_metrics
from patchflow.pipeline.fusion import ViewMaps, consistency_mask, fuse_view, median_filter, nearest_index
from patchflow.pipeline.options import FusionOptions
from patchflow.pipeline.types import SceneMeta

SPHERE_C = np.array([0.0, 0.0, 0.5])
SPHERE_R = 0.5


def render(K: np.ndarray, cam_T_world: np.ndarray, h: int, w: int):
    """Exact depth (h, w) and camera-frame normals (3, h, w) of the sphere + plane z=0."""
    R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
    C = -R.T @ t
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera z = 1
    dw = rays @ R  # world direction, (h, w, 3); parameter s along it = camera depth
    s_plane = np.where(dw[..., 2] < -1e-9, -C[2] / np.where(dw[..., 2] < -1e-9, dw[..., 2], -1), np.inf)
    oc = C - SPHERE_C
    a = np.sum(dw * dw, -1)
    b = 2 * dw @ oc
    c = oc @ oc - SPHERE_R**2
    disc = b * b - 4 * a * c
    s_sph = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    s_sph = np.where(s_sph > 0, s_sph, np.inf)
    s = np.minimum(s_plane, s_sph)
    X = C + dw * np.where(np.isfinite(s), s, 0)[..., None]
    n_world = np.where((s_sph < s_plane)[..., None], (X - SPHERE_C) / SPHERE_R, np.array([0.0, 0.0, 1.0]))
    n_cam = n_world @ R.T
    depth = np.where(np.isfinite(s), s, 0.0).astype(np.float32)
    normal = np.where((depth > 0)[..., None], n_cam, 0.0).transpose(2, 0, 1).astype(np.float32)
    return depth, normal, X


def texture(X: np.ndarray) -> np.ndarray:
    """uint8 RGB of world points (..., 3): checkerboard."""
    chk = (np.floor(X[..., 0] * 8) + np.floor(X[..., 1] * 8) + np.floor(X[..., 2] * 8)) % 2
    rgb = np.stack([60 + 150 * chk, 90 + 100 * (1 - chk), np.full_like(chk, 128)], -1)
    return rgb.astype(np.uint8)


def surface_distance(X: np.ndarray) -> np.ndarray:
    """Distance (M,) of world points (M, 3) to the sphere-on-plane surface."""
    d_plane = np.abs(X[:, 2])
    d_sph = np.abs(np.linalg.norm(X - SPHERE_C, axis=1) - SPHERE_R)
    return np.minimum(d_plane, d_sph)


def ring_scene(n_views=6, H=48, W=64, map_scale=1.0, noise=0.0, seed=0):
    """SceneMeta, maps {view: {'depth', 'normal'}} at map_scale, images (N, H, W, 3) uint8."""
    rng = np.random.default_rng(seed)
    K = np.array([[0.9 * W, 0, (W - 1) / 2], [0, 0.9 * W, (H - 1) / 2], [0, 0, 1.0]])
    Ts, maps, images = [], {}, []
    h, w = max(1, round(H * map_scale)), max(1, round(W * map_scale))
    Km = scale_intrinsics(K, w / W, h / H)
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        C = np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 1.6])
        T = look_at(C, np.array([0.0, 0.0, 0.3]))
        Ts.append(T)
        d, n, _ = render(Km, T, h, w)
        if noise:
            d = (d * (1 + noise * rng.standard_normal(d.shape))).astype(np.float32)
        maps[i] = {"depth": d, "normal": n}
        _, _, Xw = render(K, T, H, W)
        images.append(texture(Xw))
    pairs = np.array([[(i + k) % n_views for k in (1, -1, 2, -2)] for i in range(n_views)])
    meta = SceneMeta(
        names=[f"{i:03d}.png" for i in range(n_views)],
        K=np.repeat(K[None], n_views, 0),
        cam_T_world=np.stack(Ts),
        sizes=np.tile([H, W], (n_views, 1)),
        original_sizes=np.tile([H, W], (n_views, 1)),
        depth_ranges=np.tile([1.0, 6.0], (n_views, 1)),
        pairs=pairs,
        pair_scores=np.ones(pairs.shape),
        ref_views=list(range(n_views)),
    )
    return meta, maps, np.stack(images)


def surface_cloud(seed=1) -> np.ndarray:
    """Exact surface as a cloud: the sphere (50k points, z > 0.02) and the plane disc r < 4
    (300k points), about 1 cm apart."""
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((50000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    sph = SPHERE_C + SPHERE_R * v
    sph = sph[sph[:, 2] > 0.02]
    n = 300000
    r = 4.0 * np.sqrt(rng.random(n))
    a = 2 * np.pi * rng.random(n)
    pl = np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], 1)
    pl = pl[np.linalg.norm(pl[:, :2], axis=1) > 0.1]
    return np.concatenate([sph, pl])


def relative_errors(meta, view, points):
    T = meta.cam_T_world[view]
    depth = (points @ T[:3, :3].T + T[:3, 3])[:, 2]
    assert np.all(depth > 0)
    return surface_distance(points.astype(np.float64)) / depth


def test_nearest_index_and_median():
    assert nearest_index(0, 4, 4, 2).tolist() == [0, 0, 1, 1]
    assert nearest_index(0, 3, 3, 3).tolist() == [0, 1, 2]
    img = np.zeros((7, 7), np.float32)
    img[3, 3] = 10.0  # a single outlier disappears under a 3x3 median
    assert median_filter(img, 3).max() == 0.0
    img[2:5, 2:5] = 5.0
    out7 = median_filter(np.pad(img, 4), 7)
    assert out7.max() == 0.0  # 9 of 49 values: still gone under 7x7 (scipy path)


@pytest.mark.parametrize("k", [1, 5, 7])
def test_region_matches_whole_image(k):
    rng = np.random.default_rng(0)
    d = (1 + rng.random((13, 17))).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = 0
    n = rng.standard_normal((3, 13, 17)).astype(np.float32)
    vm = ViewMaps(d, n, (26, 34), k)
    full_d, full_n = vm.region(0, 26, 0, 34)
    assert full_d.shape == (26, 34) and full_n.shape == (3, 26, 34)
    for r0, r1, c0, c1 in [(0, 5, 0, 34), (5, 19, 3, 30), (20, 26, 33, 34), (7, 8, 0, 1)]:
        pd, pn = vm.region(r0, r1, c0, c1)
        np.testing.assert_array_equal(pd, full_d[r0:r1, c0:c1])
        np.testing.assert_array_equal(pn, full_n[:, r0:r1, c0:c1])
    if k == 1:  # pure nearest upsampling: every 2x2 block is one input pixel
        np.testing.assert_array_equal(full_d[::2, ::2], d)
        np.testing.assert_array_equal(full_d[1::2, 1::2], d)


def test_fused_points_lie_on_surface():
    meta, maps, images = ring_scene(n_views=8, noise=0.001)
    opts = FusionOptions(rows_per_chunk=16)
    all_pts = []
    for ref in range(meta.num_views):
        pts, nrm, col = fuse_view(ref, meta, maps.get, lambda j: images[j], opts)
        assert pts.dtype == np.float32 and nrm.dtype == np.float32 and col.dtype == np.uint8
        assert pts.shape == nrm.shape == col.shape and pts.shape[1] == 3
        valid = int((maps[ref]["depth"] > 0).sum())
        assert len(pts) > 0.4 * valid, (len(pts), valid)  # the rest is outside 2 other views
        rel = relative_errors(meta, ref, pts)
        frac = float(np.mean(rel < 0.01))
        assert frac >= 0.95, frac
        np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
        # normals face the reference camera
        C = camera_center(meta.cam_T_world[ref])
        assert np.mean(np.sum(nrm * (C - pts), axis=1) > 0) > 0.99
        all_pts.append(pts)
    cloud = np.concatenate(all_pts)
    gt = surface_cloud()
    m = cloud_metrics(cloud, gt, thresholds=(0.02, 0.05))
    for t in ("0.02", "0.05"):
        r = m["thresholds"][t]
        print(f"\n[fusion synthetic] threshold {t}: accuracy {100 * r['accuracy']:.1f}% "
              f"completeness {100 * r['completeness']:.1f}% F1 {100 * r['f1']:.1f}")
    assert m["thresholds"]["0.05"]["accuracy"] > 0.9
    assert m["thresholds"]["0.05"]["f1"] > 0.3


def test_upsample_median_path():
    # half-resolution maps of a 96 x 128 image (at 64 px the per-pixel depth change on the
    # grazing ground plane exceeds the 1% tolerance)
    H, W = 96, 128
    meta, maps, images = ring_scene(n_views=8, H=H, W=W, map_scale=0.5, noise=0.001)
    up = FusionOptions(rows_per_chunk=40)
    pts, _, _ = fuse_view(0, meta, maps.get, lambda j: images[j], up)
    assert len(pts) > 0.4 * H * W
    assert np.mean(relative_errors(meta, 0, pts) < 0.01) >= 0.95
    low, _, _ = fuse_view(0, meta, maps.get, lambda j: images[j], FusionOptions(upsample_median=False))
    assert len(low) > 0.4 * H * W / 4
    assert len(pts) > 3 * len(low)  # fused at the working resolution: ~4x the pixels
    d, n, keep = consistency_mask(0, meta, maps.get, up)
    assert d.shape == (H, W) and n.shape == (3, H, W) and keep.dtype == bool
    assert int(keep.sum()) == len(pts)
    assert np.all(d[keep] > 0)


def test_inconsistent_sources_are_rejected():
    meta, maps, _ = ring_scene(n_views=6)
    # keep depths < 5 (the grazing far plane is ill-conditioned: a shifted depth slides along it)
    maps = {j: {"depth": np.where(m["depth"] < 5, m["depth"], 0), "normal": m["normal"]} for j, m in maps.items()}
    opts = FusionOptions(min_consistent_views=1, upsample_median=False)
    exact, _, _ = fuse_view(0, meta, maps.get, None, opts)
    assert len(exact) > 1000
    # every source's depth 8% too far: the depth (1%) or, where the rays are near perpendicular,
    # the reprojection test (2 px) fails
    far = {j: {"depth": m["depth"] * (1.08 if j else 1.0), "normal": m["normal"]} for j, m in maps.items()}
    pts, _, _ = fuse_view(0, meta, far.get, None, opts)
    assert len(pts) < 0.01 * len(exact)
    # 0.5% too far passes the depth test (reprojection stays below 2 px at this scale)
    near = {j: {"depth": m["depth"] * (1.005 if j else 1.0), "normal": m["normal"]} for j, m in maps.items()}
    assert len(fuse_view(0, meta, near.get, None, opts)[0]) > 0.8 * len(exact)
    # normals rotated by 20 degrees about the camera x axis: the normal test (10 deg) fails
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]], np.float32)
    rot = {j: {"depth": m["depth"], "normal": np.einsum("ij,jhw->ihw", Rx, m["normal"]) if j else m["normal"]}
           for j, m in maps.items()}
    # (a few pass at the 20 px sphere's rim, where one pixel turns the normal by many degrees)
    assert len(fuse_view(0, meta, rot.get, None, opts)[0]) < 0.03 * len(exact)
    # missing sources are skipped: no sources -> nothing reaches min_consistent_views=1
    only_ref = {0: maps[0]}
    assert len(fuse_view(0, meta, only_ref.get, None, opts)[0]) == 0
    # min_consistent_views above the number of sources keeps nothing
    many = FusionOptions(min_consistent_views=5, upsample_median=False)
    assert len(fuse_view(0, meta, maps.get, None, many)[0]) == 0


def test_zarr_arrays_and_colours(tmp_path):
    zarr = pytest.importorskip("zarr")
    meta, maps, images = ring_scene(n_views=4, map_scale=0.5)
    root = zarr.open_group(str(tmp_path / "m.zarr"), mode="w")
    zmaps, zimgs = {}, {}
    for j, m in maps.items():
        zd = root.create_array(f"d{j}", shape=m["depth"].shape, dtype="float32", chunks=(8, 8))
        zd[:] = m["depth"]
        zn = root.create_array(f"n{j}", shape=m["normal"].shape, dtype="float32", chunks=(3, 8, 8))
        zn[:] = m["normal"]
        zi = root.create_array(f"i{j}", shape=images[j].shape, dtype="uint8", chunks=(16, 16, 3))
        zi[:] = images[j]
        zmaps[j] = {"depth": zd, "normal": zn}
        zimgs[j] = zi
    opts = FusionOptions(rows_per_chunk=8)
    a = fuse_view(1, meta, maps.get, lambda j: images[j], opts)
    b = fuse_view(1, meta, zmaps.get, zimgs.__getitem__, opts)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # uniform grey images: every fused colour is exactly that grey; no image: black
    grey = np.full_like(images[0], 77)
    _, _, col = fuse_view(1, meta, maps.get, lambda j: grey, opts)
    assert len(col) > 0 and np.all(col == 77)
    _, _, col0 = fuse_view(1, meta, maps.get, None, opts)
    assert np.all(col0 == 0)
    # legacy call order (ref, meta, get_maps, options)
    p_legacy = fuse_view(1, meta, maps.get, opts)[0]
    np.testing.assert_array_equal(p_legacy, a[0])


def synthetic_meta(sc, num_sources=4) -> SceneMeta:
    """SceneMeta of a pipeline.synthetic scene (working = original size)."""
    from patchflow.pipeline.synthetic import view_pairs

    pairs, scores = view_pairs(sc, num_sources=num_sources)
    N, (H, W) = sc.num_views, sc.hw
    return SceneMeta(names=list(sc.names), K=sc.K, cam_T_world=sc.cam_T_world,
                     sizes=np.tile([H, W], (N, 1)), original_sizes=np.tile([H, W], (N, 1)),
                     depth_ranges=sc.depth_ranges, pairs=pairs, pair_scores=scores, ref_views=list(range(N)))


def test_synthetic_demo_scene_accuracy():
    """pipeline.synthetic 'demo' scene, exact maps + 0.1% depth noise: >= 95% of the fused points
    of every view lie within 1% of the exact depth along their own pixel ray."""
    from patchflow.pipeline.synthetic import cast_depth, make_scene

    sc = make_scene("demo", num_views=8, height=72, width=96, seed=0, num_surface_points=30000)
    meta = synthetic_meta(sc)
    rng = np.random.default_rng(3)
    maps = {i: {"depth": (sc.depth[i] * (1 + 0.001 * rng.standard_normal(sc.depth[i].shape))).astype(np.float32),
                "normal": np.ascontiguousarray(sc.normal[i].transpose(2, 0, 1))} for i in range(sc.num_views)}
    opts = FusionOptions(rows_per_chunk=32)
    cloud = []
    for ref in range(sc.num_views):
        pts, nrm, col = fuse_view(ref, meta, maps.get, lambda j: sc.images[j], opts)
        assert len(pts) > 0.3 * int((sc.depth[ref] > 0).sum())
        T = meta.cam_T_world[ref]
        x = pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        uv = (x @ meta.K[ref].T)[:, :2] / x[:, 2:3]
        true = cast_depth(sc, ref, uv)
        rel = np.abs(x[:, 2] - true) / np.maximum(true, 1e-9)
        assert np.mean((true > 0) & (rel < 0.01)) >= 0.95
        cloud.append(pts)
    m = cloud_metrics(np.concatenate(cloud), sc.points, thresholds=(0.02, 0.05))
    for t, r in m["thresholds"].items():
        print(f"\n[fusion synthetic demo, 8 views 96x72] threshold {t}: accuracy {100 * r['accuracy']:.1f}% "
              f"completeness {100 * r['completeness']:.1f}% F1 {100 * r['f1']:.1f}")
    assert m["thresholds"]["0.05"]["f1"] > 0.5


def test_view_overlap_and_fusion_views():
    """Ring of 16 cameras around the sphere: neighbours see most of a view's frustum, overlap
    falls round the ring and is 0 from 90 degrees on (optical axes > 80 deg apart); fusion_views
    keeps the pair sources first, then the most overlapping views with maps, capped."""
    from patchflow.pipeline.fusion import fusion_views, view_overlap

    meta, _, _ = ring_scene(n_views=16)
    ov = view_overlap(meta, 0, list(range(1, 16)))
    assert ov.shape == (15,) and np.all((ov >= 0) & (ov <= 1))
    assert ov[0] > 0.5 and ov[14] > 0.5  # views 1 and 15
    assert ov[0] > ov[1] > ov[2] > 0  # views 1, 2, 3: farther round the ring, less overlap
    assert np.all(ov[3:12] == 0)  # views 4..12: 90 degrees or more away
    # pairs of view 0 are 1, 15, 2, 14; only 2 and 14 have maps, plus views 3, 8, 13
    got = fusion_views(meta, 0, [2, 3, 8, 13, 14], max_views=10, min_overlap=0.2)
    assert got == [2, 14, 3, 13]
    assert fusion_views(meta, 0, [2, 3, 8, 13, 14], max_views=3, min_overlap=0.2) == [2, 14, 3]
    assert fusion_views(meta, 0, [2, 3, 8, 13, 14], max_views=10, min_overlap=0.6) == [2, 14]
    assert fusion_views(meta, 0, [0], max_views=10, min_overlap=0.2) == []


def test_scattered_refs_fuse_against_coarser_source_maps():
    """Reference views 0, 4, 8 of a 12-view ring whose pair sources (the neighbours) have only
    half-resolution maps (a coarser stage computed for geometric consistency): fused against
    their sources' final maps alone (what fusion did before) they give no point; against every
    view with maps, at its own resolution, a cloud on the surface."""
    from patchflow.pipeline.fusion import fusion_views

    meta, full, _ = ring_scene(n_views=12)
    _, half, _ = ring_scene(n_views=12, map_scale=0.5)
    refs = [0, 4, 8]
    maps = {j: (full[j] if j in refs else half[j]) for j in range(12)}
    final_only = {j: full[j] for j in refs}
    opts = FusionOptions(min_consistent_views=2)
    for r in refs:
        assert len(fuse_view(r, meta, final_only.get, None, opts)[0]) == 0
    total = 0
    for r in refs:
        srcs = fusion_views(meta, r, range(12), opts.max_fusion_views, opts.min_view_overlap)
        assert set(meta.sources(r)) <= set(srcs)
        pts, _, _ = fuse_view(r, meta, maps.get, None, opts, sources=srcs)
        assert len(pts) > 500
        assert np.percentile(relative_errors(meta, r, pts), 95) < 0.01
        total += len(pts)
    assert total > 3000


def test_confidence_masks():
    """fuse_view_full: the cost confidence follows the score map, the photometric mask drops the
    pixels below min_cost_confidence, the geometric count is what keeps a pixel, and the
    confidence is 0 where there is no depth."""
    from patchflow.pipeline.fusion import cost_confidence, fuse_view_full

    meta, maps, _ = ring_scene(n_views=6)
    H, W = maps[0]["depth"].shape
    score = np.zeros((H, W), np.float32)
    score[:, : W // 2] = 0.9 * 2.0  # left half: cost close to S_max = 2 -> confidence 0.1
    with_score = {j: {**m, "score": score} for j, m in maps.items()}
    np.testing.assert_allclose(cost_confidence(np.array([0.0, 1.0, 3.0]), 2.0), [1.0, 0.5, 0.0])
    opts = FusionOptions(min_consistent_views=2, upsample_median=False)
    a = fuse_view_full(0, meta, with_score.get, None, opts, score_max=2.0)
    valid = maps[0]["depth"] > 0
    assert a.pixels == int(valid.sum())
    assert np.all(a.confidence[~valid] == 0) and np.all(a.consistent[~valid] == 0)
    np.testing.assert_allclose(a.cost_confidence[valid & (np.arange(W) < W // 2)], 0.1, atol=1e-6)
    np.testing.assert_array_equal(a.keep, valid & (a.consistent >= 2))  # mask off by default
    assert a.keep[:, : W // 2].any()
    b = fuse_view_full(0, meta, with_score.get, None,
                       FusionOptions(min_consistent_views=2, upsample_median=False, min_cost_confidence=0.5),
                       score_max=2.0)
    assert not b.keep[:, : W // 2].any()
    np.testing.assert_array_equal(b.keep[:, W // 2:], a.keep[:, W // 2:])
    assert len(b.points) == int(b.keep.sum()) < len(a.points)
    # geometric part: min(1, consistent / 2); times the cost confidence
    expect = np.minimum(1.0, a.consistent / 2.0) * a.cost_confidence
    np.testing.assert_allclose(a.confidence, expect, atol=1e-6)
