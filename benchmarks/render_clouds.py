"""Render point clouds (PLY) to PNG snapshots with a plain numpy projection and z-buffered
square splats (no OpenGL: works headless).

Each cloud gives one PNG: a row of orbit views (azimuths around the cloud's centre), or the
exact view of an input camera of a job store (--store, --view). Colours are the cloud's own
(`--mode color`), normals shaded by a head light (`--mode normal`) or depth (`--mode depth`).

    .venv/bin/python benchmarks/render_clouds.py out/job.ply --out snaps/ [--azimuths 0,90,180,270]
    .venv/bin/python benchmarks/render_clouds.py out/job.ply --store out/job.zarr --view 0 --out v0.png
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from patchflow.pipeline.camera import look_at  # noqa: E402 - after the path insert


def load_cloud(path: Path) -> dict:
    from patchflow.storage.export import read_ply

    try:
        return read_ply(path)
    except (ValueError, KeyError):
        import open3d as o3d

        pc = o3d.io.read_point_cloud(str(path))
        out = {"points": np.asarray(pc.points, np.float32)}
        if pc.has_normals():
            out["normals"] = np.asarray(pc.normals, np.float32)
        if pc.has_colors():
            out["colors"] = (np.asarray(pc.colors) * 255).round().astype(np.uint8)
        return out


def render(points: np.ndarray, rgb: np.ndarray, K: np.ndarray, cam_T_world: np.ndarray, hw: tuple[int, int],
           point_px: int = 1, background=(255, 255, 255)) -> np.ndarray:
    """RGB (H, W, 3) uint8 image of points (M, 3) world with colours rgb (M, 3) uint8 seen by
    camera K (3, 3) / cam_T_world (4, 4); each point a (2 r + 1)^2 square, nearest wins."""
    H, W = hw
    x = points.astype(np.float64) @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = x[:, 2]
    front = z > 1e-6
    x, z, rgb = x[front], z[front], rgb[front]
    u = np.rint(K[0, 0] * x[:, 0] / z + K[0, 1] * x[:, 1] / z + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * x[:, 1] / z + K[1, 2]).astype(np.int64)
    order = np.argsort(-z, kind="stable")  # far first: nearer points overwrite
    u, v, z, rgb = u[order], v[order], z[order], rgb[order]
    img = np.empty((H, W, 3), np.uint8)
    img[:] = background
    zbuf = np.full((H, W), np.inf)
    r = int(point_px)
    offsets = [(dx, dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]
    # centre pixels last so a point's own pixel beats its neighbours' splats at equal depth
    offsets.sort(key=lambda o: -(abs(o[0]) + abs(o[1])))
    for dx, dy in offsets:
        uu, vv = u + dx, v + dy
        ok = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
        uu, vv, zz, cc = uu[ok], vv[ok], z[ok], rgb[ok]
        # splats grow the point outward: slightly behind its centre so real surfaces win
        zz = zz * (1 + 0.002 * (abs(dx) + abs(dy)))
        closer = zz < zbuf[vv, uu]
        uu, vv, zz, cc = uu[closer], vv[closer], zz[closer], cc[closer]
        # within one pass several points hit one pixel; sorted far->near, the last (nearest) wins
        zbuf[vv, uu] = np.minimum(zbuf[vv, uu], zz)
        img[vv, uu] = cc
    return img


def shade(cloud: dict, mode: str, cam_T_world: np.ndarray) -> np.ndarray:
    pts = cloud["points"]
    if mode == "color" and "colors" in cloud:
        return cloud["colors"]
    if mode in ("color", "normal") and "normals" in cloud:
        n_cam = cloud["normals"] @ cam_T_world[:3, :3].T
        lam = np.clip(-n_cam[:, 2], 0, 1)  # head light
        g = (40 + 215 * lam).astype(np.uint8)
        return np.stack([g, g, g], 1)
    z = pts @ cam_T_world[2, :3] + cam_T_world[2, 3]
    lo, hi = np.percentile(z, [2, 98])
    code = (255 * (1 - np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1))).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(code[:, None], cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)[:, 0]


def orbit_views(points: np.ndarray, azimuths: list[float], elevation: float, up: np.ndarray, hw,
                fov_deg: float = 40.0, front: np.ndarray | None = None):
    """(K, cam_T_world) per azimuth around the robust centre, distance fitting the cloud;
    azimuth 0 looks from `front` (a direction from the centre towards the viewers)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    centre = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo) / 2
    H, W = hw
    f = 0.5 * min(H, W) / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    dist = 1.1 * radius / np.sin(np.radians(fov_deg) / 2)
    up = up / np.linalg.norm(up)
    a = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, a)
    if front is not None and np.linalg.norm(front - (front @ up) * up) > 1e-6:
        e1 = front - (front @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    out = []
    for az in azimuths:
        t, el = np.radians(az), np.radians(elevation)
        d = np.cos(el) * (np.cos(t) * e1 + np.sin(t) * e2) + np.sin(el) * up
        out.append((K, look_at(centre + dist * d, centre, up)))
    return out


def auto_up(points: np.ndarray, store=None) -> np.ndarray:
    """Up direction: minus the mean camera y axis of a store's cameras, else world +z."""
    if store is not None:
        meta = store.read_scene()
        ys = meta.cam_T_world[:, 1, :3]  # camera y axis (down) in world coordinates
        up = -ys.mean(0)
        if np.linalg.norm(up) > 1e-6:
            return up / np.linalg.norm(up)
    return np.array([0.0, 0.0, 1.0])


def auto_front(cloud: dict, store=None) -> np.ndarray | None:
    """Direction from the cloud towards its viewers: mean camera centre of a store, else the
    mean normal (fused normals face the cameras that saw them)."""
    if store is not None:
        meta = store.read_scene()
        R, t = meta.cam_T_world[:, :3, :3], meta.cam_T_world[:, :3, 3]
        centres = -np.einsum("nji,nj->ni", R, t)
        return centres.mean(0) - np.median(cloud["points"], axis=0)
    if "normals" in cloud:
        return cloud["normals"].astype(np.float64).mean(0)
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("clouds", nargs="+", help="PLY files")
    ap.add_argument("--out", required=True, help="PNG file (one cloud) or folder (<stem>.png per cloud)")
    ap.add_argument("--size", default="800x600", help="WxH of one view")
    ap.add_argument("--azimuths", default="0,90,180,270", help="orbit views, degrees")
    ap.add_argument("--elevation", type=float, default=25.0, help="orbit elevation, degrees")
    ap.add_argument("--up", default="auto", help="world up 'x,y,z'; auto: from --store cameras, else +z")
    ap.add_argument("--store", help="job store: use its cameras (--view) and their up direction")
    ap.add_argument("--view", type=int, default=None, help="render from this input camera of --store")
    ap.add_argument("--mode", choices=("color", "normal", "depth"), default="color")
    ap.add_argument("--point-px", type=int, default=1, help="splat radius, pixels")
    ap.add_argument("--max-points", type=int, default=3_000_000, help="subsample larger clouds")
    args = ap.parse_args()
    W, H = (int(x) for x in args.size.lower().split("x"))
    store = None
    if args.store:
        from patchflow.storage.store import JobStore

        store = JobStore.open(args.store, read_only=True)
    out = Path(args.out)
    for path in map(Path, args.clouds):
        cloud = load_cloud(path)
        n = len(cloud["points"])
        if n == 0:
            print(f"{path}: empty cloud, skipped", file=sys.stderr)
            continue
        if n > args.max_points:
            keep = np.random.default_rng(0).choice(n, args.max_points, replace=False)
            cloud = {k: v[keep] for k, v in cloud.items()}
        if store is not None and args.view is not None:
            meta = store.read_scene()
            Hv, Wv = (int(x) for x in meta.sizes[args.view])
            s = W / Wv
            from patchflow.pipeline.camera import scale_intrinsics

            views = [(scale_intrinsics(meta.K[args.view], s, s), meta.cam_T_world[args.view])]
            hw = (int(round(Hv * s)), W)
        else:
            up = auto_up(cloud["points"], store) if args.up == "auto" else np.array([float(x) for x in args.up.split(",")])
            views = orbit_views(cloud["points"], [float(a) for a in args.azimuths.split(",")], args.elevation, up,
                                (H, W), front=auto_front(cloud, store))
            hw = (H, W)
        tiles = [render(cloud["points"], shade(cloud, args.mode, T), K, T, hw, args.point_px) for K, T in views]
        img = np.concatenate(tiles, axis=1)
        target = out if (len(args.clouds) == 1 and out.suffix.lower() == ".png") else out / f"{path.stem}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(target), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        print(f"{path}: {n} points -> {target} ({img.shape[1]}x{img.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
