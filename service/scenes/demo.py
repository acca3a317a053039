"""Writes synthetic scenes (`pipeline.synthetic`) to disk as COLMAP or MVSNet workspaces.

Owns the on-disk form of the demo and test scenes: lossless PNG images, a COLMAP text model
(PINHOLE cameras, world-to-camera poses, observations and tracks) or the MVSNet layout (cam
files, pair.txt, ground-truth depth PFMs), and a demo job.yaml. It renders nothing itself.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from patchflow.pipeline.synthetic import SyntheticScene, make_scene, view_pairs
from patchflow.service.job.spec import apply_preset, spec_from_dict, spec_to_yaml

__all__ = [
    "rotmat_to_qvec",
    "write_colmap_scene",
    "write_mvsnet_scene",
    "write_demo_job",
    "write_pfm",
    "write_depth_png_mm",
]


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (4,) float64 (w, x, y, z), w >= 0, of a (3, 3) rotation matrix."""
    R = np.asarray(R, np.float64)
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s,
                      (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s,
                      (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s,
                      0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _f(x) -> str:
    """Shortest round-trip text of a float (numpy scalars print like Python floats)."""
    return repr(float(x))


def _write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def _names(scene: SyntheticScene, image_names: list[str] | None) -> list[str]:
    names = list(image_names) if image_names is not None else list(scene.names)
    if len(names) != scene.num_views or len(set(names)) != len(names):
        raise ValueError(f"need {scene.num_views} unique image names, got {names!r}")
    return names


def write_colmap_scene(scene: SyntheticScene, out_dir: str | Path,
                       image_names: list[str] | None = None) -> Path:
    """Write `scene` as a COLMAP workspace: out_dir/images/*.png and out_dir/sparse/*.txt.

    One PINHOLE camera per image with COLMAP's (0.5, 0.5) pixel-centre convention (cx + 0.5,
    cy + 0.5); images.txt has qvec (w, x, y, z) and tvec of world-to-camera and a POINTS2D line
    of the scene's sparse observations; points3D.txt has the tracks. Returns out_dir.
    """
    out = Path(out_dir)
    names = _names(scene, image_names)
    sparse = out / "sparse"
    sparse.mkdir(parents=True, exist_ok=True)
    H, W = scene.hw
    for name, img in zip(names, scene.images):
        _write_png(out / "images" / name, img)

    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {scene.num_views}"]
    for i in range(scene.num_views):
        K = scene.K[i]
        lines.append(f"{i + 1} PINHOLE {W} {H} {_f(K[0, 0])} {_f(K[1, 1])} "
                     f"{_f(K[0, 2] + 0.5)} {_f(K[1, 2] + 0.5)}")
    (sparse / "cameras.txt").write_text("\n".join(lines) + "\n")

    # tracks: point id -> list of (image_id, point2d_idx)
    tracks: dict[int, list[tuple[int, int]]] = {}
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {scene.num_views}"]
    for i in range(scene.num_views):
        T = scene.cam_T_world[i]
        q = rotmat_to_qvec(T[:3, :3])
        t = T[:3, 3]
        pose = " ".join(_f(x) for x in (*q, *t))
        lines.append(f"{i + 1} {pose} {i + 1} {names[i]}")
        ids = scene.obs_ids[i] if i < len(scene.obs_ids) else np.zeros(0, np.int64)
        uv = scene.obs_uv[i] if i < len(scene.obs_uv) else np.zeros((0, 2))
        parts = []
        for k, (pid, (u, v)) in enumerate(zip(ids, uv)):
            parts.append(f"{u + 0.5:.6f} {v + 0.5:.6f} {int(pid) + 1}")
            tracks.setdefault(int(pid), []).append((i + 1, k))
        lines.append(" ".join(parts))
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")

    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(tracks)}"]
    for pid in sorted(tracks):
        X = scene.sparse_points[pid]
        c = scene.sparse_colors[pid] if len(scene.sparse_colors) > pid else (128, 128, 128)
        track = " ".join(f"{img} {idx}" for img, idx in tracks[pid])
        xyz = " ".join(_f(x) for x in X)
        lines.append(f"{pid + 1} {xyz} {int(c[0])} {int(c[1])} {int(c[2])} 0.0 {track}")
    (sparse / "points3D.txt").write_text("\n".join(lines) + "\n")
    return out


def write_depth_png_mm(scene: SyntheticScene, out_dir: str | Path,
                       image_names: list[str] | None = None) -> Path:
    """Ground-truth depth as uint16 PNGs in millimetres (0 = no surface), one per image name
    with the extension .png, like a depth sensor's output (hololens_000_dev's depth_gt/).

    Scene units are taken as metres; depths beyond 65.535 are written as 0. Returns out_dir.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, d in zip(_names(scene, image_names), scene.depth):
        mm = np.round(np.asarray(d, np.float64) * 1000.0)
        mm[(mm > 65535) | ~np.isfinite(mm)] = 0
        if not cv2.imwrite(str(out / (Path(name).stem + ".png")), mm.astype(np.uint16)):
            raise OSError(f"could not write {out / name}")
    return out


def write_pfm(path: str | Path, image: np.ndarray) -> None:
    """Write a (H, W) or (H, W, 3) float32 array as little-endian PFM (rows bottom to top)."""
    arr = np.asarray(image, dtype="<f4")
    color = arr.ndim == 3
    h, w = arr.shape[:2]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(f"{'PF' if color else 'Pf'}\n{w} {h}\n-1.0\n".encode("ascii"))
        f.write(np.ascontiguousarray(np.flipud(arr)).tobytes())


def write_mvsnet_scene(scene: SyntheticScene, out_dir: str | Path, num_depth: int = 192,
                       num_sources: int = 10) -> Path:
    """Write `scene` in the MVSNet layout with ground truth, for training loaders.

    out_dir/images/%08d.png, cams/%08d_cam.txt (extrinsic world-to-camera, intrinsic in the
    (0, 0) pixel-centre convention, `depth_min depth_interval num_depth depth_max`), pair.txt
    (sources by shared sparse points) and depths/%08d.pfm (float32 camera z, 0 = no surface).
    Returns out_dir.
    """
    out = Path(out_dir)
    (out / "cams").mkdir(parents=True, exist_ok=True)
    pairs, scores = view_pairs(scene, num_sources=num_sources)
    for i in range(scene.num_views):
        _write_png(out / "images" / f"{i:08d}.png", scene.images[i])
        T, K = scene.cam_T_world[i], scene.K[i]
        dmin, dmax = (float(x) for x in scene.depth_ranges[i])
        interval = (dmax - dmin) / (num_depth - 1)
        text = ["extrinsic"]
        text += [" ".join(_f(x) for x in row) for row in T]
        text += ["", "intrinsic"]
        text += [" ".join(_f(x) for x in row) for row in K]
        text += ["", f"{_f(dmin)} {_f(interval)} {num_depth} {_f(dmax)}", ""]
        (out / "cams" / f"{i:08d}_cam.txt").write_text("\n".join(text))
        write_pfm(out / "depths" / f"{i:08d}.pfm", scene.depth[i])
    lines = [str(scene.num_views)]
    for i in range(scene.num_views):
        valid = [(int(j), float(s)) for j, s in zip(pairs[i], scores[i]) if j >= 0]
        lines.append(str(i))
        lines.append(" ".join([str(len(valid))] + [f"{j} {s:g}" for j, s in valid]))
    (out / "pair.txt").write_text("\n".join(lines) + "\n")
    return out


def write_demo_job(out_dir: str | Path, preset: str = "fast", *, num_views: int = 8,
                   height: int = 240, width: int = 320, seed: int = 0) -> Path:
    """Render the demo scene into out_dir/scene (COLMAP) and write out_dir/job.yaml.

    The job reads `scene/` and writes `job.zarr` next to job.yaml (paths relative to it), local
    compute, with `preset` ('fast', 'quality', 'paper', 'hr') applied. Returns the job.yaml path.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = make_scene("demo", num_views=num_views, height=height, width=width, seed=seed)
    write_colmap_scene(scene, out / "scene")
    spec = spec_from_dict(
        {
            "name": "demo",
            "scene": {"type": "colmap", "path": "scene"},
            "max_image_size_px": max(height, width),
            "output": {"store": "job.zarr"},
            "compute": {"mode": "local"},
        },
        source="<demo job>",
    )
    spec = apply_preset(spec, preset)
    # the demo renders at max(height, width): keep presets from asking for a larger size
    spec = spec.model_copy(update={"max_image_size_px": max(height, width)})
    path = out / "job.yaml"
    path.write_text(spec_to_yaml(spec))
    return path
