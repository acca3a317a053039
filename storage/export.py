"""File formats patchflow exports, with readers for round trips.

Owns the byte layouts: binary little-endian PLY (x, y, z, nx, ny, nz float; red, green, blue
uchar), PFM, COLMAP's dense `.bin` maps and text sparse model, NumPy `.npy`, and PNG previews
of depth (colour-mapped, with a colour bar) and normals. It does not read the job store or
compute anything: `service/job/export.py` decides what to write.
"""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

PLY_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
     ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


# ---------------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------------
def _ply_header(count: int, normals: bool = True, colors: bool = True) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment patchflow point cloud",
             f"element vertex {int(count)}", "property float x", "property float y", "property float z"]
    if normals:
        lines += ["property float nx", "property float ny", "property float nz"]
    if colors:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _ply_records(points, normals, colors) -> np.ndarray:
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    rec = np.empty(len(points), dtype=PLY_DTYPE)
    rec["x"], rec["y"], rec["z"] = points.T
    n = np.zeros_like(points) if normals is None else np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    c = np.zeros((len(points), 3), np.uint8) if colors is None else np.asarray(colors).reshape(-1, 3)
    if len(n) != len(points) or len(c) != len(points):
        raise ValueError(f"points ({len(points)}), normals ({len(n)}) and colors ({len(c)}) differ in length")
    if c.dtype != np.uint8:
        c = np.clip(c, 0, 255).astype(np.uint8)
    rec["nx"], rec["ny"], rec["nz"] = n.T
    rec["red"], rec["green"], rec["blue"] = c.T
    return rec


class PlyWriter:
    """Streams a binary little-endian PLY (points, normals, colours) chunk by chunk.

    With `count` known the header is written first and the chunks follow; without it the body
    goes to `<path>.body` and is copied behind the header on close (one pass, no concatenation
    in memory). The file appears under its name only when complete (written as `<path>.part`).
    """

    def __init__(self, path: str | os.PathLike, count: int | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.count = count
        self.written = 0
        self._tmp = self.path.with_name(self.path.name + ".part")
        self._body_path = None if count is not None else self.path.with_name(self.path.name + ".body")
        self._fh: BinaryIO = open(self._tmp if count is not None else self._body_path, "wb")
        if count is not None:
            self._fh.write(_ply_header(count))

    def write(self, points, normals=None, colors=None) -> None:
        """points (M, 3) float32 world; normals (M, 3) float32 or None (zeros); colors (M, 3) uint8."""
        rec = _ply_records(points, normals, colors)
        self._fh.write(rec.tobytes())
        self.written += len(rec)

    def close(self) -> Path:
        self._fh.close()
        if self.count is None:
            with open(self._tmp, "wb") as out, open(self._body_path, "rb") as body:
                out.write(_ply_header(self.written))
                shutil.copyfileobj(body, out, 1 << 22)
            os.remove(self._body_path)
        elif self.written != self.count:
            os.remove(self._tmp)
            raise ValueError(f"{self.path}: header promised {self.count} vertices, {self.written} written")
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._fh.close()
        for p in (self._tmp, self._body_path):
            if p is not None and p.exists():
                os.remove(p)

    def __enter__(self) -> "PlyWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_ply(path: str | os.PathLike, points, normals=None, colors=None) -> Path:
    """Write one cloud: points (M, 3) float32, normals (M, 3) float32 or None, colors (M, 3) uint8."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    with PlyWriter(path, count=len(pts)) as w:
        w.write(pts, normals, colors)
    return Path(path)


def _read_ply_header(fh: BinaryIO, path) -> tuple[str, list[tuple[str, int, list]]]:
    if fh.readline().strip() != b"ply":
        raise ValueError(f"{path}: not a PLY file")
    fmt, elements = None, []
    while True:
        line = fh.readline()
        if not line:
            raise ValueError(f"{path}: PLY header without end_header")
        tok = line.decode("ascii", "replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if tok[1] == "list":
                elements[-1][2].append((tok[4], None))
            else:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        elif tok[0] == "end_header":
            break
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no format line")
    return fmt, elements


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Vertices of a PLY (binary little/big endian or ascii) as {'points' (M,3) float32,
    'normals' (M,3) float32 (if present), 'colors' (M,3) uint8 (if present)}. The vertex
    element must come first and have no list properties."""
    path = Path(path)
    with open(path, "rb") as fh:
        fmt, elements = _read_ply_header(fh, path)
        if not elements or elements[0][0] != "vertex":
            raise ValueError(f"{path}: first PLY element is not 'vertex'")
        _, count, props = elements[0]
        if any(t is None for _, t in props):
            raise ValueError(f"{path}: list properties in the vertex element are not supported")
        if fmt == "ascii":
            data = np.loadtxt(fh, max_rows=count, ndmin=2) if count else np.zeros((0, len(props)))
            cols = {name: data[:, i] for i, (name, _) in enumerate(props)}
        else:
            endian = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(name, endian + t) for name, t in props])
            arr = np.frombuffer(fh.read(dt.itemsize * count), dtype=dt, count=count)
            cols = {name: arr[name] for name, _ in props}
    out = {"points": np.stack([cols["x"], cols["y"], cols["z"]], 1).astype(np.float32)}
    if all(k in cols for k in ("nx", "ny", "nz")):
        out["normals"] = np.stack([cols["nx"], cols["ny"], cols["nz"]], 1).astype(np.float32)
    for names in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(k in cols for k in names):
            out["colors"] = np.stack([cols[k] for k in names], 1).astype(np.uint8)
            break
    return out


