"""View selection and depth ranges (`service/scenes/views.py`): sparse co-visibility against the
rule written pair by pair, the camera-geometry fallback, depth ranges against sensor depth,
and `ViewSelectionOptions`."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from patchflow.pipeline.camera import camera_center
from patchflow.service.errors import PatchflowInputError
from patchflow.service.scenes import covisible_sources, geometric_scores, read_colmap, read_scene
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
    from patchflow.service.scenes import ViewSelectionOptions, clamp_depth_ranges, sparse_depth_ranges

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


# ------------------------------------------------------------------ sequence-aware selection
_K_SEQ = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]])
_HW_SEQ = (96, 128)


def _video(step: float, n: int, rng, wall_points: int = 0, clustered: bool = False):
    """A camera sliding along +x by `step` per frame, looking at +z, capture order shuffled
    against the view index; sparse points on a wall at z = 5 (every point observed by every
    view that sees it in its image; `clustered`: all inside a 0.2-wide patch). Returns
    (cam_T_world (n,4,4), depth_ranges (n,2), frame numbers (n,), points, obs_view, obs_point,
    K (n,3,3), sizes (n,2), perm: view index -> frame number)."""
    perm = rng.permutation(n)  # view v is frame perm[v]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = -step * perm  # centre x = step * frame
    K = np.tile(_K_SEQ, (n, 1, 1))
    sizes = np.tile(_HW_SEQ, (n, 1))
    span = step * n + 8.0
    if clustered:
        P = np.c_[rng.uniform(-0.1, 0.1, (wall_points, 2)) + [step * n / 2, 0], np.full(wall_points, 5.0)]
    else:
        P = np.c_[rng.uniform(-4, span - 4, wall_points), rng.uniform(-2.4, 2.4, wall_points), np.full(wall_points, 5.0)]
    X = P[None] + T[:, None, :3, 3]  # n x P x 3 camera frame (no rotation)
    u = 100 * X[..., 0] / X[..., 2] + 64
    v = 100 * X[..., 1] / X[..., 2] + 48
    ov, op = np.nonzero((u >= 0) & (u < 128) & (v >= 0) & (v < 96))
    return T, np.tile([4.0, 6.0], (n, 1)), perm.astype(np.int64), P, ov, op, K, sizes, perm


def _angle(step: float, frames: int) -> float:
    """Triangulation angle (degrees) at depth 5 for cameras `frames` x `step` apart."""
    return float(np.degrees(np.arctan2(step * frames, 5.0)))


def test_sequence_takes_temporal_neighbours_on_a_video():
    """Few sparse points (noise tracks spread over random views): covisibility picks views far
    away in time; the sequence rule picks frames near in time that pass the baseline check."""
    from patchflow.service.scenes import ViewSelectionOptions, select_source_views

    rng = np.random.default_rng(3)
    n, step, S = 40, 0.2, 4  # 2.3 degrees per frame at depth 5
    T, ranges, frame, _, _, _, K, sizes, perm = _video(step, n, rng)
    P = 60
    pts = np.c_[rng.uniform(-2, 10, P), rng.uniform(-2, 2, P), np.full(P, 5.0)]
    ov = rng.integers(0, n, 4 * P)
    op = np.repeat(np.arange(P), 4)
    kw = dict(points3d=pts, obs_view=ov, obs_point=op, order=frame, K=K, sizes=sizes)
    covis, _ = select_source_views(T, ranges, S, **{**kw, "mode": "covisibility"})
    seq, scores = select_source_views(T, ranges, S, **{**kw, "mode": "sequence"})
    gap_seq = np.abs(perm[seq] - perm[:, None])
    gap_cov = np.abs(perm[np.maximum(covis, 0)] - perm[:, None])[covis >= 0]
    assert np.all(seq >= 0) and np.all(scores > 0)
    assert np.all(gap_seq <= ViewSelectionOptions().sequence_window), gap_seq
    assert np.median(gap_cov) > 8  # what covisibility does on the same points
    # without shared points, neighbours in both directions, the best angle (2 frames, 4.6 deg) first
    T2, r2, f2, *_ = _video(step, n, rng)
    p2, _ = select_source_views(T2, r2, S, order=f2, mode="sequence")
    mid = np.flatnonzero((f2 >= 5) & (f2 < n - 5))
    assert np.all((f2[p2[mid]] > f2[mid, None]).any(1) & (f2[p2[mid]] < f2[mid, None]).any(1))
    assert np.all(np.abs(f2[p2[mid, 0]] - f2[mid]) == 2)
    # "auto" is the sequence rule for an ordered capture with points, covisibility without order
    auto, _ = select_source_views(T, ranges, S, **{**kw, "mode": "auto"})
    np.testing.assert_array_equal(auto, seq)
    plain, _ = select_source_views(T, ranges, S, **{**kw, "mode": "auto", "order": None})
    np.testing.assert_array_equal(plain, covis)


def test_sequence_rejects_tiny_baselines():
    """A slow camera (0.57 degrees per frame): the nearest frame is never a source, every
    source's angle is at least min_triangulation_angle_deg."""
    from patchflow.service.scenes import ViewSelectionOptions, select_source_views

    rng = np.random.default_rng(5)
    n, step = 60, 0.05
    T, ranges, frame, *_ = _video(step, n, rng)
    perm = frame
    opts = ViewSelectionOptions()
    pairs, _ = select_source_views(T, ranges, 4, order=frame, mode="sequence", options=opts)
    gap = np.abs(perm[pairs] - perm[:, None])
    assert np.all(pairs >= 0)
    angles = np.degrees(np.arctan2(step * gap, 5.0))
    assert np.all(angles >= opts.min_triangulation_angle_deg) and np.all(gap >= 2), gap
    assert np.all(gap <= opts.sequence_window)
    # a larger minimum angle pushes the sources out further; a tiny one lets near frames in
    far, _ = select_source_views(T, ranges, 4, order=frame, mode="sequence",
                                 options=ViewSelectionOptions(min_triangulation_angle_deg=_angle(step, 6.5),
                                                              sequence_target_angle_deg=_angle(step, 7)))
    assert np.all(np.abs(perm[far] - perm[:, None])[far >= 0] >= 7)
    near, _ = select_source_views(T, ranges, 4, order=frame, mode="sequence",
                                  options=ViewSelectionOptions(min_triangulation_angle_deg=0.1,
                                                               sequence_target_angle_deg=0.6))
    assert np.median(np.abs(perm[near] - perm[:, None])[:, 0]) == 1


