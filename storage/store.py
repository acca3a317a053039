"""The job store: one Zarr v3 directory (LocalStore) per reconstruction job.

Owns the on-disk layout, typed reads and writes, and the done-markers that make a job
resumable. It knows nothing about Ray or the job spec's fields (it keeps the spec as opaque
JSON); the service decides what to compute, this module only says what is complete.

Layout (view index `v` as `v%05d`, scale index `s<i>`, stage `stage<k>`, part `part%05d`):

    job.zarr/                          attrs: format, format_version, patchflow_version,
                                              job_json, spec_hash, state, state_at
      scene/images/v00000              uint8   (H, W, 3) RGB          chunks <= (512, 512, 3)
      scene/masks/v00000               uint8   (H, W) 1 = reconstruct (only with masks / a ROI)
      scene/cameras/                   group;  attrs: names, has_points3d, done marker
        K                              float64 (N, 3, 3)  working resolution, (0,0) centre
        cam_T_world                    float64 (N, 4, 4)  world-to-camera
        sizes, original_sizes          int64   (N, 2)     (H, W)
        depth_ranges                   float64 (N, 2)     (min, max)
        pairs                          int64   (N, S)     -1 padded
        pair_scores                    float64 (N, S)
        ref_views                      int64   (R,)
        points3d                       float64 (P, 3)     only when has_points3d
      features/s<i>/v00000             float16 (C, H, W)                chunks <= (C, 256, 256)
      coplanarity/s<i>/v00000          float16 (9, H, W)                chunks <= (9, 256, 256)
      stage<k>/v00000/                 group;  done marker on the group
        depth, score                   float32 (H, W)                   chunks <= (256, 256)
        normal                         float32 (3, H, W)                chunks <= (3, 256, 256)
        visibility                     float32 (S, H, W)                chunks <= (S, 256, 256)
      fused/part00000/                 group;  done marker on the group
        points, normals                float32 (M, 3)                   chunks <= (65536, 3)
        colors                         uint8   (M, 3)
      confidence/v00000/               group;  done marker on the group (written by fusion,
                                               fusion resolution = working size)
        confidence                     float32 (H, W) in [0, 1]: cost x geometric confidence
        cost_confidence                float32 (H, W) in [0, 1] from the final cost (0 = no depth)
        consistent_views               uint8   (H, W) agreeing views (geometric agreement)
        keep                           uint8   (H, W) 1 = kept by fusion (both masks)
      _done/<node key>                 empty file per complete node (the done index), e.g.
                                       _done/stage2/v00017, _done/fused/part00003
      _lease/gen-000000001.json        the writer lease of the job writing the store (see
                                       storage/lease.py); no store content

Where: a local folder (zarr LocalStore) or an object-store URL `s3://bucket/prefix` (zarr
FsspecStore over s3fs; credentials and endpoint from the AWS environment, see
`s3_storage_options`). Both hold the same keys.

Compression: Blosc zstd, clevel 5, byte shuffle. Spatial chunks never exceed the sizes above
and are chosen to split each axis evenly (1920 rows -> 8 chunks of 240), so one worker reads
tiles, never a whole scene. No sharding: every array has exactly one writer, so no chunk is
ever shared by two writers.

Done-markers: an array (or a maps/fused group) is complete when its `zarr.json` carries
`done: true`; the single owner writes it after the data, then its done-index entry (a rewrite
deletes the entry first). The index lets `done_indices` answer "which views are complete at
stage k" from one listing (one LIST request on S3) instead of one metadata read per view;
stores written before it (no `done_index` root attribute) are scanned node by node. A LocalStore key is replaced by
rename, so a reader sees either the old or the new metadata. Writing an incomplete array
rewrites it from scratch; with `overwrite=False` a complete array is left alone and the write
returns False. Inputs are checked before anything on disk is touched, so bad input never
damages what is already computed. Optional `attrs` given to a write are stored with the done
marker and returned by `JobStore.marker` (the service records which run computed what).
Only the driver writes the root attributes (`create`, `set_state`); parallel tasks write only
their own arrays.

`JobStore` pickles as its path (the zarr handles are reopened lazily), so it can be passed to
Ray tasks or subprocesses.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Iterator
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr
from zarr.codecs import BloscCodec
from zarr.storage import LocalStore

from patchflow.pipeline.camera import NETWORK_SCALES
from patchflow.pipeline.types import SceneMeta, StageMaps
from patchflow.storage.lease import read_lease
from patchflow.storage.location import (  # noqa: F401 - part of this module's interface
    LEASE_DIR,
    NON_CONTENT,
    StoreError,
    fsspec_for,
    is_url,
    s3_storage_options,
)

FORMAT = "patchflow-job-store"
FORMAT_VERSION = 1
IMAGE_CHUNK_PX = 512
MAP_CHUNK_PX = 256
POINT_CHUNK_ROWS = 65536
NUM_NETWORK_SCALES = len(NETWORK_SCALES)  # features/coplanarity arrays per view
MAP_NAMES = ("depth", "normal", "visibility", "score")
FUSED_NAMES = ("points", "normals", "colors")
CONFIDENCE_NAMES = {"confidence": np.float32, "cost_confidence": np.float32, "consistent_views": np.uint8,
                    "keep": np.uint8}
_RESERVED_MARKER_KEYS = {"done_at"}
DONE_INDEX = "_done"
_CAMERA_ARRAYS = (
    "K",
    "cam_T_world",
    "sizes",
    "original_sizes",
    "depth_ranges",
    "pairs",
    "pair_scores",
    "ref_views",
)


class StoreMismatchError(StoreError):
    """The store already holds a different job."""


def _compressors() -> BloscCodec:
    return BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")


def _chunk_len(n: int, target: int) -> int:
    """Chunk length <= target that splits an axis of length n into equal-ish pieces."""
    if n <= 0:
        return 1
    pieces = math.ceil(n / target)
    return math.ceil(n / pieces)


def _version() -> str:
    try:
        return version("patchflow")
    except Exception:  # pragma: no cover - not installed
        return "unknown"


def _vkey(view: int) -> str:
    return f"v{int(view):05d}"


def _pkey(part: int) -> str:
    return f"part{int(part):05d}"


def _to_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return x
    raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")


def _as_array(x: Any) -> np.ndarray:
    """numpy view of a tensor, array or nested list."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _check_float(arr: np.ndarray, name: str) -> None:
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name}: expected a real-valued array, got dtype {arr.dtype}")


