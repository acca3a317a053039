"""Small camera and resolution helpers shared by the readers, the engine, fusion and the store.

Pure numpy. Pixel-centre convention: top-left pixel centre at (0, 0). Owns the network's
output scales (`NETWORK_SCALES`, the features the store keeps) and the rule mapping a stage
scale to the nearest of them.
"""
from __future__ import annotations

import math

import numpy as np

NETWORK_SCALES: tuple[float, ...] = (0.125, 0.25, 0.5)
"""Resolutions of the three network outputs as fractions of the input image, coarse to fine
(`pipeline.networks`; the store keeps features and coplanarity at each)."""


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy) = (new_w / w, new_h / h).

    K: (3, 3) float64, (0, 0) pixel-centre convention. Returns a new (3, 3) float64 array.
    Pixel edges scale, so centres map as c' = (c + 0.5) * s - 0.5.
    """
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def scaled_size(h: int, w: int, scale: float) -> tuple[int, int]:
    """Size (h, w) of an image at `scale` of (h, w); every stage and store array uses this."""
    return max(1, int(round(h * scale))), max(1, int(round(w * scale)))


def nearest_network_scale(scale: float) -> int:
    """Index into NETWORK_SCALES of the network scale nearest to a stage scale, by ratio
    (|log(scale / s)|): the features a stage at `scale` uses, resampled to its size."""
    return int(np.argmin([abs(math.log(scale / s)) for s in NETWORK_SCALES]))


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_T_world (4, 4) float64 of a camera at `center` (3,) world looking at `target` (3,).

    OpenCV axes: x right, y down, z forward; `up` (3,) is the world up direction (image y
    points along -up). Looking along `up` itself, x is any direction perpendicular to z.
    """
    center = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=0)  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def camera_center(cam_T_world: np.ndarray) -> np.ndarray:
    """World position (3,) of the camera centre of a (4, 4) world-to-camera transform."""
    R = cam_T_world[:3, :3]
    t = cam_T_world[:3, 3]
    return -R.T @ t


def relative_pose(src_T_world: np.ndarray, ref_T_world: np.ndarray) -> np.ndarray:
    """src_T_ref (4, 4): maps reference-camera points to source-camera points."""
    return src_T_world @ np.linalg.inv(ref_T_world)