def test_sequence_uses_covisibility_where_points_are_dense():
    """Dense, well spread points: the sequence rule keeps exactly the covisibility choice;
    the same number of points clustered in one patch of the image counts as sparse."""
    from patchflow.service.scenes import covisible_sources, select_source_views

    rng = np.random.default_rng(7)
    n, step, S = 30, 0.3, 4
    T, ranges, frame, P, ov, op, K, sizes, perm = _video(step, n, rng, wall_points=3000)
    assert np.bincount(ov, minlength=n).min() >= 100
    kw = dict(points3d=P, obs_view=ov, obs_point=op, order=frame, K=K, sizes=sizes, mode="sequence")
    seq, seq_scores = select_source_views(T, ranges, S, **kw)
    centers = np.stack([camera_center(t) for t in T])
    want, want_scores = covisible_sources(ov, op, P, centers, S)
    np.testing.assert_array_equal(seq, want)
    np.testing.assert_array_equal(seq_scores, want_scores)  # shared-point counts, not angle priors
    # clustered: enough points, but all in one cell of the 4 x 4 grid -> the temporal rule
    Tc, rc, fc, Pc, ovc, opc, Kc, szc, pc = _video(step, n, rng, wall_points=3000, clustered=True)
    counts = np.bincount(ovc, minlength=n)
    seen = counts >= 100
    assert seen.sum() >= 5
    kw_c = dict(points3d=Pc, obs_view=ovc, obs_point=opc, order=fc, mode="sequence")
    seq_c, _ = select_source_views(Tc, rc, S, K=Kc, sizes=szc, **kw_c)
    cov_c, _ = covisible_sources(ovc, opc, Pc, np.stack([camera_center(t) for t in Tc]), S)
    gap = lambda p: np.abs(pc[p[seen]] - pc[seen, None])[p[seen] >= 0]  # noqa: E731
    assert gap(cov_c).max() > 8  # every view sees every point: covisibility ties go by index
    assert np.all(gap(seq_c) <= 8)  # the sequence rule stays in the temporal window
    # without intrinsics the spread is not checked: dense by count, covisibility again
    seq_nok, _ = select_source_views(Tc, rc, S, **kw_c)
    np.testing.assert_array_equal(seq_nok[seen], cov_c[seen])


