"""Where a scene's files are, and the rule that keeps a job's reads inside its scene folder.

Owns the image-folder/model-folder look-ups shared by the readers and the check that every
image a job opens resolves (symlinks followed) inside its scene folder or image folder, and
inside the REST server's roots. Light on purpose (no torch, no OpenCV): the REST server calls
`check_image_paths` at submission. It reads names and folder listings only, never pixels.
"""
from __future__ import annotations

from pathlib import Path

from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.spec import ColmapSource, JobSpec

__all__ = [
    "IMAGE_EXTS",
    "check_image_paths",
    "confine_image",
    "find_model_dir",
    "imgs_file_of",
    "mvsnet_images",
    "resolve_dir",
    "scene_error",
    "scene_folders",
]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm", ".exr")


def scene_error(msg: str, path=None, field=None) -> PatchflowInputError:
    """The PatchflowInputError of a scene problem: `msg`, the file or folder it is about
    (`path`, kept as a string) and the field of the spec or of the file (`field`)."""
    return PatchflowInputError(msg, path=str(path) if path is not None else None, field=field)


def resolve_dir(root: Path, sub: str) -> Path:
    """`sub` (a folder or file of the spec) as a path: as given when absolute, else under the
    scene folder `root`."""
    p = Path(sub)
    return p if p.is_absolute() else (root / p)


def scene_folders(root: Path, images_dir: Path) -> list[Path]:
    """Folders an image may resolve into: the scene folder and the image folder (which the
    spec may place elsewhere, e.g. an MVSNet folder reading '../dtu_scan24/images'), both
    with symlinks resolved."""
    return list(dict.fromkeys([root.resolve(), images_dir.resolve()]))


def confine_image(name: str, path: Path, folders: list[Path], naming_file: Path, field: str) -> Path:
    """`path` (the file of image `name`) when it resolves, symlinks followed, inside one of
    `folders`; else PatchflowInputError naming the image. Checked before the file is opened."""
    resolved = path.resolve()
    if not Path(name).is_absolute() and any(resolved.is_relative_to(f) for f in folders):
        return path
    where = " or ".join(str(f) for f in folders)
    how = "an absolute path" if Path(name).is_absolute() else f"resolves to {resolved}"
    raise scene_error(
        f"image '{name}' is outside the scene folder ({how}; images must lie in {where}): "
        "image names must be relative paths that stay inside the image folder",
        naming_file,
        field,
    )


