"""Evaluation against ground truth from files: reading clouds, meshes (sampled over their
area) and depth maps (.npy, .pfm, COLMAP .bin, 16-bit images), matching maps by file stem,
and the metrics of `pipeline/evaluation.py` over them. `patchflow eval` parses its options
and prints the tables; errors name the command's option.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from patchflow.service.errors import PatchflowInputError

__all__ = ["DEPTH_EXTS", "MESH_SUFFIXES", "depth_dirs", "eval_cloud", "eval_depth", "mesh_faces",
           "parse_thresholds", "read_cloud", "read_depth", "read_points"]

DEPTH_EXTS = (".npy", ".pfm", ".bin", ".png", ".tif", ".tiff", ".exr")


def parse_thresholds(text: str, field: str) -> list[float]:
    """'0.01,0.02' -> [0.01, 0.02]: positive numbers (PatchflowInputError naming `field`)."""
    try:
        vals = [float(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise PatchflowInputError(f"expected comma-separated numbers, got {text!r}", field=field) from None
    if any(v <= 0 for v in vals):
        raise PatchflowInputError(f"thresholds must be positive, got {text!r}", field=field)
    return vals


MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb", ".gltf")


def mesh_faces(path: Path) -> int:
    """Number of faces a mesh file declares (PLY: header only; others: read through Open3D);
    0 for point clouds."""
    suf = path.suffix.lower()
    if suf not in MESH_SUFFIXES:
        return 0
    if suf == ".ply":
        with open(path, "rb") as fh:
            for _ in range(512):
                line = fh.readline().decode("ascii", "replace").strip()
                if not line or line == "end_header":
                    break
                if line.startswith("element face"):
                    try:
                        return int(line.split()[2])
                    except (IndexError, ValueError):
                        return 0
        return 0
    from patchflow.storage.mesh_io import read_mesh

    try:
        return len(read_mesh(path)[1])
    except ValueError:
        return 0


def read_points(path: str | Path, field: str, mesh_samples: int) -> tuple[np.ndarray, bool]:
    """(points (M, 3) float64, is_mesh): a cloud's points, or `mesh_samples` points sampled
    uniformly over a mesh's area (seed 0)."""
    path = Path(path)
    if not path.is_file():
        raise PatchflowInputError("file not found", path=str(path), field=field)
    if mesh_faces(path) > 0:
        from patchflow.pipeline.meshing import sample_mesh
        from patchflow.storage.mesh_io import read_mesh

        try:
            v, f = read_mesh(path)
            return sample_mesh(v, f, mesh_samples, seed=0), True
        except ValueError as err:
            raise PatchflowInputError(f"cannot sample this mesh: {err}", path=str(path), field=field) from None
    return read_cloud(path, field), False


def read_cloud(path: str | Path, field: str) -> np.ndarray:
    """(M, 3) float64 points of a cloud file; PatchflowInputError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise PatchflowInputError("file not found", path=str(path), field=field)
    if path.suffix.lower() == ".npy":
        pts = np.load(path)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise PatchflowInputError(f"expected an (M, 3) array, got {pts.shape}", path=str(path), field=field)
        return np.asarray(pts[:, :3], dtype=np.float64)
    if path.suffix.lower() == ".ply":
        from patchflow.storage.export import read_ply

        try:
            return read_ply(path)["points"].astype(np.float64)
        except (ValueError, KeyError):
            pass  # faces before vertices, list properties...: let Open3D try
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, dtype=np.float64)
    if len(pts) == 0:
        raise PatchflowInputError("no points could be read", path=str(path), field=field)
    return pts


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float64 depth map of one file (values unscaled)."""
    from patchflow.storage.export import read_colmap_bin, read_pfm

    suf = path.suffix.lower()
    if suf == ".npy":
        a = np.load(path)
    elif suf == ".pfm":
        a = read_pfm(path)
    elif suf == ".bin":
        a = read_colmap_bin(path)
    else:
        import cv2

        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
        if a is None:
            raise PatchflowInputError("cannot read this depth image", path=str(path))
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise PatchflowInputError(f"expected an (H, W) depth map, got {a.shape}", path=str(path))
    return a