def test_capture_order_and_spec_option(tmp_path: Path):
    """Frame numbers from names; `scene.view_selection: sequence` on unnumbered names is an
    error naming the field; 'covisibility' gives today's pairs."""
    from patchflow.service.scenes import capture_order

    np.testing.assert_array_equal(capture_order(["00012.png", "frame_3.jpg", "templeSR0001.png"]), [12, 3, 1])
    assert capture_order(["a.png", "b1.png"]) is None
    assert capture_order(["x1.png", "y1.png"]) is None  # repeated frame number: not a sequence
    from patchflow.service.scenes import select_source_views
    from patchflow.service.job.spec import spec_from_dict

    root = make_colmap_scene(tmp_path / "s", n=5)
    d = colmap_spec(root, num_source_views=2).model_dump(mode="json")
    raw = read_colmap(colmap_spec(root).scene, root)
    for mode in ("covisibility", "sequence"):
        d["scene"]["view_selection"] = mode
        meta = read_scene(spec_from_dict(d)).meta
        want, _ = select_source_views(raw.cam_T_world, meta.depth_ranges, 2, points3d=raw.points3d,
                                      obs_view=raw.obs_view, obs_point=raw.obs_point,
                                      order=capture_order(raw.names), mode=mode, K=raw.K,
                                      sizes=raw.original_sizes)
        np.testing.assert_array_equal(meta.pairs, want)
    for i in range(5):
        (root / "images" / f"im{i:02d}.png").rename(root / "images" / f"im{chr(97 + i)}.png")
    txt = (root / "sparse" / "images.txt").read_text()
    for i in range(5):
        txt = txt.replace(f"im{i:02d}.png", f"im{chr(97 + i)}.png")
    (root / "sparse" / "images.txt").write_text(txt)
    with pytest.raises(PatchflowInputError, match="view_selection"):
        read_scene(spec_from_dict(d))
    with pytest.raises(PatchflowInputError, match="scene.view_selection"):
        spec_from_dict({**d, "scene": {**d["scene"], "view_selection": "time"}})


def _write_video_model(root: Path, n: int, step: float, rng, tracks: int = 60, track_len: int = 4) -> np.ndarray:
    """A COLMAP text model of a video: frame f (image '{f:05d}.png') centred at x = step * f
    looking along +z (tiny textured images, the `_video` camera), image ids in shuffled order;
    `tracks` sparse points on a wall at z = 5, each observed by `track_len` random frames that
    see it (poor tracking: long gaps in time). Returns the frame number of each image id - 1."""
    from tests.scene_builders import texture

    frames = rng.permutation(n)
    (root / "images").mkdir(parents=True)
    (root / "sparse").mkdir()
    (fx, _, cx), (_, fy, cy) = _K_SEQ[:2]
    h, w = _HW_SEQ
    (root / "sparse" / "cameras.txt").write_text(f"1 PINHOLE {w} {h} {fx} {fy} {cx + 0.5} {cy + 0.5}\n")
    span = step * n
    P = np.c_[rng.uniform(0, span, tracks), rng.uniform(-2, 2, tracks), np.full(tracks, 5.0)]
    obs: list[list[str]] = [[] for _ in range(n)]
    pt_lines = []
    for p, X in enumerate(P):
        u = fx * (X[0] - step * frames) / X[2] + cx  # per image id
        v = fy * X[1] / X[2] + cy
        seen = np.flatnonzero((u >= 0) & (u < w - 1))
        track = []
        for i in rng.choice(seen, min(track_len, seen.size), replace=False):
            track.append(f"{i + 1} {len(obs[i])}")
            obs[i].append(f"{u[i] + 0.5} {v + 0.5} {p + 1}")
        pt_lines.append(f"{p + 1} {X[0]} {X[1]} {X[2]} 128 128 128 0.5 " + " ".join(track))
    img_lines = []
    for i, f in enumerate(frames):
        name = f"{f:05d}.png"
        cv2.imwrite(str(root / "images" / name), texture(h, w, int(f)))
        img_lines += [f"{i + 1} 1 0 0 0 {-step * f} 0 0 1 {name}", " ".join(obs[i])]
    (root / "sparse" / "images.txt").write_text("\n".join(img_lines) + "\n")
    (root / "sparse" / "points3D.txt").write_text("\n".join(pt_lines) + "\n")
    return frames


