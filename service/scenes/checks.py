"""Checks of one camera every scene reader applies: a pose is a finite rigid transform and
intrinsics are a finite pinhole matrix. Raises PatchflowInputError naming file and field.
"""
from __future__ import annotations

import numpy as np

from patchflow.service.scenes.paths import scene_error

__all__ = ["ROTATION_TOL", "check_K", "check_pose"]

ROTATION_TOL = 1e-4  # max |R R^T - I| entry of a valid rotation


def check_pose(cam_T_world: np.ndarray, path, field: str) -> None:
    if not np.all(np.isfinite(cam_T_world)):
        raise scene_error("pose contains NaN or infinite values", path, field)
    R = cam_T_world[:3, :3]
    dev = float(np.abs(R @ R.T - np.eye(3)).max())
    if dev > ROTATION_TOL:
        raise scene_error(f"rotation is not orthonormal (max |R R^T - I| = {dev:.3g})", path, field)
    if np.linalg.det(R) < 0:
        raise scene_error("rotation has determinant -1 (a reflection, not a rotation)", path, field)


def check_K(K: np.ndarray, path, field: str) -> None:
    if not np.all(np.isfinite(K)):
        raise scene_error("intrinsics contain NaN or infinite values", path, field)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise scene_error(f"focal length must be > 0, got fx={K[0, 0]:g}, fy={K[1, 1]:g}", path, field)
    if abs(K[2, 2] - 1.0) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise scene_error("intrinsics must have last row (0, 0, 1) and K[1,0] = 0", path, field)

