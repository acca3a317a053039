"""Scene readers: COLMAP (via pycolmap) and MVSNet layouts into one `SceneMeta`.

Owns everything between the files a user points at and the working-resolution cameras:
validation of every file (bad input raises PatchflowInputError naming the file and field),
pixel-convention conversion (COLMAP's top-left pixel centre is (0.5, 0.5), patchflow's is
(0, 0)), lens undistortion of COLMAP's radial/OpenCV models into pinhole, downsizing to
`max_image_size_px`, view selection and per-view depth ranges. It writes nothing; the
importer (`service/importer.py`) copies the result into the store.
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse as sp

from pipeline.camera import camera_center, scale_intrinsics
from pipeline.types import SceneMeta
from service.errors import PatchflowInputError
from service.scene_paths import (  # noqa: F401 - re-exported: check_image_paths, IMAGE_EXTS
    IMAGE_EXTS,
    _confine_image,
    _err,
    _ext_rank,
    _find_model_dir,
    _mvsnet_images,
    _resolve_dir,
    _scene_folders,
    check_image_paths,
    imgs_file_of,
)
from service.spec import ColmapSource, JobSpec, MvsnetSource

log = logging.getLogger(__name__)

__all__ = [
    "LoadedScene",
    "read_scene",
    "load_working_image",
    "select_views",
    "working_size",
    "check_image_paths",
]

MIN_TRIANGULATION_DEG = 1.0  # view pairs whose 75th-percentile angle is below this are dropped
DEPTH_WIDEN = (0.75, 1.25)  # factors applied to the 1st / 99th percentile sparse depths
MIN_POINTS_FOR_RANGE = 5
MVSNET_DEFAULT_NUM_DEPTH = 192
ROTATION_TOL = 1e-4  # max |R R^T - I| entry of a valid rotation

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


@dataclass
class LoadedScene:
    """A read and validated scene.

    meta: cameras and view graph at working resolution.
    image_paths: N image files on disk (same order as meta.names).
    source: the spec's scene source.
    distortion: per view None (pinhole) or (K_orig (3,3) (0,0)-convention at the file's
        resolution, cv2 distortion coefficients): images are undistorted to K_orig, then resized.
    """

    meta: SceneMeta
    image_paths: list[Path]
    source: ColmapSource | MvsnetSource
    distortion: list[tuple[np.ndarray, np.ndarray] | None] = field(default_factory=list)


# ------------------------------------------------------------------------------ images
def _png_size(head: bytes) -> tuple[int, int] | None:
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w = int.from_bytes(head[16:20], "big")
    h = int.from_bytes(head[20:24], "big")
    return h, w


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seglen = int.from_bytes(data[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            h = int.from_bytes(data[i + 5 : i + 7], "big")
            w = int.from_bytes(data[i + 7 : i + 9], "big")
            return h, w
        i += 2 + seglen
    return None


def probe_image(path: Path) -> tuple[int, int]:
    """(H, W) of an image file, checking that it is readable and not truncated.

    PNG and JPEG are checked from their headers and end markers without decoding; other
    formats are decoded. Raises PatchflowInputError naming the file.
    """
    if not path.is_file():
        raise _err("image file does not exist", path, "image")
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(65536)
            if size > 65536:
                f.seek(max(0, size - 64))
            tail = f.read(64) if size > 65536 else head[-64:]
    except OSError as e:
        raise _err(f"cannot read image: {e}", path, "image") from None
    if size == 0:
        raise _err("image file is empty", path, "image")
    hw = _png_size(head)
    if hw is not None:
        if b"IEND" not in tail:
            raise _err("PNG file is truncated (no IEND chunk at its end)", path, "image")
    elif head[:2] == b"\xff\xd8":
        hw = _jpeg_size(head)
        if hw is None and size > 65536:
            hw = _jpeg_size(path.read_bytes())
        if b"\xff\xd9" not in tail.rstrip(b"\x00\r\n "):
            raise _err("JPEG file is truncated (no end-of-image marker)", path, "image")
        if hw is None:
            raise _err("JPEG file has no frame header (corrupt)", path, "image")
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise _err("not a readable image (OpenCV cannot decode it)", path, "image")
        hw = (int(img.shape[0]), int(img.shape[1]))
    if hw[0] <= 0 or hw[1] <= 0:
        raise _err(f"image has an invalid size {hw[1]}x{hw[0]}", path, "image")
    return hw


def _to_rgb_u8(img: np.ndarray, path: Path) -> np.ndarray:
    """Any cv2.IMREAD_UNCHANGED result (gray, BGR, BGRA; uint8/uint16/float) -> (H,W,3) uint8 RGB."""
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise _err(f"unsupported pixel type {img.dtype}", path, "image")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise _err(f"unsupported image layout {img.shape}", path, "image")


def read_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file at its own resolution.

    IMREAD_UNCHANGED ignores EXIF orientation, as COLMAP does: cameras describe the stored
    pixel array.
    """
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise _err("not a readable image (OpenCV cannot decode it)", path, "image")
    return _to_rgb_u8(img, path)


def working_size(h: int, w: int, max_size_px: int) -> tuple[int, int]:
    """(h, w) after downsizing so the longest side is <= max_size_px (never upsized)."""
    s = min(1.0, max_size_px / max(h, w))
    if s >= 1.0:
        return h, w
    return max(1, int(round(h * s))), max(1, int(round(w * s)))


