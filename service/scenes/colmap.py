"""COLMAP sparse models: a line-by-line validator of the text format (errors name file, line
and field), a fast points3D.bin reader, and `read_colmap`, which reads a model with pycolmap
into a `RawScene` (pinhole and radial/OpenCV cameras, COLMAP's (0.5, 0.5) pixel centre moved
to patchflow's (0, 0), image headers probed, image paths confined to the scene).

No view selection and no working-resolution scaling here (`views.py`, `reader.py`).
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from patchflow.service.scenes.paths import (
    confine_image,
    find_model_dir,
    imgs_file_of,
    resolve_dir,
    scene_error,
    scene_folders,
)
from patchflow.service.scenes.checks import check_K, check_pose
from patchflow.service.scenes.images import probe_image
from patchflow.service.scenes.types import RawScene
from patchflow.service.job.spec import ColmapSource

log = logging.getLogger(__name__)

__all__ = [
    "COLMAP_MODELS",
    "PINHOLE_MODELS",
    "UNDISTORTED_MODELS",
    "read_colmap",
    "read_points3d_bin",
    "validate_colmap_text",
]

# COLMAP camera models: number of params, and whether patchflow takes them.
COLMAP_MODELS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "FULL_OPENCV": 12,
    "OPENCV_FISHEYE": 8,
    "FOV": 5,
    "SIMPLE_RADIAL_FISHEYE": 4,
    "RADIAL_FISHEYE": 5,
    "THIN_PRISM_FISHEYE": 12,
    "RAD_TAN_THIN_PRISM_FISHEYE": 16,
}
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
UNDISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")  # done here with cv2


def _data_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise scene_error("not a UTF-8 text file", path) from None
    except OSError as e:
        raise scene_error(f"cannot read: {e}", path) from None
    return [(i + 1, ln) for i, ln in enumerate(text.splitlines())]


def _num(tok: str, path: Path, lineno: int, field: str, kind=float):
    try:
        v = kind(tok)
    except ValueError:
        raise scene_error(f"line {lineno}: '{tok}' is not a valid {kind.__name__}", path, field) from None
    if kind is float and not math.isfinite(v):
        raise scene_error(f"line {lineno}: value is {tok} (must be finite)", path, field)
    return v


def validate_colmap_text(model: Path) -> None:
    """Check a COLMAP text model line by line so errors name file, line and field.

    pycolmap's own text reader raises generic errors (or worse) on malformed input.
    """
    cams_p, imgs_p, pts_p = model / "cameras.txt", model / "images.txt", model / "points3D.txt"
    for p in (cams_p, imgs_p, pts_p):
        if not p.is_file():
            raise scene_error("file of the COLMAP text model is missing", p)
    cam_ids = _validate_cameras_txt(cams_p)
    img_ids, obs_refs = _validate_images_txt(imgs_p, cam_ids)
    pt_ids = _validate_points3d_txt(pts_p, img_ids)
    for lineno, iid, pids in obs_refs:
        for pid in pids:
            if pid == -1 or pid in pt_ids:
                continue
            raise scene_error(
                f"line {lineno}: image {iid} observes point {pid}, which is not in points3D.txt",
                imgs_p,
                "POINT3D_ID",
            )


def _validate_cameras_txt(cams_p: Path) -> set[int]:
    """Camera ids of a valid cameras.txt (known model, positive size and focal lengths)."""
    cam_ids: set[int] = set()
    for lineno, ln in _data_lines(cams_p):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        if len(tok) < 4:
            raise scene_error(f"line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", cams_p, "MODEL")
        cid = _num(tok[0], cams_p, lineno, "CAMERA_ID", int)
        if cid in cam_ids:
            raise scene_error(f"line {lineno}: camera {cid} is defined twice", cams_p, "CAMERA_ID")
        model_name = tok[1]
        if model_name not in COLMAP_MODELS:
            raise scene_error(f"line {lineno}: unknown camera model '{model_name}'", cams_p, "MODEL")
        w = _num(tok[2], cams_p, lineno, "WIDTH", int)
        h = _num(tok[3], cams_p, lineno, "HEIGHT", int)
        if w <= 0 or h <= 0:
            raise scene_error(f"line {lineno}: image size must be positive, got {w}x{h}", cams_p, "WIDTH")
        want = COLMAP_MODELS[model_name]
        if len(tok) - 4 != want:
            raise scene_error(
                f"line {lineno}: {model_name} takes {want} params, got {len(tok) - 4}", cams_p, "PARAMS"
            )
        params = [_num(t, cams_p, lineno, "PARAMS") for t in tok[4:]]
        nfoc = 1 if model_name.startswith("SIMPLE") or model_name in ("RADIAL", "FOV") else 2
        if model_name in ("RADIAL_FISHEYE",):
            nfoc = 1
        if any(f <= 0 for f in params[:nfoc]):
            raise scene_error(f"line {lineno}: focal length must be > 0, got {params[:nfoc]}", cams_p, "PARAMS")
        cam_ids.add(cid)
    if not cam_ids:
        raise scene_error("no cameras in the model (empty sparse model)", cams_p, "CAMERA_ID")
    return cam_ids


def _validate_images_txt(imgs_p: Path, cam_ids: set[int]) -> tuple[dict[int, int], list[tuple[int, int, list[int]]]]:
    """(image id -> number of points2D, (line, image id, point3D ids) per POINTS2D line) of a
    valid images.txt whose cameras are `cam_ids` (at least two images, unique names)."""
    lines = _data_lines(imgs_p)
    img_ids: dict[int, int] = {}  # image id -> number of points2D
    names: set[str] = set()
    obs_refs: list[tuple[int, int, list[int]]] = []  # (lineno, image id, point3D ids)
    i = 0
    while i < len(lines):
        lineno, ln = lines[i]
        s = ln.strip()
        i += 1
        if not s or s.startswith("#"):
            continue
        tok = s.split(None, 9)
        if len(tok) < 10:
            raise scene_error(
                f"line {lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", imgs_p, "NAME"
            )
        iid = _num(tok[0], imgs_p, lineno, "IMAGE_ID", int)
        if iid in img_ids:
            raise scene_error(f"line {lineno}: image id {iid} is defined twice", imgs_p, "IMAGE_ID")
        q = np.array([_num(t, imgs_p, lineno, "QVEC") for t in tok[1:5]])
        for t in tok[5:8]:
            _num(t, imgs_p, lineno, "TVEC")
        qn = float(np.linalg.norm(q))
        if abs(qn - 1.0) > 1e-3:
            raise scene_error(
                f"line {lineno}: rotation quaternion has norm {qn:.6g}, not 1 (not a rotation)",
                imgs_p,
                "QVEC",
            )
        cid = _num(tok[8], imgs_p, lineno, "CAMERA_ID", int)
        if cid not in cam_ids:
            raise scene_error(f"line {lineno}: camera {cid} does not exist in cameras.txt", imgs_p, "CAMERA_ID")
        name = tok[9].strip()
        if name in names:
            raise scene_error(f"line {lineno}: image name '{name}' appears twice", imgs_p, "NAME")
        names.add(name)
        # The POINTS2D line follows directly (it may be empty).
        npts = 0
        if i < len(lines):
            plineno, pl = lines[i]
            i += 1
            ptok = pl.split()
            if len(ptok) % 3 != 0:
                raise scene_error(
                    f"line {plineno}: POINTS2D must be (X, Y, POINT3D_ID) triples, got {len(ptok)} values",
                    imgs_p,
                    "POINTS2D",
                )
            obs_refs.append((plineno, iid, _points2d_ids(ptok, imgs_p, plineno)))
            npts = len(ptok) // 3
        img_ids[iid] = npts
    if not img_ids:
        raise scene_error("no images in the model (empty sparse model)", imgs_p, "IMAGE_ID")
    if len(img_ids) == 1:
        raise scene_error(
            f"the sparse model has one view only ('{next(iter(names))}'); multi-view stereo needs "
            "at least two posed images that overlap",
            imgs_p,
            "IMAGE_ID",
        )
    return img_ids, obs_refs


def _points2d_ids(ptok: list[str], imgs_p: Path, plineno: int) -> list[int]:
    """POINT3D_IDs of one POINTS2D line (X, Y, POINT3D_ID triples), X and Y checked finite."""
    try:  # fast path: the whole line at once; any bad token -> the checks one by one
        pids = list(map(int, ptok[2::3]))
        if all(map(math.isfinite, map(float, ptok[0::3]))) and all(map(math.isfinite, map(float, ptok[1::3]))):
            return pids
    except ValueError:
        pass
    pids = []
    for k in range(0, len(ptok), 3):
        _num(ptok[k], imgs_p, plineno, "POINTS2D")
        _num(ptok[k + 1], imgs_p, plineno, "POINTS2D")
        pids.append(_num(ptok[k + 2], imgs_p, plineno, "POINT3D_ID", int))
    return pids


def _validate_points3d_txt(pts_p: Path, img_ids: dict[int, int]) -> set[int]:
    """Point ids of a valid points3D.txt whose tracks name images of `img_ids` and their points2D."""
    pt_ids: set[int] = set()
    for lineno, ln in _data_lines(pts_p):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        if len(tok) < 8 or (len(tok) - 8) % 2 != 0:
            raise scene_error(
                f"line {lineno}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] (IMAGE_ID, POINT2D_IDX pairs)",
                pts_p,
                "TRACK",
            )
        pid = _num(tok[0], pts_p, lineno, "POINT3D_ID", int)
        if pid in pt_ids:
            raise scene_error(f"line {lineno}: point {pid} is defined twice", pts_p, "POINT3D_ID")
        for t in tok[1:4]:
            _num(t, pts_p, lineno, "XYZ")
        try:  # fast path: the whole track at once; anything wrong -> the checks one by one
            ok = all(0 <= i < img_ids.get(t, 0) for t, i in zip(map(int, tok[8::2]), map(int, tok[9::2])))
        except ValueError:
            ok = False
        for k in range(8, len(tok), 2) if not ok else ():
            tid = _num(tok[k], pts_p, lineno, "TRACK", int)
            idx = _num(tok[k + 1], pts_p, lineno, "TRACK", int)
            if tid not in img_ids:
                raise scene_error(f"line {lineno}: track names image {tid}, which does not exist", pts_p, "TRACK")
            if not (0 <= idx < img_ids[tid]):
                raise scene_error(
                    f"line {lineno}: track names point2D {idx} of image {tid}, which has {img_ids[tid]}",
                    pts_p,
                    "TRACK",
                )
        pt_ids.add(pid)
    return pt_ids


def _colmap_camera(cam, path: Path, field: str):
    """(K (3,3) (0,0)-convention at the file resolution, cv2 distortion or None) of a pycolmap camera."""
    model = cam.model.name
    p = np.asarray(cam.params, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise scene_error(f"camera {cam.camera_id}: params contain NaN or infinite values", path, field)
    if model not in PINHOLE_MODELS + UNDISTORTED_MODELS:
        raise scene_error(
            f"camera {cam.camera_id}: model {model} is not supported; undistort the images first "
            "with COLMAP's image_undistorter (it writes a PINHOLE model)",
            path,
            field,
        )
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        fx, fy, cx, cy = p[:4]
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    check_K(K, path, f"{field} (camera {cam.camera_id})")
    dist = None
    if model == "SIMPLE_RADIAL":
        dist = np.array([p[3], 0.0, 0.0, 0.0])
    elif model == "RADIAL":
        dist = np.array([p[3], p[4], 0.0, 0.0])
    elif model == "OPENCV":
        dist = p[4:8].copy()
    elif model == "FULL_OPENCV":
        dist = p[4:12].copy()
    if dist is not None and not np.any(dist != 0):
        dist = None
    return K, dist



def _points_from_reconstruction(rec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (P,3) float64, track image ids (O,), track point indices (O,)) from pycolmap, by point id."""
    P = rec.num_points3D()
    pts = np.zeros((P, 3))
    ti: list[int] = []
    tp: list[int] = []
    for k, (_, pt) in enumerate(sorted(rec.points3D.items(), key=lambda kv: kv[0])):
        pts[k] = pt.xyz
        for el in pt.track.elements:
            ti.append(el.image_id)
            tp.append(k)
    return pts, np.asarray(ti, dtype=np.int64), np.asarray(tp, dtype=np.int64)