def _depth_files(folder: Path, field: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise PatchflowInputError("folder not found", path=str(folder), field=field)
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in DEPTH_EXTS:
            key = p.name.split(".")[0]  # '00003.png.geometric.bin' -> '00003'
            if p.suffix.lower() == ".bin" and key in out and ".geometric." not in p.name:
                continue  # prefer COLMAP's geometric over photometric maps
            out[key] = p
    return out


def depth_dirs(depth_dir: str | Path) -> dict[str, Path]:
    """Which predicted maps to score: {'filtered': depth/, 'raw': depth_raw/} for an export
    folder or its depth/ folder (when depth_raw/ lies beside it), else {'depth': the folder}."""
    d = Path(depth_dir)
    if (d / "depth").is_dir() and (d / "depth_raw").is_dir():
        return {"raw": d / "depth_raw", "filtered": d / "depth"}
    if d.name == "depth" and (d.parent / "depth_raw").is_dir():
        return {"raw": d.parent / "depth_raw", "filtered": d}
    return {"depth": d}


def eval_depth(depth_dir: str | Path, gt_depth_dir: str | Path, *, gt_scale: float = 1.0,
               pred_scale: float = 1.0, depth_thresholds: str = "0.01,0.02,0.05",
               rel_thresholds: str = "0.01,0.02,0.05") -> dict:
    """Depth metrics (`pipeline.evaluation.DepthMetrics`) of the maps in `depth_dir` against
    those in `gt_depth_dir` with the same file stem (values times pred_scale / gt_scale,
    predictions resized nearest to the gt grid), plus missing_predictions (gt stems without a
    prediction). Thresholds: comma-separated, scene units after scaling / relative."""
    from patchflow.pipeline.evaluation import DepthMetrics
    from patchflow.storage.export import resize_nearest

    pred_files = _depth_files(Path(depth_dir), "--depth-dir")
    gt_files = _depth_files(Path(gt_depth_dir), "--gt-depth-dir")
    common = sorted(set(pred_files) & set(gt_files))
    if not common:
        raise PatchflowInputError(f"no file stem in common with {gt_depth_dir}", path=str(depth_dir),
                                  field="--depth-dir")
    acc = DepthMetrics(parse_thresholds(depth_thresholds, "--depth-thresholds"),
                       parse_thresholds(rel_thresholds, "--rel-thresholds"))
    for key in common:
        gt = read_depth(gt_files[key]) * gt_scale
        pred = read_depth(pred_files[key]) * pred_scale
        if pred.shape != gt.shape:
            pred = resize_nearest(pred, gt.shape)
        acc.add(pred, gt)
    res = acc.result()
    res["missing_predictions"] = sorted(set(gt_files) - set(pred_files))
    return res


def eval_cloud(cloud: str | Path, gt_cloud: str | Path, *, thresholds: str = "0.02,0.05",
               mesh_samples: int = 0, max_points: int = 0) -> dict:
    """ETH3D-style cloud metrics (`pipeline.evaluation.cloud_metrics`) of `cloud` against
    `gt_cloud` at each comma-separated threshold (scene units). Either side may be a mesh,
    sampled uniformly (mesh_samples points; 0: as many as the other side has, at least
    100 000); max_points > 0 keeps a random subset of each side (seed 0)."""
    from patchflow.pipeline.evaluation import cloud_metrics

    n_samples = int(mesh_samples or 0)
    pred_is_mesh = mesh_faces(Path(cloud)) > 0 if Path(cloud).is_file() else False
    gt_is_mesh = mesh_faces(Path(gt_cloud)) > 0 if Path(gt_cloud).is_file() else False
    if n_samples <= 0:  # a mesh gets as many samples as the other side has points (>= 100k)
        n_samples = 100_000
        if pred_is_mesh and not gt_is_mesh:
            n_samples = max(n_samples, len(read_cloud(gt_cloud, "--gt-cloud")))
        elif gt_is_mesh and not pred_is_mesh:
            n_samples = max(n_samples, len(read_cloud(cloud, "--cloud")))
    pred, _ = read_points(cloud, "--cloud", n_samples)
    gt, _ = read_points(gt_cloud, "--gt-cloud", n_samples)
    rng = np.random.default_rng(0)
    if max_points and len(pred) > max_points:
        pred = pred[rng.choice(len(pred), max_points, replace=False)]
    if max_points and len(gt) > max_points:
        gt = gt[rng.choice(len(gt), max_points, replace=False)]
    return cloud_metrics(pred, gt, parse_thresholds(thresholds, "--thresholds"))
