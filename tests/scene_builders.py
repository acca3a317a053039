"""Tiny scene builders and checks shared by the scene tests (tests/test_scenes_*.py), the
bad-input tests (tests/test_bad_input.py breaks these scenes in many ways) and test_spec.py.

Synthetic COLMAP and MVSNet folders in tmp_path, the real scenes of ../shared/data with their
expected sizes, and `check_meta`, the invariants every read scene satisfies. Not a test module.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from patchflow.service.job.spec import spec_from_dict
from tests.conftest import require_scene


def texture(h: int, w: int, seed: int) -> np.ndarray:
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
        cv2.imwrite(str(root / "images" / name), texture(h, w, i))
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
        cv2.imwrite(str(root / "images" / f"{i:08d}.png"), texture(h, w, i))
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


def check_meta(meta, n_views: int, max_px: int):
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


def real_spec(root: Path, kind: str, **kw):
    scene = {"type": kind, "path": str(root)}
    if kind == "mvsnet":
        scene["images_dir"] = "../dtu_scan24/images"
    return spec_from_dict({"name": "real", "scene": scene, "output": {"store": "/tmp/unused.zarr"}, **kw})


def make_frame_mvsnet_scene(root: Path, frames=(3, 7, 12, 20), h: int = 24, w: int = 32, ext: str = ".jpg") -> Path:
    """An MVSNet folder numbered by frame (00000003.jpg, 00000003_cam.txt, ...), whose
    pair.txt lists all frames but the last and gives the third zero sources (as PatchmatchNet
    and colmap2mvsnet writers do)."""
    K, poses, _ = synthetic_rig(len(frames), h, w)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "cams").mkdir(exist_ok=True)
    for k, (fid, T) in enumerate(zip(frames, poses)):
        cv2.imwrite(str(root / "images" / f"{fid:08d}{ext}"), texture(h, w, k))
        ext_m = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in T)
        intr = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in K)
        (root / "cams" / f"{fid:08d}_cam.txt").write_text(f"extrinsic\n{ext_m}\n\nintrinsic\n{intr}\n\n3.0 0.05 64 6.15\n")
    a, b, c, d = frames
    (root / "pair.txt").write_text(
        f"3\n{a}\n3 {b} 90 {c} 80 {d} 70\n{b}\n3 {a} 90 {c} 85 {d} 60\n{c}\n0\n"
    )
    return root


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