def ply_vertex_count(path: str | os.PathLike) -> int:
    """Vertex count from a PLY header (reads only the header)."""
    with open(path, "rb") as fh:
        _, elements = _read_ply_header(fh, path)
    return next((n for name, n, _ in elements if name == "vertex"), 0)


# ---------------------------------------------------------------------------------------------
# PFM and COLMAP .bin maps
# ---------------------------------------------------------------------------------------------
def write_pfm(path: str | os.PathLike, image: np.ndarray) -> Path:
    """PFM of a (H, W) or (H, W, 3) float32 image, little-endian (scale -1), rows bottom to top."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        head = b"Pf"
    elif img.ndim == 3 and img.shape[2] == 3:
        head = b"PF"
    else:
        raise ValueError(f"PFM needs (H, W) or (H, W, 3), got {img.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(head + b"\n" + f"{img.shape[1]} {img.shape[0]}\n".encode() + b"-1.0\n")
        fh.write(np.ascontiguousarray(img[::-1]).astype("<f4").tobytes())
    return path


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """(H, W) or (H, W, 3) float32 image of a PFM file (either endianness)."""
    with open(path, "rb") as fh:
        head = fh.readline().strip()
        if head not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file")
        dims = fh.readline().split()
        while len(dims) < 2:  # width and height may sit on separate lines
            dims += fh.readline().split()
        w, h = int(dims[0]), int(dims[1])
        scale = float(fh.readline().strip())
        c = 3 if head == b"PF" else 1
        dt = "<f4" if scale < 0 else ">f4"
        data = np.frombuffer(fh.read(4 * w * h * c), dtype=dt, count=w * h * c)
    img = data.reshape((h, w, c) if c == 3 else (h, w))[::-1]
    return np.ascontiguousarray(img, dtype=np.float32)


def write_colmap_bin(path: str | os.PathLike, array: np.ndarray) -> Path:
    """COLMAP dense map (`mvs::Mat<float>`): ASCII `W&H&C&`, then float32 little-endian,
    channel plane by plane, each plane row by row (index = c*W*H + row*W + col).

    array: (H, W) depth map or (H, W, C) map (normals: C = 3).
    """
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"COLMAP maps are (H, W) or (H, W, C), got {a.shape}")
    h, w, c = a.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(f"{w}&{h}&{c}&".encode("ascii"))
        fh.write(np.ascontiguousarray(a.transpose(2, 0, 1)).astype("<f4").tobytes())
    return path


def read_colmap_bin(path: str | os.PathLike) -> np.ndarray:
    """Map of a COLMAP dense `.bin` file: (H, W) when it has one channel, else (H, W, C)."""
    with open(path, "rb") as fh:
        raw = fh.read()
    m = re.match(rb"(\d+)&(\d+)&(\d+)&", raw[:64])
    if m is None:
        raise ValueError(f"{path}: not a COLMAP dense map (no 'W&H&C&' header)")
    w, h, c = (int(x) for x in m.groups())
    data = np.frombuffer(raw, dtype="<f4", count=w * h * c, offset=m.end())
    a = data.reshape(c, h, w).transpose(1, 2, 0).astype(np.float32)
    return a[:, :, 0].copy() if c == 1 else np.ascontiguousarray(a)


# ---------------------------------------------------------------------------------------------
# map helpers and previews
# ---------------------------------------------------------------------------------------------
def resize_nearest(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Nearest resize of (h, w) or (h, w, C) to (H, W), pixel centres aligned (out centre o
    takes in index floor((o + 0.5) * h / H)); no interpolation across invalid pixels."""
    H, W = int(hw[0]), int(hw[1])
    h, w = image.shape[:2]
    if (h, w) == (H, W):
        return image
    ri = np.clip(np.floor((np.arange(H) + 0.5) * h / H).astype(np.int64), 0, h - 1)
    ci = np.clip(np.floor((np.arange(W) + 0.5) * w / W).astype(np.int64), 0, w - 1)
    return image[ri][:, ci]