def test_default_selection_on_a_video_takes_temporal_neighbours(tmp_path: Path):
    """Issue 24: a video (frame-numbered names) whose few sparse points were tracked with long
    gaps. Covisibility (what every COLMAP scene got before `scene.view_selection`) picks
    sources far away in time; the default ('auto': sequence for frame-numbered names) picks
    frames within the temporal window that pass the baseline check."""
    from patchflow.service.scenes import ViewSelectionOptions
    from patchflow.service.job.spec import spec_from_dict

    n, step = 40, 0.2  # 2.3 degrees per frame at depth 5
    _write_video_model(tmp_path / "v", n, step, np.random.default_rng(11))
    spec = colmap_spec(tmp_path / "v", num_source_views=4, depth_range=[4.0, 6.0])
    meta = read_scene(spec).meta
    frame = np.array([int(Path(nm).stem) for nm in meta.names])
    gap = np.abs(frame[meta.pairs] - frame[:, None])
    assert np.all(meta.pairs >= 0)
    opts = ViewSelectionOptions()
    assert np.all(gap <= opts.sequence_window), gap
    assert np.all(np.degrees(np.arctan2(step * gap, 5.0)) >= opts.min_triangulation_angle_deg)
    # the same model with the old rule: sources far away in time
    d = spec.model_dump(mode="json")
    d["scene"]["view_selection"] = "covisibility"
    old = read_scene(spec_from_dict(d)).meta
    gap_old = np.abs(frame[old.pairs] - frame[:, None])[old.pairs >= 0]
    assert np.mean(gap_old > opts.sequence_window) > 0.25 and gap_old.max() > 2 * opts.sequence_window, gap_old


def test_sequence_fills_a_wide_baseline_window_from_covisibility():
    """A fast camera (21.8 degrees per frame) with a 25-degree cap: only the next frame on each
    side passes the baseline check. They come first; the other slots take covisible views, so
    no view gets fewer sources than covisibility gives it."""
    from patchflow.service.scenes import ViewSelectionOptions, covisible_sources, select_source_views

    rng = np.random.default_rng(13)
    n, step, S = 12, 2.0, 4
    T, ranges, frame, P, ov, op, K, sizes, perm = _video(step, n, rng, wall_points=200)
    assert np.bincount(ov, minlength=n).max() < ViewSelectionOptions().dense_min_points  # sparse
    opts = ViewSelectionOptions(sequence_max_angle_deg=25.0)
    seq, sc = select_source_views(T, ranges, S, points3d=P, obs_view=ov, obs_point=op, order=frame, K=K,
                                  sizes=sizes, mode="sequence", options=opts)
    assert np.all(sc[seq >= 0] > 0) and np.all(np.diff(sc, axis=1)[seq[:, 1:] >= 0] <= 0)  # best first
    cov, _ = covisible_sources(ov, op, P, np.stack([camera_center(t) for t in T]), S, opts)
    assert np.all((seq >= 0).sum(1) >= (cov >= 0).sum(1))
    assert np.any((seq >= 0).sum(1) > 2)  # more than the two neighbours the cap lets in
    for v in range(n):
        near = {u for u in range(n) if abs(int(perm[u]) - int(perm[v])) == 1}
        got = [int(j) for j in seq[v] if j >= 0]
        assert set(got[: len(near)]) == near, (v, got, near)
        assert set(got[len(near):]) <= set(cov[v].tolist())


def test_view_selection_store_hashes():
    """Stores made before scene.view_selection existed (covisibility for every COLMAP scene)
    keep their hash under `covisibility`; auto and sequence, which can choose other sources,
    hash differently so such a store is not resumed with other sources."""
    from patchflow.service.job.spec import spec_from_dict, spec_hash

    def h(**scene):
        # last_stage_window 'full': what every spec meant before that field (issue 26) existed
        return spec_hash(spec_from_dict({"name": "t", "scene": {"type": "colmap", "path": "/data/scene", **scene},
                                         "patchmatch": {"last_stage_window": "full"},
                                         "output": {"store": "/data/o.zarr"}}))

    # spec_hash of this spec computed by patchflow at ec8df0d, before the field existed.
    before = "249f7f384d5960520d7c72e4fa3d2cd75ff137642a13f901bf478b9d0103610d"
    assert h(view_selection="covisibility") == before
    assert len({h(), h(view_selection="sequence"), before}) == 3