def _gather(buf: np.ndarray, offsets: np.ndarray, nbytes: int, chunk: int = 1 << 20) -> np.ndarray:
    """(len(offsets), nbytes) uint8 rows buf[o : o + nbytes], in bounded-memory chunks."""
    out = np.empty((len(offsets), nbytes), dtype=np.uint8)
    ar = np.arange(nbytes)
    for a in range(0, len(offsets), chunk):
        out[a : a + chunk] = buf[offsets[a : a + chunk, None] + ar]
    return out


def read_points3d_bin(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fast reader of COLMAP points3D.bin (pycolmap's per-point access is ~4 us an observation).

    Returns xyz (P,3) float64 ordered by point id, track image ids (O,) int64, track point
    indices (O,) int64 (into xyz). Record: id u64, xyz 3 f64, rgb 3 u8, error f64, track length u64, (image id u32,
    point2D idx u32) per element.
    """
    data = path.read_bytes()
    buf = np.frombuffer(data, dtype=np.uint8)
    if len(data) < 8:
        raise scene_error("file is truncated", path, "POINT3D_ID")
    n = int.from_bytes(data[:8], "little")
    starts = np.empty(n, dtype=np.int64)
    lengths = np.empty(n, dtype=np.int64)
    off = 8
    from_bytes = int.from_bytes
    size = len(data)
    for i in range(n):
        if off + 51 > size:
            raise scene_error(f"file is truncated at point {i} of {n}", path, "TRACK")
        L = from_bytes(data[off + 43 : off + 51], "little")
        starts[i] = off
        lengths[i] = L
        off += 51 + 8 * L
    if off > size:
        raise scene_error(f"file is truncated (tracks of {n} points need {off} bytes, file has {size})", path, "TRACK")
    ids = _gather(buf, starts, 8).view("<u8").reshape(-1)
    rank = np.empty(n, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    rank[order] = np.arange(n)
    xyz = _gather(buf, starts[order] + 8, 24).view("<f8").reshape(n, 3).astype(np.float64)
    total = int(lengths.sum())
    if total:
        point_of = np.repeat(np.arange(n, dtype=np.int64), lengths)
        first = np.repeat(starts + 51, lengths)
        k_in = np.arange(total) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        el = first + 8 * k_in
        img = _gather(buf, el, 4).view("<u4").reshape(-1).astype(np.int64)
    else:
        point_of = np.zeros(0, np.int64)
        img = np.zeros(0, np.int64)
    return xyz, img, rank[point_of]


def read_colmap(src: ColmapSource, root: Path) -> RawScene:
    """The COLMAP model of `src` (scene folder `root`) as a RawScene: posed images sorted by
    name, cameras at the files' resolution, image headers probed, sparse points and tracks.
    Text models are validated line by line first; unposed images are left out with a warning.
    """
    import pycolmap

    model = find_model_dir(src, root)
    has_bin = all((model / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D"))
    if not has_bin:
        validate_colmap_text(model)
    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as e:  # noqa: BLE001 - pycolmap raises assorted types
        raise scene_error(f"pycolmap cannot read the sparse model: {e}", model, "scene.sparse_dir") from None
    if rec.num_images() == 0:
        raise scene_error("the sparse model has no images (empty sparse model)", imgs_file_of(model), "IMAGE_ID")
    images_dir = resolve_dir(root, src.images_dir)
    if not images_dir.is_dir():
        raise scene_error("image folder does not exist", images_dir, "scene.images_dir")
    cams_file = model / ("cameras.bin" if has_bin else "cameras.txt")
    imgs_file = model / ("images.bin" if has_bin else "images.txt")
    folders = scene_folders(root, images_dir)

    images = _posed_images(rec, model, imgs_file)
    names = [im.name for im in images]
    K, cam_T_world, sizes, distortion, paths = _colmap_views(rec, images, images_dir, folders, cams_file, imgs_file)
    view_of_image = {im.image_id: v for v, im in enumerate(images)}
    pts, ov, op = _colmap_observations(rec, model, has_bin, view_of_image)
    P = len(pts)
    return RawScene(
        names=names,
        image_paths=paths,
        K=K,
        cam_T_world=cam_T_world,
        original_sizes=sizes,
        distortion=distortion,
        points3d=pts if P else None,
        obs_view=np.asarray(ov, dtype=np.int64),
        obs_point=np.asarray(op, dtype=np.int64),
    )


def _posed_images(rec, model: Path, imgs_file: Path) -> list:
    """The model's posed pycolmap images sorted by name (unposed ones left out with a
    warning); at least two, with unique names."""
    images = sorted(rec.images.values(), key=lambda im: im.name)
    unposed = [im.name for im in images if not im.has_pose]
    if unposed:
        log.warning("%d image(s) without a pose (not registered) are ignored: %s", len(unposed), unposed[:5])
        images = [im for im in images if im.has_pose]
        if not images:
            raise scene_error("no image of the sparse model has a pose (none registered)", imgs_file_of(model), "QVEC")
    if len(images) == 1:
        extra = f" ({len(unposed)} other image(s) have no pose)" if unposed else ""
        raise scene_error(
            f"the sparse model has one view only ('{images[0].name}'){extra}; multi-view stereo "
            "needs at least two posed images that overlap",
            imgs_file,
            "IMAGE_ID",
        )
    names = [im.name for im in images]
    dup = {n for n in names if names.count(n) > 1} if len(set(names)) != len(names) else set()
    if dup:
        raise scene_error(f"image name(s) {sorted(dup)} appear more than once", imgs_file, "NAME")
    return images


def _colmap_views(rec, images: list, images_dir: Path, folders: list[Path], cams_file: Path, imgs_file: Path):
    """(K (N,3,3), cam_T_world (N,4,4), sizes (N,2) (H,W), distortion, image paths) of the
    posed images, each camera and pose checked, each image confined and its header probed."""
    N = len(images)
    K = np.zeros((N, 3, 3))
    cam_T_world = np.tile(np.eye(4), (N, 1, 1))
    sizes = np.zeros((N, 2), dtype=np.int64)
    distortion: list = []
    paths: list[Path] = []
    cam_cache: dict[int, tuple] = {}
    for v, im in enumerate(images):
        if not rec.exists_camera(im.camera_id):
            raise scene_error(f"image '{im.name}' uses camera {im.camera_id}, which does not exist", imgs_file, "CAMERA_ID")
        cam = rec.cameras[im.camera_id]
        if im.camera_id not in cam_cache:
            cam_cache[im.camera_id] = _colmap_camera(cam, cams_file, "PARAMS")
        Kv, dist = cam_cache[im.camera_id]
        M = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        cam_T_world[v, :3, :4] = M
        check_pose(cam_T_world[v], imgs_file, f"QVEC/TVEC of image '{im.name}'")
        K[v] = Kv
        distortion.append(None if dist is None else (Kv.copy(), dist))
        path = confine_image(im.name, images_dir / im.name, folders, imgs_file, "NAME")
        hw = probe_image(path)
        if hw != (cam.height, cam.width):
            raise scene_error(
                f"image is {hw[1]}x{hw[0]} but camera {im.camera_id} says {cam.width}x{cam.height}",
                path,
                "WIDTH/HEIGHT",
            )
        sizes[v] = hw
        paths.append(path)
    return K, cam_T_world, sizes, distortion, paths


def _colmap_observations(rec, model: Path, has_bin: bool, view_of_image: dict[int, int]):
    """(points (P,3) world, obs_view (O,), obs_point (O,)): the sparse points by id and the
    observations of them by posed views (tracks of other images dropped)."""
    pts_bin = model / "points3D.bin"
    if has_bin:
        pts, track_img, track_pt = read_points3d_bin(pts_bin)
    else:
        pts, track_img, track_pt = _points_from_reconstruction(rec)
    P = len(pts)
    # image id -> view index (-1: not a view, e.g. unregistered), as a lookup table
    max_id = max(max(view_of_image), int(track_img.max()) if track_img.size else 0)
    view_lut = np.full(max_id + 1, -1, dtype=np.int64)
    for iid, v in view_of_image.items():
        view_lut[iid] = v
    ov_all = view_lut[track_img] if track_img.size else np.zeros(0, np.int64)
    keep = ov_all >= 0
    ov = ov_all[keep]
    op = track_pt[keep]
    if P and not np.all(np.isfinite(pts)):
        raise scene_error("sparse points contain NaN or infinite coordinates", model / "points3D", "XYZ")
    return pts, ov, op