def load_working_image(scene: LoadedScene, view: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB of `view` at the working size (undistorted when needed)."""
    meta = scene.meta
    path = scene.image_paths[view]
    rgb = read_image_rgb(path)
    oh, ow = (int(x) for x in meta.original_sizes[view])
    if rgb.shape[:2] != (oh, ow):
        raise _err(
            f"image is {rgb.shape[1]}x{rgb.shape[0]} but its camera says {ow}x{oh}", path, "image"
        )
    dist = scene.distortion[view] if scene.distortion else None
    if dist is not None:
        K_orig, coeffs = dist
        rgb = cv2.undistort(rgb, K_orig, coeffs, None, K_orig)
    h, w = (int(x) for x in meta.sizes[view])
    if (h, w) != (oh, ow):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb)


def verify_image_decodes(scene: LoadedScene, view: int) -> None:
    """Decode `view`'s file fully (at reduced size when the codec allows) to catch corruption."""
    path = scene.image_paths[view]
    img = cv2.imread(str(path), cv2.IMREAD_REDUCED_GRAYSCALE_4)
    if img is None:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise _err("not a readable image (OpenCV cannot decode it)", path, "image")


# ------------------------------------------------------------------------------ checks
def _check_pose(cam_T_world: np.ndarray, path, field: str) -> None:
    if not np.all(np.isfinite(cam_T_world)):
        raise _err("pose contains NaN or infinite values", path, field)
    R = cam_T_world[:3, :3]
    dev = float(np.abs(R @ R.T - np.eye(3)).max())
    if dev > ROTATION_TOL:
        raise _err(f"rotation is not orthonormal (max |R R^T - I| = {dev:.3g})", path, field)
    if np.linalg.det(R) < 0:
        raise _err("rotation has determinant -1 (a reflection, not a rotation)", path, field)


def _check_K(K: np.ndarray, path, field: str) -> None:
    if not np.all(np.isfinite(K)):
        raise _err("intrinsics contain NaN or infinite values", path, field)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise _err(f"focal length must be > 0, got fx={K[0, 0]:g}, fy={K[1, 1]:g}", path, field)
    if abs(K[2, 2] - 1.0) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise _err("intrinsics must have last row (0, 0, 1) and K[1,0] = 0", path, field)


# ------------------------------------------------------------------------------ COLMAP
def _data_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise _err("not a UTF-8 text file", path) from None
    except OSError as e:
        raise _err(f"cannot read: {e}", path) from None
    return [(i + 1, ln) for i, ln in enumerate(text.splitlines())]


def _num(tok: str, path: Path, lineno: int, field: str, kind=float):
    try:
        v = kind(tok)
    except ValueError:
        raise _err(f"line {lineno}: '{tok}' is not a valid {kind.__name__}", path, field) from None
    if kind is float and not math.isfinite(v):
        raise _err(f"line {lineno}: value is {tok} (must be finite)", path, field)
    return v


def validate_colmap_text(model: Path) -> None:
    """Check a COLMAP text model line by line so errors name file, line and field.

    pycolmap's own text reader raises generic errors (or worse) on malformed input.
    """
    cams_p, imgs_p, pts_p = model / "cameras.txt", model / "images.txt", model / "points3D.txt"
    for p in (cams_p, imgs_p, pts_p):
        if not p.is_file():
            raise _err("file of the COLMAP text model is missing", p)
    cam_ids: set[int] = set()
    for lineno, ln in _data_lines(cams_p):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        if len(tok) < 4:
            raise _err(f"line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", cams_p, "MODEL")
        cid = _num(tok[0], cams_p, lineno, "CAMERA_ID", int)
        if cid in cam_ids:
            raise _err(f"line {lineno}: camera {cid} is defined twice", cams_p, "CAMERA_ID")
        model_name = tok[1]
        if model_name not in COLMAP_MODELS:
            raise _err(f"line {lineno}: unknown camera model '{model_name}'", cams_p, "MODEL")
        w = _num(tok[2], cams_p, lineno, "WIDTH", int)
        h = _num(tok[3], cams_p, lineno, "HEIGHT", int)
        if w <= 0 or h <= 0:
            raise _err(f"line {lineno}: image size must be positive, got {w}x{h}", cams_p, "WIDTH")
        want = COLMAP_MODELS[model_name]
        if len(tok) - 4 != want:
            raise _err(
                f"line {lineno}: {model_name} takes {want} params, got {len(tok) - 4}", cams_p, "PARAMS"
            )
        params = [_num(t, cams_p, lineno, "PARAMS") for t in tok[4:]]
        nfoc = 1 if model_name.startswith("SIMPLE") or model_name in ("RADIAL", "FOV") else 2
        if model_name in ("RADIAL_FISHEYE",):
            nfoc = 1
        if any(f <= 0 for f in params[:nfoc]):
            raise _err(f"line {lineno}: focal length must be > 0, got {params[:nfoc]}", cams_p, "PARAMS")
        cam_ids.add(cid)
    if not cam_ids:
        raise _err("no cameras in the model (empty sparse model)", cams_p, "CAMERA_ID")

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
            raise _err(
                f"line {lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", imgs_p, "NAME"
            )
        iid = _num(tok[0], imgs_p, lineno, "IMAGE_ID", int)
        if iid in img_ids:
            raise _err(f"line {lineno}: image id {iid} is defined twice", imgs_p, "IMAGE_ID")
        q = np.array([_num(t, imgs_p, lineno, "QVEC") for t in tok[1:5]])
        for t in tok[5:8]:
            _num(t, imgs_p, lineno, "TVEC")
        qn = float(np.linalg.norm(q))
        if abs(qn - 1.0) > 1e-3:
            raise _err(
                f"line {lineno}: rotation quaternion has norm {qn:.6g}, not 1 (not a rotation)",
                imgs_p,
                "QVEC",
            )
        cid = _num(tok[8], imgs_p, lineno, "CAMERA_ID", int)
        if cid not in cam_ids:
            raise _err(f"line {lineno}: camera {cid} does not exist in cameras.txt", imgs_p, "CAMERA_ID")
        name = tok[9].strip()
        if name in names:
            raise _err(f"line {lineno}: image name '{name}' appears twice", imgs_p, "NAME")
        names.add(name)
        # The POINTS2D line follows directly (it may be empty).
        npts = 0
        if i < len(lines):
            plineno, pl = lines[i]
            i += 1
            ptok = pl.split()
            if len(ptok) % 3 != 0:
                raise _err(
                    f"line {plineno}: POINTS2D must be (X, Y, POINT3D_ID) triples, got {len(ptok)} values",
                    imgs_p,
                    "POINTS2D",
                )
            try:  # fast path: the whole line at once; any bad token -> the checks one by one
                pids = list(map(int, ptok[2::3]))
                ok = all(map(math.isfinite, map(float, ptok[0::3]))) and all(
                    map(math.isfinite, map(float, ptok[1::3]))
                )
            except ValueError:
                ok = False
            if not ok:
                pids = []
                for k in range(0, len(ptok), 3):
                    _num(ptok[k], imgs_p, plineno, "POINTS2D")
                    _num(ptok[k + 1], imgs_p, plineno, "POINTS2D")
                    pids.append(_num(ptok[k + 2], imgs_p, plineno, "POINT3D_ID", int))
            obs_refs.append((plineno, iid, pids))
            npts = len(ptok) // 3
        img_ids[iid] = npts
    if not img_ids:
        raise _err("no images in the model (empty sparse model)", imgs_p, "IMAGE_ID")
    if len(img_ids) == 1:
        raise _err(
            f"the sparse model has one view only ('{next(iter(names))}'); multi-view stereo needs "
            "at least two posed images that overlap",
            imgs_p,
            "IMAGE_ID",
        )

    pt_ids: set[int] = set()
    for lineno, ln in _data_lines(pts_p):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        if len(tok) < 8 or (len(tok) - 8) % 2 != 0:
            raise _err(
                f"line {lineno}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] (IMAGE_ID, POINT2D_IDX pairs)",
                pts_p,
                "TRACK",
            )
        pid = _num(tok[0], pts_p, lineno, "POINT3D_ID", int)
        if pid in pt_ids:
            raise _err(f"line {lineno}: point {pid} is defined twice", pts_p, "POINT3D_ID")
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
                raise _err(f"line {lineno}: track names image {tid}, which does not exist", pts_p, "TRACK")
            if not (0 <= idx < img_ids[tid]):
                raise _err(
                    f"line {lineno}: track names point2D {idx} of image {tid}, which has {img_ids[tid]}",
                    pts_p,
                    "TRACK",
                )
        pt_ids.add(pid)
    for lineno, iid, pids in obs_refs:
        for pid in pids:
            if pid == -1 or pid in pt_ids:
                continue
            raise _err(
                f"line {lineno}: image {iid} observes point {pid}, which is not in points3D.txt",
                imgs_p,
                "POINT3D_ID",
            )


def _colmap_camera(cam, path: Path, field: str):
    """(K (3,3) (0,0)-convention at the file resolution, cv2 distortion or None) of a pycolmap camera."""
    model = cam.model.name
    p = np.asarray(cam.params, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise _err(f"camera {cam.camera_id}: params contain NaN or infinite values", path, field)
    if model not in PINHOLE_MODELS + UNDISTORTED_MODELS:
        raise _err(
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
    _check_K(K, path, f"{field} (camera {cam.camera_id})")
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


@dataclass
class _RawScene:
    names: list[str]
    image_paths: list[Path]
    K: np.ndarray  # (N,3,3) at file resolution
    cam_T_world: np.ndarray  # (N,4,4)
    original_sizes: np.ndarray  # (N,2) (H,W)
    distortion: list
    points3d: np.ndarray | None  # (P,3)
    obs_view: np.ndarray  # (O,) view index of each observation
    obs_point: np.ndarray  # (O,) point index of each observation
    depth_ranges: np.ndarray | None = None  # (N,2) from the source files (MVSNet)
    pairs: list[list[tuple[int, float]]] | None = None  # from pair.txt (MVSNet)
    pair_file: Path | None = None  # the pair.txt read (MVSNet)
    pair_lines: dict[int, int] = field(default_factory=dict)  # view -> line of its sources in pair.txt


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
        raise _err("file is truncated", path, "POINT3D_ID")
    n = int.from_bytes(data[:8], "little")
    starts = np.empty(n, dtype=np.int64)
    lengths = np.empty(n, dtype=np.int64)
    off = 8
    from_bytes = int.from_bytes
    size = len(data)
    for i in range(n):
        if off + 51 > size:
            raise _err(f"file is truncated at point {i} of {n}", path, "TRACK")
        L = from_bytes(data[off + 43 : off + 51], "little")
        starts[i] = off
        lengths[i] = L
        off += 51 + 8 * L
    if off > size:
        raise _err(f"file is truncated (tracks of {n} points need {off} bytes, file has {size})", path, "TRACK")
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


def _read_colmap(src: ColmapSource, root: Path) -> _RawScene:
    import pycolmap

    model = _find_model_dir(src, root)
    has_bin = all((model / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D"))
    if not has_bin:
        validate_colmap_text(model)
    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as e:  # noqa: BLE001 - pycolmap raises assorted types
        raise _err(f"pycolmap cannot read the sparse model: {e}", model, "scene.sparse_dir") from None
    if rec.num_images() == 0:
        raise _err("the sparse model has no images (empty sparse model)", imgs_file_of(model), "IMAGE_ID")
    images_dir = _resolve_dir(root, src.images_dir)
    if not images_dir.is_dir():
        raise _err("image folder does not exist", images_dir, "scene.images_dir")
    cams_file = model / ("cameras.bin" if has_bin else "cameras.txt")
    imgs_file = model / ("images.bin" if has_bin else "images.txt")
    folders = _scene_folders(root, images_dir)

    images = sorted(rec.images.values(), key=lambda im: im.name)
    unposed = [im.name for im in images if not im.has_pose]
    if unposed:
        log.warning("%d image(s) without a pose (not registered) are ignored: %s", len(unposed), unposed[:5])
        images = [im for im in images if im.has_pose]
        if not images:
            raise _err("no image of the sparse model has a pose (none registered)", imgs_file_of(model), "QVEC")
    if len(images) == 1:
        extra = f" ({len(unposed)} other image(s) have no pose)" if unposed else ""
        raise _err(
            f"the sparse model has one view only ('{images[0].name}'){extra}; multi-view stereo "
            "needs at least two posed images that overlap",
            imgs_file,
            "IMAGE_ID",
        )
    names = [im.name for im in images]
    dup = {n for n in names if names.count(n) > 1} if len(set(names)) != len(names) else set()
    if dup:
        raise _err(f"image name(s) {sorted(dup)} appear more than once", imgs_file, "NAME")
    N = len(images)
    K = np.zeros((N, 3, 3))
    cam_T_world = np.tile(np.eye(4), (N, 1, 1))
    sizes = np.zeros((N, 2), dtype=np.int64)
    distortion: list = []
    paths: list[Path] = []
    view_of_image: dict[int, int] = {}
    cam_cache: dict[int, tuple] = {}
    for v, im in enumerate(images):
        view_of_image[im.image_id] = v
        if not rec.exists_camera(im.camera_id):
            raise _err(f"image '{im.name}' uses camera {im.camera_id}, which does not exist", imgs_file, "CAMERA_ID")
        cam = rec.cameras[im.camera_id]
        if im.camera_id not in cam_cache:
            cam_cache[im.camera_id] = _colmap_camera(cam, cams_file, "PARAMS")
        Kv, dist = cam_cache[im.camera_id]
        M = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        cam_T_world[v, :3, :4] = M
        _check_pose(cam_T_world[v], imgs_file, f"QVEC/TVEC of image '{im.name}'")
        K[v] = Kv
        distortion.append(None if dist is None else (Kv.copy(), dist))
        path = _confine_image(im.name, images_dir / im.name, folders, imgs_file, "NAME")
        hw = probe_image(path)
        if hw != (cam.height, cam.width):
            raise _err(
                f"image is {hw[1]}x{hw[0]} but camera {im.camera_id} says {cam.width}x{cam.height}",
                path,
                "WIDTH/HEIGHT",
            )
        sizes[v] = hw
        paths.append(path)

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
        raise _err("sparse points contain NaN or infinite coordinates", model / "points3D", "XYZ")
    return _RawScene(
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


# ------------------------------------------------------------------------------ MVSNet
_CAM_RE = re.compile(r"^(\d+)_cam\.txt$")


def read_mvsnet_cam(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[float, float] | None]:
    """(cam_T_world (4,4), K (3,3), depth range or None) of one MVSNet cam file."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise _err(f"cannot read camera file: {e}", path) from None
    lines = [ln.strip() for ln in text.splitlines()]

    def block(tag: str, rows: int, cols: int) -> np.ndarray:
        try:
            at = lines.index(tag)
        except ValueError:
            raise _err(f"no '{tag}' line", path, tag) from None
        vals: list[float] = []
        j = at + 1
        while len(vals) < rows * cols and j < len(lines):
            if lines[j]:
                for t in lines[j].split():
                    try:
                        vals.append(float(t))
                    except ValueError:
                        raise _err(f"line {j + 1}: '{t}' is not a number", path, tag) from None
            j += 1
        if len(vals) < rows * cols:
            raise _err(f"expected {rows}x{cols} numbers after '{tag}', got {len(vals)}", path, tag)
        m = np.array(vals[: rows * cols]).reshape(rows, cols)
        if not np.all(np.isfinite(m)):
            raise _err("values must be finite (found NaN or inf)", path, tag)
        return m, j

    E, _ = block("extrinsic", 4, 4)
    K, end = block("intrinsic", 3, 3)
    if np.abs(E[3] - np.array([0, 0, 0, 1.0])).max() > 1e-9:
        raise _err("last row of the 4x4 extrinsic must be 0 0 0 1", path, "extrinsic")
    _check_pose(E, path, "extrinsic")
    # Negligible skew (decomposition noise, e.g. DTU's 0.0002 px) is dropped: PINHOLE cameras.
    if abs(K[0, 1]) < 1e-2:
        K[0, 1] = 0.0
    _check_K(K, path, "intrinsic")
    depth = None
    rest = [ln for ln in lines[end:] if ln]
    if rest:
        try:
            d = [float(t) for t in rest[0].split()]
        except ValueError:
            raise _err(f"depth line '{rest[0]}' is not numeric", path, "depth") from None
        if len(d) >= 2 and all(math.isfinite(x) for x in d):
            dmin, dint = d[0], d[1]
            if len(d) >= 4:
                dmax = d[3]
            else:
                num = int(d[2]) if len(d) >= 3 else MVSNET_DEFAULT_NUM_DEPTH
                dmax = dmin + dint * (num - 1)
            if not (dmin > 0 and dmax > dmin):
                raise _err(f"depth range min must be > 0 and < max, got ({dmin:g}, {dmax:g})", path, "depth")
            depth = (dmin, dmax)
        elif d:
            raise _err(f"depth line needs 'depth_min depth_interval [num] [max]', got '{rest[0]}'", path, "depth")
    return E, K, depth


def read_pair_file(path: Path, num_views: int) -> list[list[tuple[int, float]]]:
    """Per view, (source id, score) pairs of an MVSNet pair.txt over views 0..num_views-1."""
    return _read_pair_file(path, list(range(num_views)))[0]


def _read_pair_file(path: Path, ids: list[int]) -> tuple[list[list[tuple[int, float]]], dict[int, int]]:
    """(per view index, (source view index, score) pairs; view index -> line number of its
    source line) of an MVSNet pair.txt whose view ids are the frame ids `ids` (sorted; view
    index i is frame ids[i]).

    Writers of PatchmatchNet/MVSNet folders number views by frame (ids need not be 0..N-1),
    may list only some of the views (the others get no sources and are not reconstructed, but
    may still be sources) and may give a view zero sources.
    """
    if not path.is_file():
        raise _err("pair file does not exist", path, "scene.pair_file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise _err(f"cannot read pair file: {e}", path, "scene.pair_file") from None
    toks_lines = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    if not toks_lines:
        raise _err("pair file is empty", path, "view count")
    view_of = {fid: v for v, fid in enumerate(ids)}
    N = len(ids)
    known = f"views {ids[0]}..{ids[-1]}" if ids == list(range(ids[0], ids[-1] + 1)) else f"{N} camera files"
    lineno, t = toks_lines[0]
    try:
        n = int(t[0])
    except (ValueError, IndexError):
        raise _err(f"line {lineno}: first line must be the number of views", path, "view count") from None
    if not (0 < n <= N):
        raise _err(f"pair file lists {n} views but the cams folder has {N}", path, "view count")
    out: list[list[tuple[int, float]] | None] = [None] * N
    src_line: dict[int, int] = {}
    k = 1
    for _ in range(n):
        if k >= len(toks_lines):
            raise _err(f"pair file ends early: expected {n} views", path, "view id")
        ln_ref, tref = toks_lines[k]
        try:
            ref = int(tref[0])
        except (ValueError, IndexError):
            raise _err(f"line {ln_ref}: '{' '.join(tref)}' is not a view id", path, "view id") from None
        if ref not in view_of:
            raise _err(f"line {ln_ref}: view {ref} has no camera file ({known})", path, "view id")
        rv = view_of[ref]
        if out[rv] is not None:
            raise _err(f"line {ln_ref}: view {ref} is listed twice", path, "view id")
        if k + 1 >= len(toks_lines):
            raise _err(f"line {ln_ref}: view {ref} has no source line", path, "sources")
        ln_src, ts = toks_lines[k + 1]
        k += 2
        try:
            m = int(ts[0])
            vals = [float(x) for x in ts[1:]]
        except (ValueError, IndexError):
            raise _err(f"line {ln_src}: source line must be 'count id score ...'", path, "sources") from None
        if m < 0 or len(vals) != 2 * m:
            raise _err(f"line {ln_src}: says {m} sources but has {len(vals) // 2}", path, "sources")
        srcs = []
        for a in range(m):
            sid, score = vals[2 * a], vals[2 * a + 1]
            if sid != int(sid) or int(sid) not in view_of:
                raise _err(
                    f"line {ln_src}: source view {sid:g} of view {ref} has no camera file ({known})",
                    path,
                    "sources",
                )
            if int(sid) == ref:
                raise _err(f"line {ln_src}: view {ref} lists itself as a source", path, "sources")
            if not math.isfinite(score):
                raise _err(f"line {ln_src}: score must be finite", path, "sources")
            srcs.append((view_of[int(sid)], score))
        out[rv] = srcs
        src_line[rv] = ln_src
    return [o if o is not None else [] for o in out], src_line


def _mvsnet_cam_files(cams_dir: Path) -> dict[int, Path]:
    """Frame id -> camera file (<digits>_cam.txt) of an MVSNet cams folder."""
    found: dict[int, Path] = {}
    for f in sorted(cams_dir.iterdir()):
        m = _CAM_RE.match(f.name)
        if not m:
            continue
        fid = int(m.group(1))
        if fid in found:
            raise _err(f"two camera files for view {fid}: {found[fid].name} and {f.name}", cams_dir,
                       "scene.cams_dir")
        found[fid] = f
    return found


def _mvsnet_image_of(fid: int, by_stem: dict[str, Path]) -> Path | None:
    img = by_stem.get(f"{fid:08d}")
    if img is None:  # other zero paddings ('12.jpg', '000012.png')
        img = next((f for st, f in by_stem.items() if st.isdigit() and int(st) == fid), None)
    return img


def _read_mvsnet(src: MvsnetSource, root: Path) -> _RawScene:
    cams_dir = _resolve_dir(root, src.cams_dir)
    if not cams_dir.is_dir():
        raise _err("camera folder does not exist", cams_dir, "scene.cams_dir")
    images_dir = _resolve_dir(root, src.images_dir).resolve()
    if not images_dir.is_dir():
        raise _err("image folder does not exist", images_dir, "scene.images_dir")
    cam_files = _mvsnet_cam_files(cams_dir)
    if not cam_files:
        raise _err("no camera files (expected %08d_cam.txt)", cams_dir, "scene.cams_dir")
    ids = sorted(cam_files)  # frame ids; view index i is frame ids[i]
    N = len(ids)
    if N == 1:
        raise _err(
            f"the cams folder has one view only ({cam_files[ids[0]].name}); multi-view stereo needs "
            "at least two views that overlap",
            cams_dir,
            "scene.cams_dir",
        )
    by_stem = _mvsnet_images(images_dir)
    folders = _scene_folders(root, images_dir)
    K = np.zeros((N, 3, 3))
    cam_T_world = np.zeros((N, 4, 4))
    sizes = np.zeros((N, 2), dtype=np.int64)
    ranges = np.zeros((N, 2))
    have_range = True
    paths = []
    for i, fid in enumerate(ids):
        E, Ki, dr = read_mvsnet_cam(cam_files[fid])
        cam_T_world[i] = E
        K[i] = Ki
        if dr is None:
            have_range = False
        else:
            ranges[i] = dr
        img = _mvsnet_image_of(fid, by_stem)
        if img is None:
            raise _err(f"image of view {fid} not found (expected {fid:08d}.<png|jpg|...>)", images_dir, "image")
        img = _confine_image(img.name, img, folders, img, "image")
        hw = probe_image(img)
        if i > 0 and tuple(sizes[0]) != hw:
            raise _err(
                f"image is {hw[1]}x{hw[0]} but view {ids[0]} is {sizes[0][1]}x{sizes[0][0]}; all images "
                "of an MVSNet folder must have one size",
                img,
                "image size",
            )
        sizes[i] = hw
        paths.append(img)
    pair_path = _resolve_dir(root, src.pair_file)
    pairs, pair_lines = _read_pair_file(pair_path, ids)
    unlisted = [paths[v].name for v in range(N) if v not in pair_lines]
    if unlisted:
        log.info("%d view(s) not listed in %s are used as sources only: %s", len(unlisted), pair_path,
                 unlisted[:5])
    return _RawScene(
        names=[p.name for p in paths],
        image_paths=paths,
        K=K,
        cam_T_world=cam_T_world,
        original_sizes=sizes,
        distortion=[None] * N,
        points3d=None,
        obs_view=np.zeros(0, dtype=np.int64),
        obs_point=np.zeros(0, dtype=np.int64),
        depth_ranges=ranges if have_range else None,
        pairs=pairs,
        pair_file=pair_path,
        pair_lines=pair_lines,
    )


# ------------------------------------------------------------------------------ view graph
def _incidence(obs_view: np.ndarray, obs_point: np.ndarray, N: int, P: int) -> sp.csr_matrix:
    """(N, P) int64 CSR view x point incidence: 1 where the view observes the point (repeated
    observations of one point in one view count once), column indices sorted per row."""
    A = sp.csr_matrix(
        (np.ones(obs_view.size, np.int64), (obs_view, obs_point)), shape=(N, P)
    )
    A.sum_duplicates()
    A.data[:] = 1
    return A


def _p75_angles(keys: np.ndarray, A: sp.csr_matrix, points: np.ndarray, centers: np.ndarray):
    """75th percentile (degrees, linear interpolation as numpy.percentile) of the triangulation
    angles of the sparse points shared by each view pair key = a * N + b (a < b).

    Works through the pairs in chunks of about 2M shared observations (bounded memory).
    """
    N = A.shape[0]
    out = np.zeros(keys.size)
    if keys.size == 0:
        return out
    a_all, b_all = keys // N, keys % N
    nnz = np.diff(A.indptr)
    cost = np.cumsum(np.minimum(nnz[a_all], nnz[b_all]))
    budget = 1 << 21
    c0 = 0
    while c0 < keys.size:
        base = cost[c0 - 1] if c0 else 0
        c1 = max(c0 + 1, int(np.searchsorted(cost, base + budget, side="right")))
        a, b = a_all[c0:c1], b_all[c0:c1]
        shared = A[a].multiply(A[b]).tocsr()  # row k: the points views a[k] and b[k] both see
        shared.sort_indices()
        counts = np.diff(shared.indptr)
        pair_of = np.repeat(np.arange(c1 - c0), counts)
        X = points[shared.indices]
        ra = X - centers[a[pair_of]]
        rb = X - centers[b[pair_of]]
        cosang = (ra * rb).sum(-1) / (np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1) + 1e-30)
        ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
        ang = ang[np.lexsort((ang, pair_of))]
        gs = shared.indptr[:-1].astype(np.int64)
        pos = gs + 0.75 * (counts - 1)  # linear interpolation, as numpy.percentile
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, gs + counts - 1)
        frac = pos - lo
        out[c0:c1] = ang[lo] * (1 - frac) + ang[hi] * frac
        c0 = c1
    return out


def _covisible_sources(obs_view, obs_point, points, centers, S: int):
    """(pairs (N,S) int64 -1 padded, scores (N,S) float64): per view the S views sharing the
    most sparse points (ties by lower index) among those whose shared points' 75th-percentile
    triangulation angle is at least MIN_TRIANGULATION_DEG; score = shared points.

    Scales with the pairs looked at, not with the track lengths squared: shared-point counts
    come from a sparse (view x point) incidence product, in blocks of views, and the angle
    percentile is computed only for the best-counted candidates of each view (more when some
    fail the angle test), never for every co-visible pair.
    """
    N = centers.shape[0]
    pairs = np.full((N, S), -1, dtype=np.int64)
    scores = np.zeros((N, S))
    if obs_view.size == 0 or S < 1:
        return pairs, scores
    A = _incidence(obs_view, obs_point, N, points.shape[0])
    AT = A.T.tocsr()
    cache_k = np.zeros(0, np.int64)  # sorted pair keys a * N + b (a < b) already evaluated
    cache_v = np.zeros(0)
    block = max(1, (1 << 22) // N)
    for r0 in range(0, N, block):
        r1 = min(N, r0 + block)
        C = (A[r0:r1] @ AT).tocoo()  # shared points of views r0..r1-1 with every view
        rows = C.row.astype(np.int64) + r0
        cols = C.col.astype(np.int64)
        cnt = C.data.astype(np.float64)
        ok = rows != cols
        rows, cols, cnt = rows[ok], cols[ok], cnt[ok]
        o = np.lexsort((cols, -cnt, rows))  # by row, most shared first, ties by index
        rows, cols, cnt = rows[o], cols[o], cnt[o]
        nb = r1 - r0
        bounds = np.searchsorted(rows, np.arange(r0, r1 + 1))
        ptr, end = bounds[:-1].copy(), bounds[1:]
        passed = np.zeros(nb, np.int64)
        tried = np.zeros(nb, np.int64)
        active = np.flatnonzero(ptr < end)
        while active.size:
            # Next candidates of each unfinished view: as many as it still needs, doubling
            # with every round in which some failed (few rounds, bounded extra work).
            take = np.minimum(end[active] - ptr[active], np.maximum(S - passed[active], tried[active]))
            first = np.repeat(ptr[active], take)
            within = np.arange(take.sum()) - np.repeat(np.cumsum(take) - take, take)
            idx = first + within
            r, c = rows[idx], cols[idx]
            keys = np.minimum(r, c) * N + np.maximum(r, c)
            uk = np.unique(keys)
            new = uk[~np.isin(uk, cache_k, assume_unique=True)]
            if new.size:
                vals = _p75_angles(new, A, points, centers)
                cache_k = np.concatenate([cache_k, new])
                cache_v = np.concatenate([cache_v, vals])
                o2 = np.argsort(cache_k, kind="stable")
                cache_k, cache_v = cache_k[o2], cache_v[o2]
            p75 = cache_v[np.searchsorted(cache_k, keys)]
            good = p75 >= MIN_TRIANGULATION_DEG
            # rank of each good candidate among its view's good ones of this round
            seg = np.repeat(np.arange(active.size), take)
            csum = np.cumsum(good)
            seg_start = np.cumsum(take) - take
            before = np.where(seg_start > 0, csum[np.maximum(seg_start - 1, 0)], 0)
            rank = csum - before[seg] - 1
            slot = passed[active][seg] + rank
            put = good & (slot < S)
            pairs[r[put], slot[put]] = c[put]
            scores[r[put], slot[put]] = cnt[idx[put]]
            passed[active] += np.bincount(seg[put], minlength=active.size)
            ptr[active] += take
            tried[active] += take
            active = active[(passed[active] < S) & (ptr[active] < end[active])]
    return pairs, scores


def _geometric_scores(
    cam_T_world: np.ndarray, depth_ranges: np.ndarray | None, rows: np.ndarray | None = None
) -> np.ndarray:
    """(R,N) view-selection scores from camera geometry alone (no sparse points), R = len(rows)
    (all views by default).

    score = overlap * exp(-(theta - 10 deg)^2 / (2 sigma^2)) with theta the triangulation
    angle at a point on the reference view's optical axis at its mean scene depth, overlap =
    cos of the angle between the optical axes (0 beyond 90 degrees), sigma 5 deg below 10,
    15 above; 0 when theta < 1 degree and for the view itself.
    """
    N = cam_T_world.shape[0]
    rows = np.arange(N) if rows is None else np.asarray(rows, dtype=np.int64)
    R = cam_T_world[:, :3, :3]
    C = -np.einsum("nji,nj->ni", R, cam_T_world[:, :3, 3])  # camera centres (N,3)
    z = cam_T_world[:, 2, :3]  # optical axes in world (N,3)
    if depth_ranges is not None:
        depth = depth_ranges.mean(axis=1)
    else:
        sub = C[:: max(1, N // 256)]
        dists = np.linalg.norm(sub[:, None] - sub[None], axis=-1)
        depth = np.full(N, np.median(dists[dists > 0]) if np.any(dists > 0) else 1.0)
    target = C[rows] + z[rows] * depth[rows, None]  # a scene point ahead of each reference camera
    ra = (target - C[rows])[:, None, :]
    rb = target[:, None, :] - C[None, :, :]
    cosang = (ra * rb).sum(-1) / (np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1) + 1e-30)
    theta = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    overlap = np.clip(z[rows] @ z.T, 0.0, 1.0)
    sigma = np.where(theta < 10.0, 5.0, 15.0)
    score = overlap * np.exp(-((theta - 10.0) ** 2) / (2 * sigma**2))
    score[theta < MIN_TRIANGULATION_DEG] = 0.0
    score[np.arange(len(rows)), rows] = 0.0
    return score


def _top_per_row(rows, cols, vals, N: int, S: int):
    """(pairs (N,S) -1 padded, scores (N,S)): the S largest positive vals of each row."""
    pairs = np.full((N, S), -1, dtype=np.int64)
    scores = np.zeros((N, S))
    ok = (vals > 0) & (rows != cols)
    rows, cols, vals = rows[ok], cols[ok], vals[ok]
    if rows.size == 0:
        return pairs, scores
    o = np.lexsort((cols, -vals, rows))  # by row, best first, ties by index
    rows, cols, vals = rows[o], cols[o], vals[o]
    first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    rank = np.arange(rows.size) - np.repeat(first, np.diff(np.r_[first, rows.size]))
    m = rank < S
    pairs[rows[m], rank[m]] = cols[m]
    scores[rows[m], rank[m]] = vals[m]
    return pairs, scores


def select_views(raw: _RawScene, num_sources: int, depth_ranges: np.ndarray):
    """(pairs (N,S) int64 -1 padded, pair_scores (N,S) float64) best first.

    With sparse points: score = shared points, 0 (dropped) when the 75th percentile of their
    triangulation angles is below 1 degree. Views left with no scored source (or a model with
    no points) fall back to `_geometric_scores`. MVSNet uses its pair.txt (zero scores are
    used only when a view has no positive one).
    """
    N = len(raw.names)
    S = num_sources
    if raw.pairs is not None:
        pairs = np.full((N, S), -1, dtype=np.int64)
        scores = np.zeros((N, S))
        for v, lst in enumerate(raw.pairs):
            lst = [(j, s) for j, s in lst if s > 0] or lst
            lst = sorted(lst, key=lambda t: -t[1])[:S]
            for k, (j, s) in enumerate(lst):
                pairs[v, k] = j
                scores[v, k] = s
        return pairs, scores
    centers = np.stack([camera_center(T) for T in raw.cam_T_world])
    if raw.points3d is not None and raw.obs_view.size:
        pairs, scores = _covisible_sources(raw.obs_view, raw.obs_point, raw.points3d, centers, S)
    else:
        pairs, scores = _top_per_row(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), N, S)
    lonely = np.flatnonzero(pairs[:, 0] < 0)
    step = max(1, min(1024, (1 << 21) // N))  # bounded memory: step x N scores at a time
    for c0 in range(0, lonely.size, step):
        rows = lonely[c0 : c0 + step]
        geo = _geometric_scores(raw.cam_T_world, depth_ranges, rows)
        rr = np.repeat(rows, N)
        cc = np.tile(np.arange(N), rows.size)
        p2, s2 = _top_per_row(rr, cc, geo.ravel(), N, S)
        pairs[rows], scores[rows] = p2[rows], s2[rows]
    return pairs, scores


def _sparse_depth_ranges(raw: _RawScene, ref_path: Path) -> np.ndarray:
    """(N,2) per-view 1st/99th percentile of observed sparse point depths, times 0.75/1.25."""
    N = len(raw.names)
    out = np.zeros((N, 2))
    pts = raw.points3d
    order = np.argsort(raw.obs_view, kind="stable")
    ov, op = raw.obs_view[order], raw.obs_point[order]
    bounds = np.searchsorted(ov, np.arange(N + 1))
    for v in range(N):
        T = raw.cam_T_world[v]
        d = np.zeros(0)
        if pts is not None:
            sel = op[bounds[v] : bounds[v + 1]]
            if sel.size:
                d = pts[sel] @ T[2, :3] + T[2, 3]
                d = d[d > 0]
            if d.size < MIN_POINTS_FOR_RANGE:
                # Fallback: every sparse point in front of the camera that projects into the image.
                Xc = pts @ T[:3, :3].T + T[:3, 3]
                z = Xc[:, 2]
                ok = z > 0
                uv = Xc[ok] @ raw.K[v].T
                uv = uv[:, :2] / uv[:, 2:3]
                h, w = raw.original_sizes[v]
                inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
                d = z[ok][inside]
        if d.size < 1:
            raise _err(
                f"no depth range for view '{raw.names[v]}': it sees no sparse points; set "
                "depth_range in the job spec",
                ref_path,
                "depth_range",
            )
        lo, hi = np.percentile(d, [1.0, 99.0])
        out[v] = (lo * DEPTH_WIDEN[0], hi * DEPTH_WIDEN[1])
    return out


def _clamp_ranges(r: np.ndarray) -> np.ndarray:
    """Guard against degenerate ranges: min > 0, max/min at most 1000, never min >= max."""
    r = r.copy()
    hi = r[:, 1]
    lo = np.maximum(r[:, 0], hi * 1e-3)
    hi = np.where(hi <= lo, lo * 1.01 + 1e-9, hi)
    r[:, 0], r[:, 1] = lo, hi
    return r


# ------------------------------------------------------------------------------ entry point
def read_scene(spec: JobSpec) -> LoadedScene:
    """Read, validate and prepare the spec's scene at working resolution.

    Reads camera/model files and image headers (not the pixels). Raises PatchflowInputError
    naming the file and field for any bad input.
    """
    src = spec.scene
    root = Path(src.path).expanduser()
    if not root.is_dir():
        raise _err("scene folder does not exist", root, "scene.path")
    if isinstance(src, ColmapSource):
        raw = _read_colmap(src, root)
        where = root / src.sparse_dir
    else:
        raw = _read_mvsnet(src, root)
        where = _resolve_dir(root, src.cams_dir)
    N = len(raw.names)

    if spec.depth_range is not None:
        ranges = np.tile(np.asarray(spec.depth_range, dtype=np.float64), (N, 1))
    elif raw.depth_ranges is not None:
        ranges = raw.depth_ranges
    elif raw.points3d is not None:
        ranges = _sparse_depth_ranges(raw, where)
    else:
        raise _err(
            "the scene gives no depth range (no sparse points, no depth line): set depth_range "
            "in the job spec",
            where,
            "depth_range",
        )
    ranges = _clamp_ranges(ranges)
    pairs, pair_scores = select_views(raw, spec.num_source_views, ranges)

    if spec.ref_views is None:
        ref_views = list(range(N))
    else:
        index = {n: i for i, n in enumerate(raw.names)}
        ref_views = []
        for k, name in enumerate(spec.ref_views):
            if name not in index:
                stem = Path(name).stem
                close = [n for n in raw.names if Path(n).stem == stem]
                if not close and stem.isdigit():  # '12' for '00000012.jpg'
                    close = [n for n in raw.names if Path(n).stem.isdigit() and int(Path(n).stem) == int(stem)]
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise _err(f"image '{name}' is not in the scene{hint}", root, f"ref_views[{k}]")
            ref_views.append(index[name])

    K_work = np.zeros_like(raw.K)
    sizes = np.zeros_like(raw.original_sizes)
    for v in range(N):
        h0, w0 = (int(x) for x in raw.original_sizes[v])
        h, w = working_size(h0, w0, spec.max_image_size_px)
        sizes[v] = (h, w)
        K_work[v] = scale_intrinsics(raw.K[v], w / w0, h / h0)

    no_src = [v for v in ref_views if pairs[v, 0] < 0]
    if no_src and spec.ref_views is not None:
        v = no_src[0]
        k = ref_views.index(v)
        if raw.pair_file is not None:
            line = raw.pair_lines.get(v)
            why = (f"its row in {raw.pair_file.name} (line {line}) lists no source views" if line is not None
                   else f"{raw.pair_file.name} does not list it")
            raise _err(
                f"reference view '{raw.names[v]}' has no usable source view: {why}; add sources "
                "to its row in the pair file or remove it from ref_views (it can still serve as "
                "a source of other views)",
                raw.pair_file,
                f"ref_views[{k}]",
            )
        raise _err(
            f"reference view '{raw.names[v]}' has no usable source view (no other view shares "
            "enough sparse points with a triangulation angle of at least 1 degree); remove it "
            "from ref_views",
            root,
            f"ref_views[{k}]",
        )
    if no_src:
        log.warning(
            "%d view(s) without a usable source view are not reconstructed: %s",
            len(no_src),
            [raw.names[v] for v in no_src[:5]],
        )
        ref_views = [v for v in ref_views if v not in set(no_src)]
        if not ref_views:
            raise _err("no view has a usable source view: nothing to reconstruct", root, "ref_views")
    meta = SceneMeta(
        names=list(raw.names),
        K=K_work.astype(np.float64),
        cam_T_world=raw.cam_T_world.astype(np.float64),
        sizes=sizes.astype(np.int64),
        original_sizes=raw.original_sizes.astype(np.int64),
        depth_ranges=ranges.astype(np.float64),
        pairs=pairs,
        pair_scores=pair_scores,
        ref_views=ref_views,
        points3d=raw.points3d,
    )
    return LoadedScene(meta=meta, image_paths=list(raw.image_paths), source=src, distortion=list(raw.distortion))