def _put(img, text, org, scale=0.4):
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def robust_depth_range(depth: np.ndarray, percentiles: tuple[float, float] = (2.0, 98.0)
                       ) -> tuple[float, float]:
    """(lo, hi) percentiles of the valid (finite, > 0) values of a depth map (H, W);
    (0, 1) when none is valid."""
    d = np.asarray(depth, dtype=np.float32)
    vals = d[np.isfinite(d) & (d > 0)]
    if vals.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(vals, list(percentiles))
    return float(lo), float(hi)


def depth_preview(depth: np.ndarray, depth_range: tuple[float, float] | None = None,
                  colorbar: bool = True) -> np.ndarray:
    """RGB (H, W [+ bar], 3) uint8 preview: turbo colour map over the depth range (near = red
    end), invalid (0) black, and a labelled colour bar on the right showing the range.
    depth_range: explicit (lo, hi); None uses `robust_depth_range(depth)` (2nd-98th percentile
    of this map's valid depths; a view's search range is much wider than the object)."""
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    lo, hi = robust_depth_range(d) if depth_range is None else depth_range
    lo, hi = float(lo), float(hi)
    if hi <= lo:
        hi = lo + 1e-6
    t = np.clip((d - lo) / (hi - lo), 0, 1)
    code = (255 * (1 - t)).astype(np.uint8)  # near -> 255 (red end of turbo)
    bgr = cv2.applyColorMap(code, cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    if colorbar:
        H = d.shape[0]
        bar_w, text_w = max(8, H // 24), 64
        bar = np.zeros((H, bar_w + text_w, 3), np.uint8)
        ramp = np.linspace(255, 0, H).astype(np.uint8)[:, None]  # top = near
        bar[:, :bar_w] = cv2.applyColorMap(np.repeat(ramp, bar_w, 1), cv2.COLORMAP_TURBO)
        for frac, val in ((0.0, lo), (0.5, (lo + hi) / 2), (1.0, hi)):
            y = int(np.clip(frac * (H - 1), 10, H - 4))
            _put(bar, f"{val:.4g}", (bar_w + 3, y))
        bgr = np.concatenate([bgr, bar], axis=1)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def normal_preview(normal: np.ndarray) -> np.ndarray:
    """RGB (H, W, 3) uint8 of unit normals (H, W, 3), camera frame: (n + 1) / 2 per axis
    (x -> red, y -> green, z -> blue); zero normals black."""
    n = np.asarray(normal, dtype=np.float32)
    valid = np.linalg.norm(n, axis=-1) > 1e-6
    rgb = np.clip((n + 1) * 127.5, 0, 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def png_bytes(rgb: np.ndarray) -> bytes:
    """PNG encoding of an RGB uint8 (H, W, 3) or grey (H, W) image."""
    img = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {rgb.shape}, dtype {rgb.dtype}")
    return buf.tobytes()


def depth_preview_png(depth: np.ndarray, depth_range: tuple[float, float] | None = None) -> bytes:
    """PNG bytes of `depth_preview(depth, depth_range)` (what `patchflow export` writes to
    preview/ and the REST API serves as depth_<view>.png)."""
    return png_bytes(depth_preview(depth, depth_range))


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 (H, W, 3) or grey image as PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        path.write_bytes(png_bytes(rgb))
    except (OSError, ValueError) as err:
        raise OSError(f"{path}: could not write PNG ({err})") from None
    return path


# ---------------------------------------------------------------------------------------------
# COLMAP text sparse model (so COLMAP's stereo_fusion / meshing can take over)
# ---------------------------------------------------------------------------------------------
def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2 * np.sqrt(tr + 1)
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def write_colmap_text_model(folder: str | os.PathLike, names: list[str], K: np.ndarray,
                            cam_T_world: np.ndarray, sizes: np.ndarray, points: np.ndarray | None = None,
                            observations: list[tuple[np.ndarray, np.ndarray]] | None = None,
                            colors: np.ndarray | None = None) -> Path:
    """COLMAP text model: cameras.txt (one PINHOLE camera per image), images.txt, points3D.txt.

    K: (N, 3, 3) intrinsics at `sizes` (N, 2) (H, W), (0, 0) pixel-centre convention (COLMAP's
    is (0.5, 0.5), so cx, cy and keypoints are shifted by +0.5 here); cam_T_world: (N, 4, 4).
    points: (P, 3) world points; observations: per image (point ids (M,) int, uv (M, 2) pixels);
    colors: (P, 3) uint8. COLMAP's fusion picks the images to compare from shared points, so a
    dense workspace needs them. Points observed fewer than twice are dropped.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n_img = len(names)
    obs = observations if observations is not None else [(np.zeros(0, np.int64), np.zeros((0, 2)))] * n_img
    P = 0 if points is None else len(points)
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(P)]
    for i, (pid, _) in enumerate(obs):
        for k, p in enumerate(np.asarray(pid, dtype=np.int64)):
            tracks[p].append((i + 1, k))
    keep = np.array([len(t) >= 2 for t in tracks], dtype=bool)
    new_id = np.cumsum(keep)  # 1-based ids of kept points
    with open(folder / "cameras.txt", "w") as fc, open(folder / "images.txt", "w") as fi:
        fc.write("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        fi.write("# Image list with two lines of data per image:\n"
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for i, name in enumerate(names):
            k = K[i]
            h, w = int(sizes[i][0]), int(sizes[i][1])
            fc.write(f"{i + 1} PINHOLE {w} {h} {k[0, 0]:.17g} {k[1, 1]:.17g} {k[0, 2] + 0.5:.17g} {k[1, 2] + 0.5:.17g}\n")
            q = _quat_wxyz(cam_T_world[i][:3, :3])
            t = cam_T_world[i][:3, 3]
            fi.write(f"{i + 1} {q[0]:.17g} {q[1]:.17g} {q[2]:.17g} {q[3]:.17g} "
                     f"{t[0]:.17g} {t[1]:.17g} {t[2]:.17g} {i + 1} {name}\n")
            pid, uv = obs[i]
            items = [f"{u + 0.5:.3f} {v + 0.5:.3f} {int(new_id[p]) if keep[p] else -1}"
                     for (u, v), p in zip(np.asarray(uv).reshape(-1, 2), np.asarray(pid, dtype=np.int64))]
            fi.write(" ".join(items) + "\n")
    with open(folder / "points3D.txt", "w") as fp:
        fp.write("# 3D point list with one line of data per point:\n"
                 "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        for p in np.flatnonzero(keep):
            x = points[p]
            c = colors[p] if colors is not None else (128, 128, 128)
            track = " ".join(f"{i} {k}" for i, k in tracks[p])
            fp.write(f"{int(new_id[p])} {x[0]:.9g} {x[1]:.9g} {x[2]:.9g} {int(c[0])} {int(c[1])} {int(c[2])} 0 {track}\n")
    return folder