def _check_attrs(attrs: dict | None) -> dict:
    if attrs is None:
        return {}
    if not isinstance(attrs, dict):
        raise ValueError(f"attrs must be a dict, got {type(attrs).__name__}")
    bad = _RESERVED_MARKER_KEYS & set(attrs)
    if bad:
        raise ValueError(f"attrs may not use reserved keys {sorted(bad)}")
    try:
        return json.loads(json.dumps(attrs))
    except (TypeError, ValueError) as err:
        raise ValueError(f"attrs must be JSON-serialisable: {err}") from None


def _json_diff(a: str, b: str) -> str:
    """Dotted paths of the fields in which two JSON documents differ, e.g. 'name,
    scene.view_selection' (at most 8 named; for messages)."""
    try:
        da, db = json.loads(a), json.loads(b)
    except ValueError:
        return "job_json"
    if not (isinstance(da, dict) and isinstance(db, dict)):
        return "job_json"
    paths: list[str] = []
    _diff_paths(da, db, "", paths)
    if not paths:
        return "formatting only"
    return ", ".join(paths[:8]) + (f" and {len(paths) - 8} more" if len(paths) > 8 else "")


def _diff_paths(a: Any, b: Any, prefix: str, out: list[str]) -> None:
    """Append to `out` the dotted paths below `prefix` where a and b differ (dicts recursed)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                _diff_paths(a.get(k), b.get(k), f"{prefix}{k}.", out)
    elif a != b:
        out.append(prefix[:-1] or "job_json")




# --------------------------------------------------------------------------- where the bytes live
class _LocalFiles:
    """Plain-file access below a local store folder (keys use '/')."""

    def __init__(self, root: Path):
        self.root = root

    def _p(self, key: str) -> Path:
        return self.root / key if key else self.root

    def read_text(self, key: str) -> str | None:
        try:
            return self._p(key).read_text()
        except (FileNotFoundError, NotADirectoryError):
            return None

    def write_text(self, key: str, text: str) -> None:
        p = self._p(key)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f"{p.name}.tmp{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, p)

    def exists(self, key: str) -> bool:
        return self._p(key).exists()

    def listdir(self, key: str) -> list[str]:
        try:
            return os.listdir(self._p(key))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def remove(self, key: str) -> None:
        target = self._p(key)
        if target.is_dir():
            shutil.rmtree(target, ignore_errors=True)
        elif target.exists():
            target.unlink(missing_ok=True)

    def is_empty_or_missing(self) -> bool:
        """No store content: missing, empty, or only NON_CONTENT entries (adapt/, _lease/)."""
        return not self.root.exists() or (self.root.is_dir() and not any(x.name not in NON_CONTENT for x in self.root.iterdir()))


class _FsspecFiles:
    """The same operations on an fsspec filesystem (s3fs); listings are never served from
    fsspec's cache, since other processes write the store."""

    def __init__(self, url: str):
        self.fs, self.root = fsspec_for(url)

    def _p(self, key: str) -> str:
        return f"{self.root}/{key}" if key else self.root

    def read_text(self, key: str) -> str | None:
        self.fs.invalidate_cache(self._p(key))  # s3fs checks a cached parent listing first
        try:
            return self.fs.cat_file(self._p(key)).decode()
        except FileNotFoundError:
            return None

    def write_text(self, key: str, text: str) -> None:
        self.fs.pipe_file(self._p(key), text.encode())

    def exists(self, key: str) -> bool:
        self.fs.invalidate_cache(self._p(key))
        return bool(self.fs.exists(self._p(key)))

    def listdir(self, key: str) -> list[str]:
        path = self._p(key)
        try:
            entries = self.fs.ls(path, detail=False, refresh=True)
        except FileNotFoundError:
            return []
        return [e.rstrip("/").rsplit("/", 1)[-1] for e in entries if e.rstrip("/") != path]

    def remove(self, key: str) -> None:
        path = self._p(key)
        try:
            self.fs.rm(path, recursive=True)
        except FileNotFoundError:
            pass
        self.fs.invalidate_cache(path)

    def is_empty_or_missing(self) -> bool:
        return not [n for n in self.listdir("") if n not in NON_CONTENT]


