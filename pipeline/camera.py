"""Small camera helpers shared by the readers, the engine and fusion.

Pure numpy/torch. Pixel-centre convention: top-left pixel centre at (0, 0).
"""
from __future__ import annotations

import numpy as np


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


def camera_center(cam_T_world: np.ndarray) -> np.ndarray:
    """World position (3,) of the camera centre of a (4, 4) world-to-camera transform."""
    R = cam_T_world[:3, :3]
    t = cam_T_world[:3, 3]
    return -R.T @ t


def relative_pose(src_T_world: np.ndarray, ref_T_world: np.ndarray) -> np.ndarray:
    """src_T_ref (4, 4): maps reference-camera points to source-camera points."""
    return src_T_world @ np.linalg.inv(ref_T_world)
