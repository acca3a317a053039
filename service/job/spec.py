"""The job spec: one frozen, validated description of a patchflow job.

Owns `JobSpec` (scene source, view and size choices, PatchMatch/fusion options, output store,
compute mode), loading it from YAML/JSON with user-facing errors, the named presets and a
stable hash of the result-determining parts. It reads the spec file only: it never opens the
scene (that is `service/scenes/`) nor the store.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, BeforeValidator, Field, ValidationError, field_validator

from patchflow.pipeline.meshing import MeshOptions
from patchflow.pipeline.options import FrozenModel, FusionOptions, MaskOptions, PatchMatchOptions
from patchflow.pipeline.roi import RoiOptions
from patchflow.service.errors import PatchflowInputError

__all__ = [
    "ColmapSource",
    "MvsnetSource",
    "OutputSpec",
    "LocalCompute",
    "RayCompute",
    "JobSpec",
    "PRESETS",
    "Preset",
    "apply_preset",
    "load_spec",
    "spec_from_dict",
    "json_schema",
    "spec_hash",
    "spec_to_yaml",
    "path_problem",
    "preset_overrides",
    "preset_warning",
    "spec_template",
]


MAX_PATH_CHARS = 4096  # Linux PATH_MAX
MAX_NAME_BYTES = 255  # longest file or folder name (NAME_MAX of Linux and macOS file systems)


def path_problem(value: str) -> str | None:
    """Why the string `value` cannot name a file on this machine, or None when it can.

    Refused: NUL bytes and other control characters, lone surrogates (not encodable), empty or
    blank strings, more than MAX_PATH_CHARS characters, a component longer than MAX_NAME_BYTES
    bytes and `~user` of an unknown user. Checked before any `Path` call, which would raise
    ValueError / OSError / RuntimeError on these instead of a field error.
    """
    if "\x00" in value:
        return "contains a NUL byte (\\x00), which no file name can hold"
    if not value.strip():
        return "must not be empty"
    bad = next((c for c in value if ord(c) < 0x20 or ord(c) == 0x7F), None)
    if bad is not None:
        return f"contains the control character U+{ord(bad):04X}, which is not allowed in a path"
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid Unicode (it holds a lone surrogate)"
    if len(value) > MAX_PATH_CHARS:
        return f"is {len(value)} characters long; a path may have at most {MAX_PATH_CHARS}"
    for part in value.split("/"):
        n = len(part.encode("utf-8"))
        if n > MAX_NAME_BYTES:
            return (f"has a file or folder name of {n} bytes ('{part[:24]}...'); names are limited "
                    f"to {MAX_NAME_BYTES} bytes")
    if value.startswith("~"):
        try:
            Path(value).expanduser()
        except RuntimeError:
            user = value[1:].split("/", 1)[0]
            return f"starts with '~{user}', but there is no user '{user}' on this machine"
    return None


def _nonblank(value: str, what: str) -> str:
    problem = path_problem(value)
    if problem is not None:
        raise ValueError(f"{what} {problem}")
    return value


def _image_name(value: Any) -> Any:
    """ref_views entries are image file names: say so when given a number (or anything else)."""
    if not isinstance(value, str):
        kind = "an integer" if isinstance(value, int) and not isinstance(value, bool) else type(value).__name__
        raise ValueError(
            f"expected an image name such as '00000000.png' (a file in the image folder), got "
            f"{value!r} ({kind}); list views by their image file names"
        )
    problem = path_problem(value)
    if problem is not None:
        raise ValueError(f"image name {problem}")
    return value


ImageName = Annotated[str, BeforeValidator(_image_name)]


class ColmapSource(FrozenModel):
    """A COLMAP workspace: undistorted (or pinhole) images plus a sparse model (bin or txt)."""

    type: Literal["colmap"] = Field("colmap", description="Scene format tag: 'colmap'.")
    path: str = Field(
        ...,
        min_length=1,
        description="Scene folder holding the image folder and the sparse model; relative paths "
        "resolve against the spec file's folder. May be an s3://bucket/prefix URL (read through a "
        "local mirror, service.scenes.remote).",
    )
    images_dir: str = Field(
        "images", min_length=1, description="Image folder, relative to `path` (or absolute)."
    )
    sparse_dir: str = Field(
        "sparse",
        min_length=1,
        description="Sparse model folder relative to `path`: cameras/images/points3D as .bin or "
        ".txt; a model in `<sparse_dir>/0` is found too.",
    )
    view_selection: Literal["auto", "covisibility", "sequence"] = Field(
        "auto",
        description="How source views are chosen: 'covisibility' (the views sharing the most "
        "sparse points), 'sequence' (a video: views with dense, well spread points keep the "
        "covisibility choice, the others take the neighbours in frame order that pass a baseline "
        "and angle check, most shared points first, free slots from covisibility), 'auto' (sequence when every image name ends in a distinct frame "
        "number, else covisibility).",
    )

    @field_validator("path", "images_dir", "sparse_dir")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        return _nonblank(v, "path")


class MvsnetSource(FrozenModel):
    """An MVSNet-layout scene: images, cams/%08d_cam.txt and pair.txt."""

    type: Literal["mvsnet"] = Field("mvsnet", description="Scene format tag: 'mvsnet'.")
    path: str = Field(
        ...,
        min_length=1,
        description="Scene folder holding cams/ and pair.txt; relative paths resolve against the "
        "spec file's folder. May be an s3://bucket/prefix URL (read through a local mirror).",
    )
    images_dir: str = Field(
        "images",
        min_length=1,
        description="Image folder relative to `path` (may leave it, e.g. '../dtu_scan24/images'); "
        "the view of cams/<id>_cam.txt is the file <id as %08d>.<ext> (ids by frame number, not "
        "necessarily 0..N-1).",
    )
    cams_dir: str = Field("cams", min_length=1, description="Camera file folder, relative to `path`.")
    pair_file: str = Field(
        "pair.txt", min_length=1, description="View-pair file, relative to `path`."
    )
    depth_line: Literal["auto", "interval", "max"] = Field(
        "auto",
        description="How to read a cam file's depth line of two or three values (four values, "
        "'depth_min depth_interval num_depth depth_max', are unambiguous). 'interval': "
        "'depth_min depth_interval [num_depth]' (MVSNet's convention; max = min + interval x "
        "(num_depth - 1), num_depth 192 when absent). 'max': 'depth_min depth_max [num_depth]' "
        "(PatchmatchNet's tools). 'auto': the MVSNet reading, refused with an error naming the "
        "cam file when it is implausible (an interval larger than the minimum, or a maximum "
        "beyond any parallax between the cameras).",
    )

    @field_validator("path", "images_dir", "cams_dir", "pair_file")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        return _nonblank(v, "path")


SceneSource = Annotated[Union[ColmapSource, MvsnetSource], Field(discriminator="type")]


class OutputSpec(FrozenModel):
    """Where the job's Zarr store lives."""

    store: str = Field(
        ...,
        min_length=1,
        description="Job store: a directory (Zarr v3, e.g. 'out/job.zarr'; relative paths "
        "resolve against the spec file's folder) or an S3 URL 's3://bucket/prefix/job.zarr' "
        "(credentials from AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY or AWS_PROFILE, endpoint "
        "from AWS_ENDPOINT_URL for S3-compatible servers). One store holds one job.",
    )

    @field_validator("store")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        return _nonblank(v, "store")


