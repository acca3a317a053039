"""Image files of a scene: header probing (size and truncation without decoding), decoding to
(H, W, 3) uint8 RGB, the working size and the working image (undistorted, downsized).

Raises PatchflowInputError naming the file for unreadable, truncated or mis-sized images.
Knows nothing about camera models or view selection.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from patchflow.service.scenes.paths import scene_error

if TYPE_CHECKING:
    from patchflow.service.scenes.types import LoadedScene

__all__ = [
    "load_working_image",
    "probe_image",
    "read_image_rgb",
    "verify_image_decodes",
    "working_size",
]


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
        raise scene_error("image file does not exist", path, "image")
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(65536)
            if size > 65536:
                f.seek(max(0, size - 64))
            tail = f.read(64) if size > 65536 else head[-64:]
    except OSError as e:
        raise scene_error(f"cannot read image: {e}", path, "image") from None
    if size == 0:
        raise scene_error("image file is empty", path, "image")
    hw = _png_size(head)
    if hw is not None:
        if b"IEND" not in tail:
            raise scene_error("PNG file is truncated (no IEND chunk at its end)", path, "image")
    elif head[:2] == b"\xff\xd8":
        hw = _jpeg_size(head)
        if hw is None and size > 65536:
            hw = _jpeg_size(path.read_bytes())
        if b"\xff\xd9" not in tail.rstrip(b"\x00\r\n "):
            raise scene_error("JPEG file is truncated (no end-of-image marker)", path, "image")
        if hw is None:
            raise scene_error("JPEG file has no frame header (corrupt)", path, "image")
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise scene_error("not a readable image (OpenCV cannot decode it)", path, "image")
        hw = (int(img.shape[0]), int(img.shape[1]))
    if hw[0] <= 0 or hw[1] <= 0:
        raise scene_error(f"image has an invalid size {hw[1]}x{hw[0]}", path, "image")
    return hw


def _to_rgb_u8(img: np.ndarray, path: Path) -> np.ndarray:
    """Any cv2.IMREAD_UNCHANGED result (gray, BGR, BGRA; uint8/uint16/float) -> (H,W,3) uint8 RGB."""
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise scene_error(f"unsupported pixel type {img.dtype}", path, "image")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2RGB)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise scene_error(f"unsupported image layout {img.shape}", path, "image")


def read_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file at its own resolution.

    IMREAD_UNCHANGED ignores EXIF orientation, as COLMAP does: cameras describe the stored
    pixel array.
    """
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise scene_error("not a readable image (OpenCV cannot decode it)", path, "image")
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
        raise scene_error(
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
        raise scene_error("not a readable image (OpenCV cannot decode it)", path, "image")

