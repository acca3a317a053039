"""Scenes on object storage: `scene.path: s3://bucket/prefix` read through a local mirror.

The readers (COLMAP, MVSNet) work on local files, and only the process that imports a scene
reads it (the driver; workers read the images from the job store). So a remote scene is
mirrored into a cache folder first: the files the spec names (the image folder and the sparse
model, or the image folder, cams/ and pair.txt), nothing else under the prefix. A file is
downloaded again only when its size or ETag changed since the last mirror (a manifest in the
cache folder records them), and local files the prefix no longer has are removed, so the
mirror is the prefix's current content. Credentials and endpoint: the same as s3:// stores
(`storage.store.s3_storage_options`: the AWS_* variables, a profile, instance roles).

Cache folder: $PATCHFLOW_SCENE_CACHE, else ~/.cache/patchflow/scenes; one sub-folder per URL.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path, PurePosixPath

from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.spec import ColmapSource, JobSpec
from patchflow.storage.store import fsspec_for, is_url

__all__ = ["is_remote_scene", "mirror_scene", "scene_cache_root"]

MANIFEST = ".patchflow-mirror.json"


def is_remote_scene(spec: JobSpec) -> bool:
    return is_url(spec.scene.path)


def scene_cache_root() -> Path:
    env = os.environ.get("PATCHFLOW_SCENE_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "patchflow" / "scenes"


def _folders(spec: JobSpec) -> list[tuple[str, str, bool]]:
    """(spec field, path relative to the scene prefix, is a folder) of what the readers open."""
    src = spec.scene
    if isinstance(src, ColmapSource):
        return [("scene.images_dir", src.images_dir, True), ("scene.sparse_dir", src.sparse_dir, True)]
    return [("scene.images_dir", src.images_dir, True), ("scene.cams_dir", src.cams_dir, True),
            ("scene.pair_file", src.pair_file, False)]


def _relative_inside(value: str, field: str, url: str) -> str:
    p = PurePosixPath(value)
    if p.is_absolute() or ".." in p.parts or is_url(value):
        raise PatchflowInputError(
            f"{field} '{value}' must be a path inside the scene prefix {url} (no '..', not "
            "absolute) when scene.path is an object-store URL", field=field)
    return str(p)


def mirror_scene(spec: JobSpec) -> JobSpec:
    """The spec with `scene.path` replaced by an up-to-date local mirror of the remote scene.

    Raises PatchflowInputError naming scene.path (or the folder field) when the prefix, or a
    folder the spec names, is missing or unreadable (bad credentials, unknown bucket).
    """
    url = str(spec.scene.path).rstrip("/")
    try:
        fs, root = fsspec_for(url)
    except Exception as err:  # noqa: BLE001 - StoreError / missing s3fs: one message
        raise PatchflowInputError(f"cannot open {url}: {err}", field="scene.path") from None
    folders = [(field, _relative_inside(rel, field, url), is_dir) for field, rel, is_dir in _folders(spec)]
    local = scene_cache_root() / hashlib.sha1(url.encode()).hexdigest()[:16]
    local.mkdir(parents=True, exist_ok=True)
    wanted: dict[str, dict] = {}
    try:
        if not fs.exists(root):
            raise PatchflowInputError(f"{url}: no such scene prefix (bucket or key missing)",
                                      field="scene.path")
        for field, rel, is_dir in folders:
            remote = f"{root}/{rel}"
            if is_dir:
                infos = fs.find(remote, detail=True)
                if not infos:
                    raise PatchflowInputError(f"{url}/{rel}: folder missing or empty", field=field)
            else:
                if not fs.exists(remote):
                    raise PatchflowInputError(f"{url}/{rel}: file missing", field=field)
                infos = {remote: fs.info(remote)}
            for key, info in infos.items():
                if info.get("type") == "directory":
                    continue
                relkey = key[len(root) + 1:] if key.startswith(root + "/") else key
                wanted[relkey] = {"size": int(info.get("size") or 0),
                                  "etag": str(info.get("ETag") or info.get("etag") or "")}
    except PatchflowInputError:
        raise
    except (PermissionError, OSError, ValueError) as err:
        raise PatchflowInputError(f"cannot read {url}: {type(err).__name__}: {err}",
                                  field="scene.path") from None
    manifest_path = local / MANIFEST
    try:
        have = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    except ValueError:
        have = {}
    stale = [k for k, v in wanted.items() if have.get(k) != v or not (local / k).is_file()]
    if stale:
        targets = [local / k for k in stale]
        for t in targets:
            t.parent.mkdir(parents=True, exist_ok=True)
        try:
            fs.get([f"{root}/{k}" for k in stale], [str(t) for t in targets])
        except (PermissionError, OSError) as err:
            raise PatchflowInputError(f"cannot download {url}: {type(err).__name__}: {err}",
                                      field="scene.path") from None
    for _, rel, is_dir in folders:  # files the prefix no longer has
        base = local / rel
        if is_dir and base.is_dir():
            for f in base.rglob("*"):
                if f.is_file() and str(f.relative_to(local).as_posix()) not in wanted:
                    f.unlink()
    tmp = manifest_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(wanted, sort_keys=True))
    os.replace(tmp, manifest_path)
    return spec.model_copy(update={"scene": spec.scene.model_copy(update={"path": str(local)})})