class PartitionSpec(FrozenModel):
    """Scene partitioning for large scenes (the unit of fusion and scheduling)."""

    max_views: int = Field(
        0, ge=0, le=1_000_000,
        description="Most views a partition owns; 0 = one partition holding every view. "
        "Partitions are bounded-size clusters of cameras (positions and viewing directions) "
        "that also read their core views' sources (overlap); each view is owned by exactly one.",
    )
    overlap_rings: int = Field(
        1, ge=0, le=4,
        description="Rings of source views (pair graph: sparse covisibility) a partition adds "
        "to its core as overlap.",
    )
    only: list[int] | None = Field(
        None,
        description="Partition indices to reconstruct (e.g. [0]); unset = all. A later run on "
        "the same store with other or all partitions keeps what is done.",
    )

    @field_validator("only")
    @classmethod
    def _only_valid(cls, v: list[int] | None) -> list[int] | None:
        if v is None:
            return v
        if not v:
            raise ValueError("only must name at least one partition (or be left unset)")
        if any(i < 0 for i in v):
            raise ValueError("only holds partition indices >= 0")
        return v


class LocalCompute(FrozenModel):
    """Single-machine run on an embedded Ray instance."""

    mode: Literal["local"] = Field("local", description="Compute tag: 'local'.")
    num_cpus: int | None = Field(
        None, ge=1, le=1024, description="CPU cores the local run may use; unset uses all."
    )