class JobStore:
    """Typed access to one job's Zarr store. See the module docstring for the layout."""

    def __init__(self, path: str | os.PathLike, *, read_only: bool = False):
        """Use `JobStore.create` or `JobStore.open`; this constructor does not check the path.

        path: a local folder or an object-store URL ('s3://bucket/prefix'). `self.path` is a
        resolved Path for a folder and the URL string for an object store.
        """
        self.remote = is_url(path)
        self.path: Path | str = str(path).rstrip("/") if self.remote else Path(path).resolve()
        self.read_only = read_only
        self._zstore = None
        self._files_obj = None
        self._index_flag: bool | None = None  # whether the store keeps the done index, read once
        self._scene_cache: tuple | None = None  # (done_at, light scene) of `_scene_light`

    # ------------------------------------------------------------------ pickling / opening
    def __getstate__(self) -> dict:
        return {"path": str(self.path), "read_only": self.read_only}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], read_only=state["read_only"])

    def __repr__(self) -> str:
        return f"JobStore({str(self.path)!r})"

    @property
    def url(self) -> str:
        """The store's location as a string (folder path or URL)."""
        return str(self.path)

    @property
    def _files(self):
        if self._files_obj is None:
            self._files_obj = _FsspecFiles(self.url) if self.remote else _LocalFiles(Path(self.path))
        return self._files_obj

    @property
    def zstore(self):
        """The underlying zarr store (LocalStore, or FsspecStore for a URL), opened on first use."""
        if self._zstore is None:
            if self.remote:
                from zarr.storage import FsspecStore  # noqa: PLC0415 - loads fsspec; URLs only

                fs, root = fsspec_for(self.url, asynchronous=True)
                self._zstore = FsspecStore(fs, path=root, read_only=self.read_only)
            else:
                self._zstore = LocalStore(str(self.path), read_only=self.read_only)
        return self._zstore

    def sibling(self, name: str) -> str:
        """Location of a file `name` beside the store (same folder or prefix), as a string."""
        base = self.url.rsplit("/", 1)[0] if self.remote else str(Path(self.path).parent)
        return f"{base}/{name}"

    @classmethod
    def create(
        cls, path: str | os.PathLike, job_json: str, spec_hash: str | None = None
    ) -> "JobStore":
        """Create a store for a job, or reopen it when it already holds the same job.

        Same job: equal `spec_hash` when both the store and the call have one, otherwise equal
        JSON documents. A matching reopen records the new job_json (driver only). Raises
        StoreMismatchError for a different job and StoreError when the path is a file or a
        non-empty folder that is not a patchflow store (nothing is overwritten).
        """
        if not isinstance(job_json, str):
            raise TypeError("job_json must be a JSON string")
        try:
            json.loads(job_json)
        except ValueError as err:
            raise ValueError(f"job_json is not valid JSON: {err}") from None
        p: Path | str = path if is_url(path) else Path(path).expanduser().resolve()
        if not is_url(p) and p.exists() and not p.is_dir():
            raise StoreError("exists and is not a folder", path=p)
        probe = cls(p)
        # `adapt/` and the writer lease `_lease/` are no store content (NON_CONTENT)
        if not probe._files.is_empty_or_missing():
            store = cls.open(p)
            root = store._root_attrs()
            old_hash = root.get("spec_hash")
            if spec_hash is not None and old_hash is not None:
                same = spec_hash == old_hash
                differs = _json_diff(root.get("job_json", "null"), job_json)
                detail = f"job differs in: {differs}; spec hash {old_hash[:12]} != {spec_hash[:12]}"
            else:
                same = json.loads(root.get("job_json", "null")) == json.loads(job_json)
                detail = f"job differs in: {_json_diff(root.get('job_json', 'null'), job_json)}"
            if not same:
                raise StoreMismatchError(
                    f"holds a different job ({detail}); choose another output store or delete "
                    "this one",
                    path=p,
                )
            update = {}
            if root.get("job_json") != job_json:
                update["job_json"] = job_json
            if spec_hash is not None and old_hash is None:
                update["spec_hash"] = spec_hash
            if update:
                store._group("", mode="r+").update_attributes(update)
            return store
        if not is_url(p):
            p.mkdir(parents=True, exist_ok=True)
        store = cls(p)
        keep = bool(store._files.listdir(""))  # adapt/ or _lease/: mode "w" would delete them
        zarr.open_group(
            store.zstore,
            mode="a" if keep else "w",
            attributes={
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "patchflow_version": _version(),
                "job_json": job_json,
                "spec_hash": spec_hash,
                "state": "created",
                "state_at": time.time(),
                "done_index": True,
            },
        )
        return store

    @classmethod
    def open(cls, path: str | os.PathLike, *, read_only: bool = False) -> "JobStore":
        """Open an existing store; StoreError when `path` is not a patchflow job store."""
        p: Path | str = path if is_url(path) else Path(path).expanduser().resolve()
        store = cls(p, read_only=read_only)
        if not is_url(p) and not p.exists():
            raise StoreError("no such store", path=p)
        if not is_url(p) and not p.is_dir():
            raise StoreError("not a patchflow job store (no zarr.json)", path=p)
        try:
            text = store._files.read_text("zarr.json")
        except OSError as err:
            raise StoreError(f"cannot read the store ({err})", path=p) from None
        if text is None:
            if is_url(p) and store._files.is_empty_or_missing():
                raise StoreError("no such store", path=p)
            raise StoreError("not a patchflow job store (no zarr.json)", path=p)
        try:
            meta = json.loads(text)
        except ValueError:
            raise StoreError("not a patchflow job store (unreadable zarr.json)", path=p) from None
        attrs = meta.get("attributes", {})
        if meta.get("node_type") != "group" or attrs.get("format") != FORMAT:
            raise StoreError("is a Zarr store but not a patchflow job store", path=p)
        if int(attrs.get("format_version", 0)) > FORMAT_VERSION:
            raise StoreError(
                f"store format version {attrs.get('format_version')} is newer than this patchflow "
                f"reads ({FORMAT_VERSION})",
                path=p,
            )
        return store

    # ------------------------------------------------------------------ low-level helpers
    def _meta(self, key: str) -> dict | None:
        """The zarr.json of a node, read fresh from disk, or None when absent."""
        text = self._files.read_text(f"{key}/zarr.json" if key else "zarr.json")
        if text is None:
            return None
        try:
            return json.loads(text)
        except ValueError:
            return None

    def _node_attrs(self, key: str) -> dict:
        meta = self._meta(key)
        return (meta or {}).get("attributes", {}) or {}

    def _root_attrs(self) -> dict:
        return self._node_attrs("")

    def _is_done(self, key: str) -> bool:
        return bool(self._node_attrs(key).get("done", False))

    def _group(self, key: str, mode: str = "r"):
        return zarr.open_group(self.zstore, path=key, mode=mode)

    def _array(self, key: str):
        try:
            return zarr.open_array(self.zstore, path=key, mode="r")
        except (FileNotFoundError, KeyError, ValueError) as err:
            raise KeyError(f"{self.path}: array {key} is not in the store") from err
        except Exception as err:  # zarr raises its own NodeNotFoundError types
            if type(err).__name__.endswith("NotFoundError"):
                raise KeyError(f"{self.path}: array {key} is not in the store") from err
            raise

    def _require_writable(self) -> None:
        if self.read_only:
            raise StoreError("store was opened read-only", path=self.path)

    def _remove(self, key: str) -> None:
        """Delete a node (array or group) and everything below it."""
        self._files.remove(key)

    def _new_array(self, key: str, data: np.ndarray, chunks: tuple[int, ...], attrs: dict | None = None):
        arr = zarr.create_array(
            self.zstore,
            name=key,
            shape=data.shape,
            dtype=data.dtype,
            chunks=tuple(max(1, c) for c in chunks),
            compressors=_compressors(),
            fill_value=0,
            attributes=attrs or {},
            overwrite=False,  # `_begin` removed the node already; no second prefix deletion
        )
        if data.size:
            arr[...] = data
        return arr

    def _mark_done(self, node, attrs: dict) -> None:
        node.update_attributes({"done": True, "done_at": time.time(), "marker": attrs})
        if self._has_index():
            self._files.write_text(f"{DONE_INDEX}/{node.path}", "")

    def _has_index(self) -> bool:
        """Whether this store keeps the done index (stores created by this version do)."""
        if self._index_flag is None:
            self._index_flag = bool(self._root_attrs().get("done_index", False))
        return self._index_flag

    def _begin(self, key: str, overwrite: bool) -> bool:
        """Prepare to (re)write node `key`: False when it is complete and may be kept."""
        self._require_writable()
        if self._is_done(key) and not overwrite:
            if self._has_index() and not self._files.exists(f"{DONE_INDEX}/{key}"):
                self._files.write_text(f"{DONE_INDEX}/{key}", "")  # a writer died in between
            return False
        if self._has_index():
            self._files.remove(f"{DONE_INDEX}/{key}")  # never listed done while rewritten
        self._remove(key)  # an incomplete or to-be-overwritten node is rewritten from scratch
        return True

    def done_indices(self, kind: str, *args: int) -> list[int]:
        """Indices of every complete output of one kind, ascending, from one listing.

        kind/args: 'image'; 'features'|'coplanarity', scale_idx; 'maps', stage; 'fused'; 'confidence'.
        With the done index this is one directory listing (one LIST request on S3) however
        many views the job has; stores without it are scanned node by node.
        """
        if kind == "image":
            folder, prefix = "scene/images", "v"
        elif kind in ("features", "coplanarity"):
            if len(args) != 1:
                raise TypeError(f"done_indices({kind!r}, scale_idx)")
            folder, prefix = f"{kind}/s{int(args[0])}", "v"
        elif kind == "maps":
            if len(args) != 1:
                raise TypeError("done_indices('maps', stage)")
            folder, prefix = f"stage{int(args[0])}", "v"
        elif kind == "fused":
            folder, prefix = "fused", "part"
        elif kind == "confidence":
            folder, prefix = "confidence", "v"
        else:
            raise ValueError(f"unknown kind {kind!r}: image, features, coplanarity, maps, fused, confidence")
        if self._has_index():
            return self._list(f"{DONE_INDEX}/{folder}", prefix)
        width = 5
        return [i for i in self._list(folder, prefix) if self._is_done(f"{folder}/{prefix}{i:0{width}d}")]

    def _scene_light(self) -> dict | None:
        """{'names', 'sizes', 'ref_views'} of the complete scene (cached per done-marker), or
        None; cheap: never reads the sparse points."""
        attrs = self._node_attrs("scene/cameras")
        if not attrs.get("done"):
            return None
        cached = self._scene_cache
        if cached is not None and cached[0] == attrs.get("done_at"):
            return cached[1]
        light = {
            "names": list(attrs["names"]),
            "sizes": self._array("scene/cameras/sizes")[...],
            "ref_views": [int(v) for v in self._array("scene/cameras/ref_views")[...]],
        }
        self._scene_cache = (attrs.get("done_at"), light)
        return light

    def _check_view(self, view: int) -> None:
        if not isinstance(view, (int, np.integer)) or isinstance(view, bool) or view < 0:
            raise ValueError(f"view must be a non-negative integer, got {view!r}")
        light = self._scene_light()
        if light is not None and view >= len(light["names"]):
            raise ValueError(f"view {view} out of range: the scene has {len(light['names'])} views")

    def _spatial_chunks(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        """Chunks for (..., H, W): leading axes whole, H and W split into <= 256 tiles."""
        lead = tuple(max(1, s) for s in shape[:-2])
        return lead + (_chunk_len(shape[-2], MAP_CHUNK_PX), _chunk_len(shape[-1], MAP_CHUNK_PX))

    # ------------------------------------------------------------------ job attributes
    @property
    def job_json(self) -> str:
        """The job spec as stored (JSON string)."""
        return self._root_attrs().get("job_json", "")

    @property
    def spec_hash(self) -> str | None:
        return self._root_attrs().get("spec_hash")

    def get_state(self) -> str:
        """Job state as last set by the driver ('created' after `create`)."""
        return str(self._root_attrs().get("state", "created"))

    def set_state(self, state: str) -> None:
        """Record the job state. Driver only: parallel tasks never write the root attributes."""
        self._require_writable()
        if not isinstance(state, str) or not state:
            raise ValueError("state must be a non-empty string")
        self._group("", mode="r+").update_attributes({"state": state, "state_at": time.time()})

    # ------------------------------------------------------------------ markers
    def _marker_key(self, kind: str, args: tuple) -> str:
        def need(n: int) -> None:
            if len(args) != n:
                raise TypeError(f"marker({kind!r}, ...) takes {n} index argument(s), got {len(args)}")

        if kind == "scene":
            need(0)
            return "scene/cameras"
        if kind == "image":
            need(1)
            return f"scene/images/{_vkey(args[0])}"
        if kind in ("features", "coplanarity"):
            need(2)
            return f"{kind}/s{int(args[0])}/{_vkey(args[1])}"
        if kind == "maps":
            need(2)
            return f"stage{int(args[0])}/{_vkey(args[1])}"
        if kind == "fused":
            need(1)
            return f"fused/{_pkey(args[0])}"
        if kind == "confidence":
            need(1)
            return f"confidence/{_vkey(args[0])}"
        raise ValueError(
            f"unknown marker kind {kind!r}: scene, image, features, coplanarity, maps, fused, confidence"
        )

    def marker(self, kind: str, *args: int) -> dict | None:
        """Attributes stored with a done-marker, or None when that output is not complete.

        kind/args: 'scene'; 'image', view; 'features'|'coplanarity', scale_idx, view;
        'maps', stage, view; 'fused', part; 'confidence', view. Returns the `attrs` given to the write plus
        'done_at' (epoch seconds of completion).
        """
        a = self._node_attrs(self._marker_key(kind, args))
        if not a.get("done"):
            return None
        return {**(a.get("marker") or {}), "done_at": a.get("done_at")}

    # ------------------------------------------------------------------ scene
    def write_scene(self, meta: SceneMeta, *, attrs: dict | None = None, overwrite: bool = False) -> bool:
        """Write cameras and the view graph (not the images). Returns False when kept."""
        attrs = _check_attrs(attrs)
        arrays = self._scene_arrays(meta)
        key = "scene/cameras"
        if not self._begin(key, overwrite):
            return False
        self._scene_cache = None
        group = zarr.open_group(
            self.zstore,
            path=key,
            mode="w",
            attributes={"names": list(meta.names), "has_points3d": meta.points3d is not None},
        )
        for name, arr in arrays.items():
            if arr.ndim == 1:
                chunks = (max(1, arr.shape[0]),)
            else:
                rows = _chunk_len(arr.shape[0], 131072) if name == "points3d" else max(1, arr.shape[0])
                chunks = (rows,) + tuple(max(1, s) for s in arr.shape[1:])
            self._new_array(f"{key}/{name}", arr, chunks)
        self._mark_done(group, attrs)
        return True

    @staticmethod
    def _scene_arrays(meta: SceneMeta) -> dict[str, np.ndarray]:
        if not isinstance(meta, SceneMeta):
            raise ValueError(f"expected a SceneMeta, got {type(meta).__name__}")
        names = list(meta.names)
        n = len(names)
        if not all(isinstance(x, str) and x for x in names):
            raise ValueError("SceneMeta.names must be non-empty strings")
        if len(set(names)) != n:
            raise ValueError("SceneMeta.names must be unique")
        spec = {
            "K": (np.float64, (n, 3, 3)),
            "cam_T_world": (np.float64, (n, 4, 4)),
            "sizes": (np.int64, (n, 2)),
            "original_sizes": (np.int64, (n, 2)),
            "depth_ranges": (np.float64, (n, 2)),
            "pairs": (np.int64, (n, None)),
            "pair_scores": (np.float64, (n, None)),
        }
        out: dict[str, np.ndarray] = {}
        for name, (dtype, shape) in spec.items():
            arr = _as_array(getattr(meta, name))
            if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
                want = "x".join("S" if s is None else str(s) for s in shape)
                raise ValueError(f"SceneMeta.{name}: expected shape {want}, got {arr.shape}")
            out[name] = np.ascontiguousarray(arr.astype(dtype))
        if out["pairs"].shape != out["pair_scores"].shape:
            raise ValueError("SceneMeta.pairs and pair_scores must have the same shape")
        if n and ((out["pairs"] < -1) | (out["pairs"] >= n)).any():
            raise ValueError("SceneMeta.pairs holds view indices out of range")
        if (out["sizes"] <= 0).any() or (out["original_sizes"] <= 0).any():
            raise ValueError("SceneMeta.sizes and original_sizes must be positive")
        ref = np.asarray(list(meta.ref_views), dtype=np.int64).reshape(-1)
        if ((ref < 0) | (ref >= n)).any():
            raise ValueError("SceneMeta.ref_views holds view indices out of range")
        out["ref_views"] = ref
        if meta.points3d is not None:
            pts = _as_array(meta.points3d).astype(np.float64)
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise ValueError(f"SceneMeta.points3d: expected shape Px3, got {pts.shape}")
            out["points3d"] = np.ascontiguousarray(pts)
        return out

    def scene_done(self) -> bool:
        return self._is_done("scene/cameras")

    def read_scene(self, with_points: bool = True) -> SceneMeta:
        """The SceneMeta written by `write_scene` (exact round trip); KeyError if incomplete.

        with_points=False leaves `points3d` None without reading it (it can be large).
        """
        key = "scene/cameras"
        if not self.scene_done():
            raise KeyError(f"{self.path}: the scene (cameras) is not written yet")
        attrs = self._node_attrs(key)
        vals = {name: self._array(f"{key}/{name}")[...] for name in _CAMERA_ARRAYS}
        points = self._array(f"{key}/points3d")[...] if attrs.get("has_points3d") and with_points else None
        return SceneMeta(
            names=list(attrs["names"]),
            K=vals["K"],
            cam_T_world=vals["cam_T_world"],
            sizes=vals["sizes"],
            original_sizes=vals["original_sizes"],
            depth_ranges=vals["depth_ranges"],
            pairs=vals["pairs"],
            pair_scores=vals["pair_scores"],
            ref_views=[int(v) for v in vals["ref_views"]],
            points3d=points,
        )

    # ------------------------------------------------------------------ images
    def write_image(
        self, view: int, rgb: np.ndarray, *, attrs: dict | None = None, overwrite: bool = False
    ) -> bool:
        """Store a working-size image. rgb: (H, W, 3) uint8 RGB (must match the scene's size)."""
        attrs = _check_attrs(attrs)
        self._check_view(view)
        rgb = _to_numpy(rgb, "image")
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"image of view {view}: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        light = self._scene_light()
        if light is not None:
            want = tuple(int(s) for s in light["sizes"][view])
            if rgb.shape[:2] != want:
                raise ValueError(f"image of view {view}: shape {rgb.shape[:2]} != working size {want}")
        key = f"scene/images/{_vkey(view)}"
        if not self._begin(key, overwrite):
            return False
        h, w = rgb.shape[:2]
        chunks = (_chunk_len(h, IMAGE_CHUNK_PX), _chunk_len(w, IMAGE_CHUNK_PX), 3)
        extra = {"name": light["names"][view]} if light is not None else {}
        arr = self._new_array(key, np.ascontiguousarray(rgb), chunks, attrs=extra)
        self._mark_done(arr, attrs)
        return True

    def read_image(self, view: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB working image of `view`; KeyError if not complete."""
        key = f"scene/images/{_vkey(view)}"
        if not self._is_done(key):
            raise KeyError(f"{self.path}: image of view {view} is not written yet")
        return self._array(key)[...]

    def image_done(self, view: int) -> bool:
        return self._is_done(f"scene/images/{_vkey(view)}")

    # ------------------------------------------------------------------ masks
    def write_mask(
        self, view: int, mask: np.ndarray, *, attrs: dict | None = None, overwrite: bool = False
    ) -> bool:
        """Store a working-size pixel mask (True / 1 = reconstruct, 0 = skip), (H, W) bool or uint8."""
        attrs = _check_attrs(attrs)
        self._check_view(view)
        m = _to_numpy(mask, "mask")
        if m.ndim != 2:
            raise ValueError(f"mask of view {view}: expected (H, W), got {m.shape}")
        light = self._scene_light()
        if light is not None:
            want = tuple(int(s) for s in light["sizes"][view])
            if m.shape != want:
                raise ValueError(f"mask of view {view}: shape {m.shape} != working size {want}")
        key = f"scene/masks/{_vkey(view)}"
        if not self._begin(key, overwrite):
            return False
        h, w = m.shape
        chunks = (_chunk_len(h, IMAGE_CHUNK_PX), _chunk_len(w, IMAGE_CHUNK_PX))
        arr = self._new_array(key, np.ascontiguousarray(m != 0, dtype=np.uint8), chunks)
        self._mark_done(arr, attrs)
        return True

    def mask_done(self, view: int) -> bool:
        return self._is_done(f"scene/masks/{_vkey(view)}")

    def read_mask(self, view: int) -> np.ndarray | None:
        """(H, W) bool working-size mask of `view` (True = reconstruct), None when the job has none."""
        key = f"scene/masks/{_vkey(view)}"
        if not self._is_done(key):
            return None
        return self._array(key)[...] != 0

    # ------------------------------------------------------------------ features
    def _write_chw(
        self, kind: str, scale_idx: int, view: int, arr: Any, channels: int | None, attrs: dict | None, overwrite: bool
    ) -> bool:
        attrs = _check_attrs(attrs)
        self._check_view(view)
        if not isinstance(scale_idx, (int, np.integer)) or scale_idx < 0:
            raise ValueError(f"scale_idx must be a non-negative integer, got {scale_idx!r}")
        a = _to_numpy(arr, kind)
        _check_float(a, kind)
        if a.ndim != 3 or (channels is not None and a.shape[0] != channels):
            want = f"({channels}, H, W)" if channels else "(C, H, W)"
            raise ValueError(f"{kind} of view {view} scale {scale_idx}: expected {want}, got {a.shape}")
        with np.errstate(over="ignore", invalid="ignore"):
            a16 = a.astype(np.float16)
        if not np.isfinite(a16).all():
            raise ValueError(f"{kind} of view {view} scale {scale_idx}: non-finite values (float16 range)")
        key = f"{kind}/s{int(scale_idx)}/{_vkey(view)}"
        if not self._begin(key, overwrite):
            return False
        z = self._new_array(key, np.ascontiguousarray(a16), self._spatial_chunks(a16.shape))
        self._mark_done(z, attrs)
        return True

    def _read_chw(self, kind: str, scale_idx: int, view: int) -> torch.Tensor:
        key = f"{kind}/s{int(scale_idx)}/{_vkey(view)}"
        if not self._is_done(key):
            raise KeyError(f"{self.path}: {kind} of view {view} at scale {scale_idx} is not written yet")
        return torch.from_numpy(self._array(key)[...].astype(np.float32))

    def write_features(
        self, scale_idx: int, view: int, arr: Any, *, attrs: dict | None = None, overwrite: bool = False
    ) -> bool:
        """Store learned features, arr: (C, H, W) float (torch or numpy), kept as float16."""
        return self._write_chw("features", scale_idx, view, arr, None, attrs, overwrite)

    def read_features(self, scale_idx: int, view: int) -> torch.Tensor:
        """(C, H, W) float32 torch tensor (stored float16)."""
        return self._read_chw("features", scale_idx, view)

    def write_coplanarity(
        self, scale_idx: int, view: int, arr: Any, *, attrs: dict | None = None, overwrite: bool = False
    ) -> bool:
        """Store coplanarity weights, arr: (9, H, W) float in [0, 1], kept as float16."""
        return self._write_chw("coplanarity", scale_idx, view, arr, 9, attrs, overwrite)

    def read_coplanarity(self, scale_idx: int, view: int) -> torch.Tensor:
        """(9, H, W) float32 torch tensor (stored float16)."""
        return self._read_chw("coplanarity", scale_idx, view)

    def features_done(self, view: int, num_scales: int = NUM_NETWORK_SCALES, coplanarity: bool = True) -> bool:
        """True when features (and coplanarity, unless disabled) exist at scales 0..num_scales-1."""
        kinds = ("features", "coplanarity") if coplanarity else ("features",)
        return all(
            self._is_done(f"{k}/s{s}/{_vkey(view)}") for k in kinds for s in range(num_scales)
        )

    # ------------------------------------------------------------------ stage maps
    def write_maps(
        self, stage: int, view: int, maps: StageMaps, *, attrs: dict | None = None, overwrite: bool = False
    ) -> bool:
        """Store one stage's maps of one view (float32; torch or numpy fields)."""
        attrs = _check_attrs(attrs)
        self._check_view(view)
        if not isinstance(stage, (int, np.integer)) or stage < 0:
            raise ValueError(f"stage must be a non-negative integer, got {stage!r}")
        arrays = {}
        for name in MAP_NAMES:
            a = _to_numpy(getattr(maps, name), f"maps.{name}")
            _check_float(a, f"maps.{name}")
            arrays[name] = np.ascontiguousarray(a.astype(np.float32))
        d = arrays["depth"]
        if d.ndim != 2:
            raise ValueError(f"maps.depth of view {view} stage {stage}: expected (H, W), got {d.shape}")
        h, w = d.shape
        checks = {"normal": (3, h, w), "score": (h, w)}
        for name, shape in checks.items():
            if arrays[name].shape != shape:
                raise ValueError(f"maps.{name} of view {view} stage {stage}: expected {shape}, got {arrays[name].shape}")
        vis = arrays["visibility"]
        if vis.ndim != 3 or vis.shape[1:] != (h, w):
            raise ValueError(f"maps.visibility of view {view} stage {stage}: expected (S, {h}, {w}), got {vis.shape}")
        key = f"stage{int(stage)}/{_vkey(view)}"
        if not self._begin(key, overwrite):
            return False
        group = zarr.open_group(self.zstore, path=key, mode="w", attributes={"shape": [h, w]})
        for name, a in arrays.items():
            self._new_array(f"{key}/{name}", a, self._spatial_chunks(a.shape))
        self._mark_done(group, attrs)
        return True

    def read_maps(self, stage: int, view: int) -> StageMaps:
        """StageMaps of float32 torch tensors; KeyError if not complete."""
        key = f"stage{int(stage)}/{_vkey(view)}"
        if not self._is_done(key):
            raise KeyError(f"{self.path}: stage {stage} maps of view {view} are not written yet")
        return StageMaps(**{n: torch.from_numpy(self._array(f"{key}/{n}")[...]) for n in MAP_NAMES})

    def maps_done(self, stage: int, view: int) -> bool:
        return self._is_done(f"stage{int(stage)}/{_vkey(view)}")

    def map_array(self, stage: int, view: int, name: str):
        """The zarr array of one map (read-only), for chunked slicing; KeyError if incomplete."""
        if name not in MAP_NAMES:
            raise ValueError(f"unknown map {name!r}; one of {MAP_NAMES}")
        if not self.maps_done(stage, view):
            raise KeyError(f"{self.path}: stage {stage} maps of view {view} are not written yet")
        return self._array(f"stage{int(stage)}/{_vkey(view)}/{name}")

    def map_arrays(self, stage: int, view: int) -> dict:
        """All four maps of a view as zarr arrays (what fusion's `get_maps` wants)."""
        return {n: self.map_array(stage, view, n) for n in MAP_NAMES}

    # ------------------------------------------------------------------ fused cloud
    def write_fused_part(
        self,
        part: int,
        points: Any,
        normals: Any,
        colors: Any,
        *,
        attrs: dict | None = None,
        overwrite: bool = False,
    ) -> bool:
        """Store one part of the fused cloud: points/normals (M, 3) float32, colors (M, 3) uint8."""
        attrs = _check_attrs(attrs)
        if not isinstance(part, (int, np.integer)) or part < 0:
            raise ValueError(f"part must be a non-negative integer, got {part!r}")
        pts = _to_numpy(points, "points")
        nrm = _to_numpy(normals, "normals")
        col = _to_numpy(colors, "colors")
        _check_float(pts, "points")
        _check_float(nrm, "normals")
        for name, a in (("points", pts), ("normals", nrm), ("colors", col)):
            if a.ndim != 2 or a.shape[1] != 3:
                raise ValueError(f"fused part {part} {name}: expected (M, 3), got {a.shape}")
        if not (len(pts) == len(nrm) == len(col)):
            raise ValueError(f"fused part {part}: points, normals, colors have different lengths")
        if col.dtype != np.uint8:
            if not np.issubdtype(col.dtype, np.integer) or (col.size and (col.min() < 0 or col.max() > 255)):
                raise ValueError(f"fused part {part} colors: expected uint8, got {col.dtype}")
            col = col.astype(np.uint8)
        key = f"fused/{_pkey(part)}"
        if not self._begin(key, overwrite):
            return False
        group = zarr.open_group(self.zstore, path=key, mode="w", attributes={"count": int(len(pts))})
        rows = _chunk_len(len(pts), POINT_CHUNK_ROWS)
        for name, a in (("points", pts.astype(np.float32)), ("normals", nrm.astype(np.float32)), ("colors", col)):
            self._new_array(f"{key}/{name}", np.ascontiguousarray(a), (rows, 3))
        self._mark_done(group, attrs)
        return True

    # ------------------------------------------------------------------ confidence
    def write_confidence(self, view: int, arrays: dict, *, attrs: dict | None = None,
                         overwrite: bool = False) -> bool:
        """Store one view's fusion confidence and masks (CONFIDENCE_NAMES, each (H, W)); the
        done-marker goes on the group last. Returns False when a complete one was kept."""
        attrs = _check_attrs(attrs)
        self._check_view(view)
        missing = [n for n in CONFIDENCE_NAMES if n not in arrays]
        if missing:
            raise ValueError(f"confidence of view {view}: missing {missing}")
        out = {}
        for name, dtype in CONFIDENCE_NAMES.items():
            a = _to_numpy(arrays[name], f"confidence.{name}")
            if a.ndim != 2:
                raise ValueError(f"confidence.{name} of view {view}: expected (H, W), got {a.shape}")
            if np.issubdtype(dtype, np.floating):
                _check_float(a, f"confidence.{name}")
                if a.size and not (np.all(np.isfinite(a)) and a.min() >= 0 and a.max() <= 1):
                    raise ValueError(f"confidence.{name} of view {view}: values must lie in [0, 1]")
            out[name] = np.ascontiguousarray(a.astype(dtype))
        shapes = {a.shape for a in out.values()}
        if len(shapes) != 1:
            raise ValueError(f"confidence of view {view}: arrays differ in shape {sorted(shapes)}")
        key = f"confidence/{_vkey(view)}"
        if not self._begin(key, overwrite):
            return False
        h, w = out["confidence"].shape
        group = zarr.open_group(self.zstore, path=key, mode="w", attributes={"shape": [h, w]})
        for name, a in out.items():
            self._new_array(f"{key}/{name}", a, self._spatial_chunks(a.shape))
        self._mark_done(group, attrs)
        return True

    def confidence_done(self, view: int) -> bool:
        return self._is_done(f"confidence/{_vkey(view)}")

    def read_confidence(self, view: int) -> dict[str, np.ndarray]:
        """{name: (H, W) array} of CONFIDENCE_NAMES; KeyError if not complete."""
        key = f"confidence/{_vkey(view)}"
        if not self._is_done(key):
            raise KeyError(f"{self.path}: confidence of view {view} is not written yet")
        return {n: self._array(f"{key}/{n}")[...] for n in CONFIDENCE_NAMES}

    def _list(self, key: str, prefix: str) -> list[int]:
        names = self._files.listdir(key)
        out = []
        for n in names:
            if n.startswith(prefix) and n[len(prefix):].isdigit():
                out.append(int(n[len(prefix):]))
        return sorted(out)

    def fused_parts(self) -> list[int]:
        """Indices of the complete fused parts, ascending."""
        return self.done_indices("fused")

    def fused_count(self) -> int:
        """Total number of points over the complete fused parts."""
        return sum(int(self._node_attrs(f"fused/{_pkey(p)}").get("count", 0)) for p in self.fused_parts())

    def read_fused_part(self, part: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = f"fused/{_pkey(part)}"
        if not self._is_done(key):
            raise KeyError(f"{self.path}: fused part {part} is not written yet")
        return tuple(self._array(f"{key}/{n}")[...] for n in FUSED_NAMES)  # type: ignore[return-value]

    def iter_fused(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Yield (points (M,3) float32, normals (M,3) float32, colors (M,3) uint8) per part."""
        for p in self.fused_parts():
            yield self.read_fused_part(p)

    # ------------------------------------------------------------------ summaries
    def completed(self) -> dict:
        """What is complete, for progress reports and resume decisions.

        Returns {"state", "scene": bool, "num_views", "num_ref_views", "images": [views],
        "features": {scale_idx: [views]}, "coplanarity": {scale_idx: [views]},
        "stages": {stage: [views]}, "fused_parts": [parts], "fused_points": int,
        "confidence": [views]}.
        """
        light = self._scene_light()
        out: dict[str, Any] = {
            "state": self.get_state(),
            "scene": light is not None,
            "num_views": len(light["names"]) if light is not None else None,
            "num_ref_views": len(light["ref_views"]) if light is not None else None,
            "images": self.done_indices("image"),
        }
        for kind in ("features", "coplanarity"):
            out[kind] = {s: self.done_indices(kind, s) for s in self._list(kind, "s")}
        stages = sorted(
            int(n[5:]) for n in self._files.listdir("")
            if n.startswith("stage") and n[5:].isdigit()
        )
        out["stages"] = {k: self.done_indices("maps", k) for k in stages}
        out["fused_parts"] = self.fused_parts()
        out["fused_points"] = self.fused_count()
        out["confidence"] = self.done_indices("confidence")
        return out


def _fmt_list(xs: list[int], limit: int = 12) -> str:
    if not xs:
        return "-"
    # compress runs: 0-4,7,9-10
    runs, start, prev = [], xs[0], xs[0]
    for x in xs[1:] + [None]:  # type: ignore[list-item]
        if x is not None and x == prev + 1:
            prev = x
            continue
        runs.append(f"{start}" if start == prev else f"{start}-{prev}")
        if x is not None:
            start = prev = x
    s = ",".join(runs[:limit])
    return s + (f",... ({len(runs) - limit} more runs)" if len(runs) > limit else "")


def inspect_store(path: str | os.PathLike, max_views: int = 50) -> str:
    """A printable report of a job store: job, cameras, pairs, depth ranges, completeness.

    Raises StoreError when `path` is not a patchflow store.
    """
    store = JobStore.open(path, read_only=True)
    root = store._root_attrs()
    done = store.completed()
    lines = [f"store     {store.path}"]
    job_name = "?"
    try:
        job_name = json.loads(root.get("job_json") or "{}").get("name", "?")
    except (ValueError, AttributeError):
        pass
    lines.append(f"job       {job_name}   spec_hash {root.get('spec_hash') or '-'}")
    lines.append(
        f"format    {root.get('format')} v{root.get('format_version')}   "
        f"written by patchflow {root.get('patchflow_version')}"
    )
    state_at = root.get("state_at")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(state_at)) + " UTC" if state_at else "?"
    lines.append(f"state     {done['state']}   (set {when})")

    holder = read_lease(path)
    if holder is not None:
        lines.append(f"writer    {holder.describe(time.time())}")
    if not done["scene"]:
        lines.append("scene     not imported yet")
        return "\n".join(lines) + "\n"
    meta = store.read_scene()
    n = meta.num_views
    pts = "none" if meta.points3d is None else str(len(meta.points3d))
    lines.append(
        f"scene     {n} views, {len(meta.ref_views)} reference views, pairs {meta.pairs.shape[1]} "
        f"sources max, sparse points {pts}"
    )
    lines.append(f"images    {len(done['images'])}/{n} complete")
    scene_marker = store.marker("scene") or {}
    if scene_marker.get("roi"):
        roi = scene_marker["roi"]
        lo = roi.get("bounds_min", [])
        hi = roi.get("bounds_max", [])
        lines.append(f"roi       {roi.get('type', '?')}: {roi.get('describe', '')}")
        if lo and hi:
            lines.append(f"          world bounds ({', '.join(f'{x:.4g}' for x in lo)}) .. ({', '.join(f'{x:.4g}' for x in hi)})")
    if scene_marker.get("masks"):
        mk = scene_marker["masks"]
        lines.append(f"masks     {mk.get('views', 0)} views, {100 * float(mk.get('kept_fraction', 1.0)):.1f} % of "
                     f"pixels kept ({mk.get('source', '')})")
    for kind in ("features", "coplanarity"):
        for s, views in sorted(done[kind].items()):
            lines.append(f"{kind:<11s} s{s}: {len(views)}/{n} views  [{_fmt_list(views)}]")
    for k, views in sorted(done["stages"].items()):
        lines.append(f"stage{k}    {len(views)}/{len(meta.ref_views)} reference views  [{_fmt_list(views)}]")
    lines.append(f"fused     {len(done['fused_parts'])} parts, {done['fused_points']} points  [{_fmt_list(done['fused_parts'])}]")
    lines.append(f"confidence {len(done['confidence'])}/{len(meta.ref_views)} reference views  [{_fmt_list(done['confidence'])}]")
    lines.append("")
    ref = set(meta.ref_views)
    img_done = set(done["images"])
    stage_sets = {k: set(v) for k, v in done["stages"].items()}
    feat_sets = {s: set(v) for s, v in done["features"].items()}
    header = f"{'view':>5} {'name':<28} {'size HxW':>11} {'orig HxW':>11} {'depth range':>21}  ref img feat stages  sources (score)"
    lines.append(header)
    for v in range(min(n, max_views)):
        h, w = (int(x) for x in meta.sizes[v])
        oh, ow = (int(x) for x in meta.original_sizes[v])
        d0, d1 = (float(x) for x in meta.depth_ranges[v])
        feats = "".join(str(s) for s in sorted(feat_sets) if v in feat_sets[s]) or "-"
        stages = "".join(str(k) for k in sorted(stage_sets) if v in stage_sets[k]) or "-"
        srcs = " ".join(
            f"{int(j)}({float(sc):.3g})" for j, sc in zip(meta.pairs[v], meta.pair_scores[v]) if j >= 0
        )
        name = meta.names[v] if len(meta.names[v]) <= 28 else "..." + meta.names[v][-25:]
        lines.append(
            f"{v:>5} {name:<28} {f'{h}x{w}':>11} {f'{oh}x{ow}':>11} {f'{d0:.4g}..{d1:.4g}':>21}  "
            f"{'y' if v in ref else '-':>3} {'y' if v in img_done else '-':>3} {feats:>4} {stages:>6}  {srcs or '-'}"
        )
    if n > max_views:
        lines.append(f"... {n - max_views} more views (use --max-views)")
    return "\n".join(lines) + "\n"