def find_model_dir(src: ColmapSource, root: Path) -> Path:
    """The folder of the COLMAP sparse model: `src.sparse_dir` (under `root` when relative)
    or its `0/` subfolder, whichever holds cameras.bin/.txt; else PatchflowInputError."""
    base = Path(src.sparse_dir)
    base = base if base.is_absolute() else root / base
    if not base.is_dir():
        raise scene_error("sparse model folder does not exist", base, "scene.sparse_dir")
    for cand in (base, base / "0"):
        if any((cand / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            return cand
    raise scene_error(
        "no COLMAP model here (expected cameras/images/points3D .bin or .txt, or a 0/ subfolder)",
        base,
        "scene.sparse_dir",
    )


def imgs_file_of(model: Path) -> Path:
    """The images file of a COLMAP model folder: images.bin when present, else images.txt."""
    return model / ("images.bin" if (model / "images.bin").is_file() else "images.txt")


def _ext_rank(f: Path) -> int:
    ext = f.suffix.lower()
    return IMAGE_EXTS.index(ext) if ext in IMAGE_EXTS else len(IMAGE_EXTS)


def mvsnet_images(images_dir: Path) -> dict[str, Path]:
    """Image stem -> file; when one view has several files the first extension of IMAGE_EXTS
    wins (deterministic)."""
    by_stem: dict[str, Path] = {}
    for f in sorted(images_dir.iterdir(), key=lambda f: (f.stem, _ext_rank(f))):
        if f.suffix.lower() in IMAGE_EXTS:
            by_stem.setdefault(f.stem, f)
    return by_stem


def _colmap_image_names(model: Path) -> list[str]:
    """Image names of a COLMAP model, read leniently (images.bin or images.txt; a malformed
    file yields the names before the damage, `read_scene` reports the damage itself)."""
    names: list[str] = []
    bin_p, txt_p = model / "images.bin", model / "images.txt"
    try:
        if bin_p.is_file():
            data = bin_p.read_bytes()
            n = int.from_bytes(data[:8], "little")
            off = 8
            for _ in range(n):
                off += 4 + 32 + 24 + 4  # image id, qvec, tvec, camera id
                end = data.index(b"\x00", off)
                names.append(data[off:end].decode("utf-8", errors="replace"))
                off = end + 1
                npts = int.from_bytes(data[off : off + 8], "little")
                off += 8 + 24 * npts
                if off > len(data):
                    break
        elif txt_p.is_file():
            data_lines = [ln for ln in txt_p.read_text(encoding="utf-8", errors="replace").splitlines()
                          if not ln.lstrip().startswith("#")]
            # IMAGE lines and POINTS2D lines alternate (POINTS2D lines may be empty).
            for ln in data_lines[0::2]:
                tok = ln.strip().split(None, 9)
                if len(tok) == 10:
                    names.append(tok[9].strip())
    except (OSError, ValueError):
        pass
    return names


def check_image_paths(spec: JobSpec, roots: list[Path] | tuple[Path, ...] = ()) -> int:
    """Check, without reading the scene fully, that every image the job would open resolves
    (symlinks followed) inside its scene folder or image folder and inside each of `roots`
    (e.g. the REST server's --scene-root). Returns the number of images checked.

    Cheap: reads only the image names (COLMAP images.txt/.bin) or the image folder listing
    (MVSNet). Raises PatchflowInputError naming the image ("outside the scene folder"), or
    the field of a scene folder or file that does not exist; other scene problems are left to
    `read_scene`.
    """
    src = spec.scene
    root = Path(src.path).expanduser()
    if not root.is_dir():
        raise scene_error("scene folder does not exist", root, "scene.path")
    images_dir = resolve_dir(root, src.images_dir)
    folders = scene_folders(root, images_dir)
    resolved_roots = [Path(r).resolve() for r in roots]
    for f in folders:
        if not all(f.is_relative_to(r) for r in resolved_roots):
            raise scene_error(f"the scene's folder {f} is outside the allowed root "
                       f"{' / '.join(map(str, resolved_roots))}", root, "scene.path")
    if not images_dir.is_dir():
        raise scene_error("image folder does not exist", images_dir, "scene.images_dir")
    todo: list[tuple[str, Path, Path, str]] = []  # (name, file, naming file, field)
    if isinstance(src, ColmapSource):
        model = find_model_dir(src, root)
        naming = imgs_file_of(model)
        todo = [(n, images_dir / n, naming, "NAME") for n in _colmap_image_names(model)]
    else:
        if not resolve_dir(root, src.cams_dir).is_dir():
            raise scene_error("camera folder does not exist", resolve_dir(root, src.cams_dir), "scene.cams_dir")
        if not resolve_dir(root, src.pair_file).is_file():
            raise scene_error("pair file does not exist", resolve_dir(root, src.pair_file), "scene.pair_file")
        todo = [(f.name, f, f, "image") for f in mvsnet_images(images_dir).values() if f.stem.isdigit()]
    for name, path, naming, fld in todo:
        confine_image(name, path, folders, naming, fld)
        if resolved_roots:
            resolved = path.resolve()
            if not all(resolved.is_relative_to(r) for r in resolved_roots):
                raise scene_error(f"image '{name}' is outside the scene folder: it resolves to {resolved}, "
                           f"outside the allowed root {' / '.join(map(str, resolved_roots))}",
                           naming, fld)
    return len(todo)