class RayCompute(FrozenModel):
    """Run on an existing Ray cluster."""

    mode: Literal["ray"] = Field("ray", description="Compute tag: 'ray'.")
    address: str = Field(
        ...,
        min_length=1,
        description="Ray cluster address, e.g. 'ray://head:10001' or 'auto'.",
    )
    num_gpus_per_task: float = Field(
        0.0, ge=0, le=16, description="GPUs reserved by each feature/stage task (fractions allowed)."
    )
    num_cpus_per_task: float = Field(
        1.0, ge=0.1, le=256, description="CPU cores reserved by each task (fractions allowed)."
    )
    max_retries: int = Field(
        3, ge=0, le=100, description="Times Ray retries a task after a worker crash or I/O error."
    )


Compute = Annotated[Union[LocalCompute, RayCompute], Field(discriminator="mode")]


class JobSpec(FrozenModel):
    """One reconstruction job (see docs/architecture.md)."""

    name: str = Field(
        ...,
        min_length=1,
        max_length=128,
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$",
        description="Job name: letters, digits, '_', '.', '-' (starts with a letter or digit).",
    )
    scene: SceneSource = Field(
        ..., description="Scene source, discriminated on `type` ('colmap' or 'mvsnet')."
    )
    ref_views: list[ImageName] | None = Field(
        None,
        min_length=1,
        description="Image names (relative to the image folder, e.g. '00000012.jpg' or "
        "'im00.png', not view numbers) of the views to reconstruct; unset reconstructs every "
        "view that has a source view.",
    )
    num_source_views: int = Field(
        6,
        ge=1,
        le=32,
        description="Source views kept per reference view by view selection (best first).",
    )
    max_image_size_px: int = Field(
        1600,
        ge=16,
        le=16384,
        description="Longest side of the working images, pixels; larger images are downsized "
        "(INTER_AREA), never upsized.",
    )
    depth_range: tuple[float, float] | None = Field(
        None,
        description="(min, max) reference-camera depth for every view, scene units; unset derives "
        "a range per view from the sparse points (or the MVSNet cam files).",
    )
    patchmatch: PatchMatchOptions = Field(
        default_factory=PatchMatchOptions, description="PatchMatch inference options."
    )
    learned_weights: str | None = Field(
        None,
        min_length=1,
        description="Weights of scorer 'learned': unset = the shipped weights; 'adapted' = the "
        "weights `patchflow adapt` wrote into this job's store (<output.store>/adapt/weights.pt); "
        "or a path to a weights file (relative paths resolve against the spec file's folder).",
    )
    fusion: FusionOptions = Field(
        default_factory=FusionOptions, description="Point cloud fusion options."
    )
    partition: PartitionSpec = Field(
        default_factory=PartitionSpec,
        description="Scene partitioning (unset: one partition).",
    )
    masks: MaskOptions | None = Field(
        None, description="Per-image masks (COLMAP convention `<image name>.png`, 0 = ignore): "
        "masked pixels get no depth, never support a match and give no points; unset uses every pixel.",
    )
    roi: RoiOptions | None = Field(
        None, description="Region of interest in world units: `auto` (percentile box of the sparse "
        "points), {min_xyz, max_xyz} or {center_xyz, half_extent_xyz, box_R_world}. Depth ranges are "
        "clipped to it, pixels whose ray misses it are skipped, fusion drops points outside.",
    )
    mesh: MeshOptions = Field(
        default_factory=MeshOptions, description="Screened Poisson mesh of the fused cloud (enabled: false = none)."
    )
    output: OutputSpec = Field(..., description="Output store.")
    compute: Compute = Field(
        default_factory=LocalCompute,
        description="Where tasks run, discriminated on `mode` ('local' or 'ray').",
    )

    @field_validator("ref_views")
    @classmethod
    def _unique_names(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return v
        seen: set[str] = set()
        for name in v:
            if not name.strip():
                raise ValueError("image names must not be empty")
            if name in seen:
                raise ValueError(f"image name '{name}' is listed twice")
            seen.add(name)
        return v

    @field_validator("depth_range")
    @classmethod
    def _check_range(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is None:
            return v
        lo, hi = v
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"depth range must be finite, got ({lo}, {hi})")
        if lo <= 0:
            raise ValueError(f"depth range min must be > 0 (camera z), got {lo}")
        if lo >= hi:
            raise ValueError(f"depth range min must be < max, got ({lo}, {hi})")
        return v


# ------------------------------------------------------------------------------ presets
class Preset(FrozenModel):
    """A named set of defaults for the fields a spec leaves unset (`--preset NAME`).

    Only the fields given when the preset is built count (pydantic's `model_fields_set`, field
    by field inside `patchmatch` and `fusion`): a field the user wrote in the spec wins over
    the preset, every other field keeps JobSpec's default. The measured effect of each preset
    is in docs/results.md.
    """

    num_source_views: int | None = None
    max_image_size_px: int | None = None
    patchmatch: PatchMatchOptions | None = None
    fusion: FusionOptions | None = None

    def fields(self) -> dict[str, Any]:
        """The preset's own fields as a nested dict (`patchmatch` / `fusion` as dicts of the
        fields set on them), in declaration order: what `apply_preset` merges under a spec."""
        return _explicit_fields(self)


#: The paper's PatchMatch-RL iteration (fixed +-1/3/5 propagation, paired refinement, nearest
#: upsampling, the same search at every stage). Presets built on the paper's three stages pin
#: it, so that they do not change with the default engine of PatchMatchOptions.
_PAPER_ENGINE: dict[str, Any] = dict(
    propagation="fixed",
    refinement="paired",
    upsampling="nearest",
    view_selection="current",
    planar_prior=False,
    last_stage_search="full",
    last_stage_window="full",
)
#: The default engine's iteration as of issue 26 (adaptive checkerboard propagation, separate
#: refinement, bilateral upsampling, joint view selection, a local last stage with the
#: checkerboard window), pinned by presets that run it on other stages.
_DEFAULT_ENGINE: dict[str, Any] = dict(
    propagation="checkerboard",
    refinement="separate",
    upsampling="bilateral",
    view_selection="joint",
    planar_prior=False,
    last_stage_search="local",
    last_stage_window="checker",
)
#: The paper's three stages (1/8, 1/4, 1/2 of the working size) with its 8/3/3 iterations, 3
#: selected views, all 8 supporting pixels and geometric consistency.
_PAPER_STAGES: dict[str, Any] = dict(
    scales=(0.125, 0.25, 0.5),
    iterations_per_scale=(8, 3, 3),
    num_selected_views=3,
    geometric_consistency=True,
    adaptive_sampling_k=8,
    **_PAPER_ENGINE,
)

#: Paper inference (Sec. 4): the learned scorer on the paper's stages, up to 10 sources, its
#: 1920 px low-resolution setting and its fusion thresholds.
_PAPER = Preset(
    num_source_views=10,
    max_image_size_px=1920,
    patchmatch=PatchMatchOptions(scorer="learned", **_PAPER_STAGES),
    fusion=FusionOptions(max_reprojection_px=2.0, max_relative_depth=0.01, max_normal_deg=10.0,
                         upsample_median=True),
)

PRESETS: dict[str, Preset] = {
    # About a third of the default's time: the default engine (adaptive checkerboard
    # propagation, joint view selection, bilateral upsampling, a local last stage with the
    # checkerboard window) on the paper's three stages (maps at 1/2 of the working size) with
    # 4/2/1 iterations, 4 sources and 2 selected views. All 8 supporting pixels are kept. Its
    # engine is pinned here, so that it does not change with PatchMatchOptions' defaults.
    "fast": Preset(
        num_source_views=4,
        patchmatch=PatchMatchOptions(
            scales=(0.125, 0.25, 0.5),
            iterations_per_scale=(4, 2, 1),
            num_selected_views=2,
            geometric_consistency=True,
            adaptive_sampling_k=8,
            **_DEFAULT_ENGINE,
        ),
        fusion=FusionOptions(min_consistent_views=2),
    ),
    "paper": _PAPER,
    # ncc with a refinement stage: after the paper's stages two more iterations at 1/2 whose
    # geometric consistency uses the sources' 1/2-scale maps (ACMM's final geometric-consistency
    # pass) instead of their 1/4-scale ones.
    "quality": Preset(
        patchmatch=PatchMatchOptions(**{**_PAPER_STAGES, "scorer": "ncc", "scales": (0.125, 0.25, 0.5, 0.5),
                                        "iterations_per_scale": (8, 3, 3, 2)}),
        fusion=FusionOptions(upsample_median=True),
    ),
    # ncc doing more at the working resolution than the default: after the default's four
    # stages (1/8, 1/4, 1/2, 1) a second local stage at the working resolution whose geometric
    # consistency sees the sources' working-resolution maps (ACMM's final pass at the finest
    # scale). The image cap stays the default's 1600 px (a 3200 px working-resolution stage's
    # memory was not measured).
    "full": Preset(
        patchmatch=PatchMatchOptions(
            scales=(0.125, 0.25, 0.5, 1.0, 1.0),
            iterations_per_scale=(8, 3, 1, 1, 1),
            scorer="ncc",
            num_selected_views=3,
            geometric_consistency=True,
            propagation="checkerboard",
            refinement="separate",
            upsampling="bilateral",
            view_selection="joint",
            last_stage_search="local",
        ),
    ),
    # The paper's high-resolution setting (3200 px longest side, as ETH3D's 3200x2112): `paper`
    # at 3200 px, fusing in row chunks to bound memory.
    "hr": _PAPER.model_copy(update={
        "max_image_size_px": 3200,
        "fusion": FusionOptions(max_reprojection_px=2.0, rows_per_chunk=64),
    }),
}


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _explicit_fields(model: BaseModel) -> dict[str, Any]:
    """The fields set explicitly on `model` (pydantic's `model_fields_set`), recursively.

    A nested model the user gave (e.g. `patchmatch: {seed: 1}`) contributes only its own
    explicitly set fields; defaults filled in by validation are left out.
    """
    out: dict[str, Any] = {}
    # Union tags (scene.type, compute.mode) are kept even when left at their default, so the
    # merged dict still validates into the same member.
    tags = {"type", "mode"} & set(type(model).model_fields)
    for name in type(model).model_fields:  # declaration order: stable output
        if name not in model.model_fields_set and name not in tags:
            continue
        value = getattr(model, name)
        out[name] = _explicit_fields(value) if isinstance(value, BaseModel) else value
    return out


def apply_preset(spec: JobSpec, name: str) -> JobSpec:
    """A new spec with preset `name` as the defaults under the fields `spec` sets explicitly.

    The preset fills only the fields the spec did not set (pydantic's `model_fields_set`,
    field by field inside `patchmatch`/`fusion`): with `max_image_size_px: 800` in the file,
    `--preset paper` keeps 800 and sets the other paper values. The input spec is not changed.
    """
    if name not in PRESETS:
        raise PatchflowInputError(
            f"unknown preset '{name}' (choose from {', '.join(sorted(PRESETS))})", field="preset"
        )
    merged = _deep_merge(PRESETS[name].fields(), _explicit_fields(spec))
    return spec_from_dict(merged, source=f"<preset {name}>")


def _leaves(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_leaves(v, key + "."))
        else:
            out[key] = v
    return out


def _get(model: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        model = getattr(model, part)
    return model


def preset_overrides(spec: JobSpec, name: str) -> tuple[list[str], int]:
    """(fields of preset `name` that `spec` sets itself to another value, number of fields the
    preset sets): with `apply_preset` the spec's values win, so these preset values are lost.

    Dotted names (e.g. 'patchmatch.iterations_per_scale'), in the preset's order.
    """
    if name not in PRESETS:
        raise PatchflowInputError(
            f"unknown preset '{name}' (choose from {', '.join(sorted(PRESETS))})", field="preset"
        )
    preset_leaves = _leaves(PRESETS[name].fields())
    explicit = _leaves(_explicit_fields(spec))
    applied = apply_preset(spec, name)
    pure = spec_from_dict(
        _deep_merge(PRESETS[name].fields(), {"name": spec.name, "scene": _explicit_fields(spec.scene),
                                    "output": _explicit_fields(spec.output)}),
        source=f"<preset {name}>",
    )
    lost = [k for k in preset_leaves if k in explicit and _get(applied, k) != _get(pure, k)]
    return lost, len(preset_leaves)


def preset_warning(spec: JobSpec, name: str, source: str) -> str | None:
    """A one-paragraph warning when the spec file overrides fields that preset `name` sets
    (`--preset` then silently does less than asked), else None."""
    lost, total = preset_overrides(spec, name)
    if not lost:
        return None
    if apply_preset(spec, name) == spec:
        return (
            f"warning: {source} sets every field that preset '{name}' sets, so --preset {name} "
            f"changes nothing (the file's values win for: {', '.join(lost)}). Remove those fields "
            "from the file to use the preset (`patchflow spec --scene ... --store ...` writes a "
            "template that leaves them out)."
        )
    return (
        f"warning: {source} sets {len(lost)} of the {total} fields that preset '{name}' sets; "
        f"the file's values win for: {', '.join(lost)}"
    )


# ------------------------------------------------------------------------------ loading
_TAGS = {"colmap", "mvsnet", "local", "ray"}


def field_path(loc: tuple) -> str:
    """The dotted field path of a pydantic error location, e.g. ('scene', 'colmap', 'path')
    -> 'scene.path', ('ref_views', 2) -> 'ref_views[2]' (the tag of a discriminated union
    left out); '<root>' for an empty location. One rule for the CLI's and the REST errors."""
    parts = [str(p) for p in loc]
    # Discriminated unions put the tag into the location: scene.colmap.path -> scene.path.
    if len(parts) > 1 and parts[0] in ("scene", "compute") and parts[1] in _TAGS:
        parts = [parts[0]] + parts[2:]
    out = ""
    for p in parts:
        if p.isdigit():
            out += f"[{p}]"
        else:
            out += ("." if out else "") + p
    return out or "<root>"


def _validation_to_input_error(err: ValidationError, source: str) -> PatchflowInputError:
    items = []
    for e in err.errors():
        field = field_path(tuple(e.get("loc", ())))
        msg = e.get("msg", "invalid value")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if e.get("type") == "extra_forbidden":
            msg = "unknown field (not part of the job spec; check the spelling)"
        items.append((field, msg))
    if len(items) == 1:
        return PatchflowInputError(items[0][1], path=source, field=items[0][0])
    listing = "\n".join(f"  - field '{f}': {m}" for f, m in items)
    out = PatchflowInputError(f"{len(items)} errors in the job spec:\n{listing}", path=source)
    out.field = items[0][0]
    return out


def _is_url(p: str) -> bool:
    return "://" in p


def _resolve_paths(d: dict, base_dir: Path) -> dict:
    """Relative scene.path and output.store made absolute against base_dir. Strings that
    cannot be paths are left as they are for validation to name."""
    d = dict(d)
    scene = d.get("scene")
    if (isinstance(scene, dict) and isinstance(scene.get("path"), str) and path_problem(scene["path"]) is None
            and not _is_url(scene["path"])):  # s3://bucket/prefix scenes: service.scenes.remote
        p = Path(scene["path"]).expanduser()
        if not p.is_absolute():
            p = base_dir / p
        d["scene"] = {**scene, "path": str(p.resolve())}
    masks = d.get("masks")
    if isinstance(masks, dict) and isinstance(masks.get("path"), str) and masks["path"].strip():
        p = Path(masks["path"]).expanduser()
        if not p.is_absolute():
            p = base_dir / p
        d["masks"] = {**masks, "path": str(p.resolve())}
    out = d.get("output")
    if isinstance(out, dict) and isinstance(out.get("store"), str) and path_problem(out["store"]) is None:
        s = out["store"]
        if not _is_url(s):
            p = Path(s).expanduser()
            if not p.is_absolute():
                p = base_dir / p
            d["output"] = {**out, "store": str(p.resolve())}
    lw = d.get("learned_weights")
    if isinstance(lw, str) and lw.strip() and lw != "adapted":
        p = Path(lw).expanduser()
        if not p.is_absolute():
            d["learned_weights"] = str((base_dir / p).resolve())
    return d


def spec_from_dict(d: Any, source: str = "<dict>", base_dir: str | Path | None = None) -> JobSpec:
    """Validate a plain dict into a `JobSpec`.

    source: shown in error messages (a file name, '<request>'...).
    base_dir: when given, relative `scene.path` and `output.store` resolve against it.
    Raises PatchflowInputError listing every problem with its dotted field path.
    """
    if not isinstance(d, dict):
        raise PatchflowInputError(
            f"a job spec must be a mapping of fields, got {type(d).__name__}", path=source
        )
    if base_dir is not None:
        d = _resolve_paths(d, Path(base_dir))
    try:
        return JobSpec.model_validate(d)
    except ValidationError as err:
        raise _validation_to_input_error(err, source) from None


def load_spec(path: str | Path) -> JobSpec:
    """Read a job spec from a YAML (.yaml/.yml) or JSON file.

    Relative `scene.path` and `output.store` resolve against the file's folder.
    Raises PatchflowInputError naming the file and the field.
    """
    p = Path(path)
    if not p.is_file():
        raise PatchflowInputError("job spec file does not exist", path=str(p))
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise PatchflowInputError(f"cannot read job spec: {e}", path=str(p)) from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise PatchflowInputError(f"not valid {'JSON' if p.suffix.lower() == '.json' else 'YAML'}: {e}",
                                  path=str(p)) from None
    if data is None:
        raise PatchflowInputError("job spec file is empty", path=str(p))
    return spec_from_dict(data, source=str(p), base_dir=p.resolve().parent)


def json_schema() -> dict:
    """JSON schema of `JobSpec` (for editors, the REST API and `patchflow spec --schema`)."""
    return JobSpec.model_json_schema()


def spec_to_yaml(spec: JobSpec) -> str:
    """The spec as YAML text that `load_spec` reads back to an equal spec."""
    return yaml.safe_dump(spec.model_dump(mode="json"), sort_keys=False)


def _yaml_scalar(value: Any) -> str:
    """One-line YAML of a scalar or a list of scalars (flow style)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10**6).strip()
    if text.endswith("\n..."):
        text = text[: -len("\n...")]
    return text.strip()


def _yaml_lines(key: str, value: Any, indent: str, commented: bool) -> list[str]:
    lead = f"{indent}# " if commented else indent
    if isinstance(value, dict):
        out = [f"{lead}{key}:"]
        for sub, sv in value.items():
            out += _yaml_lines(sub, sv, "", False)
        return [out[0]] + [f"{lead}  {ln}" for ln in out[1:]]
    return [f"{lead}{_yaml_scalar(key)}: {_yaml_scalar(value)}"]


def spec_template(spec: JobSpec, preset: str | None = None) -> str:
    """YAML of `spec` that writes only the fields set explicitly (what a user must set, plus
    the preset's fields when `preset` is given) and every other field commented out at its
    default, so that `patchflow run FILE --preset NAME` can still fill them.

    `load_spec` of the text gives `spec` (with the preset applied); uncommenting a line sets
    that field to the value shown.
    """
    explicit = _explicit_fields(spec)
    if preset is not None:
        explicit = _deep_merge(PRESETS[preset].fields(), explicit)
        spec = apply_preset(spec, preset)
    full = spec.model_dump(mode="json")
    lines: list[str] = []
    for key, value in full.items():
        if key not in explicit:
            lines += _yaml_lines(key, value, "", commented=True)
        elif isinstance(value, dict) and isinstance(explicit[key], dict):
            lines.append(f"{key}:")
            for sub, sv in value.items():
                lines += _yaml_lines(sub, sv, "  ", commented=sub not in explicit[key])
        else:
            lines += _yaml_lines(key, value, "", commented=False)
    return "\n".join(lines) + "\n"


_RESULT_FIELDS = (
    "scene",
    "ref_views",
    "num_source_views",
    "max_image_size_px",
    "depth_range",
    "patchmatch",
    "fusion",
    "masks",
    "roi",
    "learned_weights",
)


#: (section or None, field, values meaning what specs from before the field meant).
_FIELDS_ADDED_LATER: tuple[tuple[str | None, str, tuple], ...] = (
    (None, "masks", (None,)),
    (None, "roi", (None,)),
    ("scene", "depth_line", ("auto", "interval")),  # MVSNet's 'depth_min depth_interval'
    ("scene", "view_selection", ("covisibility",)),  # every COLMAP scene's selection before
    ("patchmatch", "last_stage_window", ("full",)),  # the whole ncc window at every stage
)


def spec_hash(spec: JobSpec) -> str:
    """Stable hex SHA-256 of the canonical JSON of the parts that determine results.

    Name, output, compute and mesh are left out: a job renamed or moved to another cluster,
    or meshed differently, is the same job; a different scene, view choice, size, option,
    mask or region of interest is not.
    """
    data = spec.model_dump(mode="json", include=set(_RESULT_FIELDS))
    if spec.partition.max_views > 0:  # the fused parts follow the partitions (not `only`)
        data["partition"] = {"max_views": spec.partition.max_views,
                             "overlap_rings": spec.partition.overlap_rings}
    # A field added after stores existed is left out while it holds what every spec before it
    # meant, so that those stores keep their hash (and resume).
    for section, name, before in _FIELDS_ADDED_LATER:
        part = data if section is None else data[section]
        if name in part and part[name] in before:
            part.pop(name)
    canon = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canon.encode("utf-8")).hexdigest()
