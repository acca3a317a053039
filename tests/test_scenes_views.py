"""View selection and depth ranges (`service/scenes/views.py`): sparse co-visibility against the
rule written pair by pair, the camera-geometry fallback, depth ranges against sensor depth,
and `ViewSelectionOptions`."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.camera import camera_center
from service.errors import PatchflowInputError
from service.scenes import covisible_sources, geometric_scores, read_colmap, read_scene
from tests.conftest import require_scene
from tests.scene_builders import colmap_spec, make_colmap_scene, real_spec


def test_hololens_neighbours_are_temporal(shared_data):
    root = require_scene(shared_data, "hololens_000_dev")
    meta = read_scene(real_spec(root, "colmap", max_image_size_px=270, num_source_views=4)).meta
    frame = np.array([int(Path(nm).stem) for nm in meta.names])
    assert np.all(np.diff(frame) > 0)  # sorted by name
    gaps = np.array([abs(frame[meta.pairs[v, 0]] - frame[v]) for v in range(meta.num_views)])
    assert np.median(gaps) <= 15 and np.mean(gaps <= 30) > 0.9, np.percentile(gaps, [50, 90, 100])
    # Geometric fallback (no points) also prefers temporal neighbours.
    geo = geometric_scores(meta.cam_T_world, meta.depth_ranges)
    best = geo.argmax(axis=1)
    g2 = np.abs(frame[best] - frame)
    assert np.median(g2) <= 20 and np.all(np.diag(geo) == 0)


def test_hololens_depth_range_covers_sensor_depth(shared_data):
    root = require_scene(shared_data, "hololens_000_dev")
    meta = read_scene(real_spec(root, "colmap", max_image_size_px=270)).meta
    inside = []
    for v in range(0, meta.num_views, 23):
        gt = cv2.imread(str(root / "depth_gt" / meta.names[v]), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
        d = gt[gt > 0]
        lo, hi = meta.depth_ranges[v]
        inside.append(np.mean((d >= lo) & (d <= hi)))
    assert np.mean(inside) > 0.85, inside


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


def test_geometric_scores_camera_centres():
    # Three cameras on a line plus one facing away: the far-facing one scores 0.
    T = np.tile(np.eye(4), (4, 1, 1))
    for i in range(3):
        T[i, 0, 3] = -0.875 * i  # 10 and 20 degrees at depth 5
    T[3, :3, :3] = np.diag([-1.0, 1.0, -1.0])
    s = geometric_scores(T, np.tile([3.0, 7.0], (4, 1)))
    assert s[0, 1] > s[0, 2] > 0 and s[0, 3] == 0 and s[3, 0] == 0
    assert np.allclose(camera_center(T[2]), [1.75, 0, 0])
    # A baseline under 1 degree gives no triangulation: score 0.
    T2 = np.tile(np.eye(4), (2, 1, 1))
    T2[1, 0, 3] = -0.05
    assert geometric_scores(T2, np.tile([3.0, 7.0], (2, 1)))[0, 1] == 0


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
        got = covisible_sources(ov, op, pts, centers, S)
        want = reference_sources(ov, op, pts, centers, S)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_covisible_sources_on_a_real_model(shared_data):
    """hololens_000_dev (187 views, 15 703 tracks of 2 to 36 views): the same sources as the rule."""
    root = require_scene(shared_data, "hololens_000_dev")
    spec = real_spec(root, "colmap")
    raw = read_colmap(spec.scene, root)
    centers = np.stack([camera_center(T) for T in raw.cam_T_world])
    lengths = np.bincount(raw.obs_point)
    assert lengths.max() > 30 and lengths[lengths > 0].min() <= 3  # tracks of varied lengths
    got = covisible_sources(raw.obs_view, raw.obs_point, raw.points3d, centers, 6)
    want = reference_sources(raw.obs_view, raw.obs_point, raw.points3d, centers, 6)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_options_defaults_are_the_reader_rules(tmp_path: Path):
    """Defaults give what read_scene gives; each option moves the result the way it says."""
    from service.scenes import ViewSelectionOptions, clamp_depth_ranges, sparse_depth_ranges

    opts = ViewSelectionOptions()
    assert opts.min_triangulation_angle_deg == 1.0 and opts.triangulation_angle_percentile == 75.0
    assert (opts.prior_angle_deg, opts.prior_sigma_below_deg, opts.prior_sigma_above_deg) == (10.0, 5.0, 15.0)
    assert opts.depth_percentiles == (1.0, 99.0) and opts.depth_widen == (0.75, 1.25)
    assert opts.min_points_for_range == 5 and opts.min_depth_fraction == 1e-3
    with pytest.raises(ValueError):
        ViewSelectionOptions(depth_percentiles=(99.0, 1.0))
    with pytest.raises(ValueError):
        ViewSelectionOptions(min_triangulation_angel_deg=2.0)  # typo: extra fields are refused
    root = make_colmap_scene(tmp_path / "s", n=5)
    spec = colmap_spec(root, num_source_views=4)
    base = read_scene(spec).meta
    same = read_scene(spec, ViewSelectionOptions()).meta
    np.testing.assert_array_equal(same.pairs, base.pairs)
    np.testing.assert_array_equal(same.depth_ranges, base.depth_ranges)
    # Wider margins widen every range by the factor ratio (before clamping, which is a no-op here).
    raw = read_colmap(spec.scene, root)
    args = (raw.cam_T_world, raw.K, raw.original_sizes, raw.points3d, raw.obs_view, raw.obs_point)
    r0 = sparse_depth_ranges(*args)
    r1 = sparse_depth_ranges(*args, ViewSelectionOptions(depth_widen=(0.5, 2.0)))
    np.testing.assert_allclose(r1[:, 0], r0[:, 0] / 0.75 * 0.5)
    np.testing.assert_allclose(r1[:, 1], r0[:, 1] / 1.25 * 2.0)
    np.testing.assert_array_equal(clamp_depth_ranges(r0), r0)
    np.testing.assert_allclose(clamp_depth_ranges(np.array([[1e-9, 10.0]]), ViewSelectionOptions(min_depth_fraction=0.1)),
                               [[1.0, 10.0]])
    # A triangulation angle limit above every pair's angle leaves only the geometric fallback,
    # which applies the same limit: no view keeps a source.
    with pytest.raises(PatchflowInputError, match="no view has a usable source view"):
        read_scene(spec, ViewSelectionOptions(min_triangulation_angle_deg=60.0))
