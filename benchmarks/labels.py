"""Labels drawn into picture panels: column titles in a band above, row titles in a band left.

The pictures of docs/images are panels side by side (photo | raw depth | kept by fusion; orbit
views | input camera) and, for comparisons, runs one above the other (ncc above, learned below).
`label_panel` draws which column and which row is which into the image itself; real_scenes.py,
roi_mesh.py and previews.py call it before they write a picture. A labelled PNG carries a text
chunk `patchflow-labels` (the titles and band sizes as JSON), so a picture is never labelled
twice. Functions on arrays only; files are read and written in `main`.

    .venv/bin/python benchmarks/labels.py label IN.png --columns photo "raw depth" [--out OUT.png]
    .venv/bin/python benchmarks/labels.py compare A.png B.png --rows ncc learned --out OUT.png
    .venv/bin/python benchmarks/labels.py docs [--images docs/images]   # label the unlabelled ones
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

MARKER = "patchflow-labels"
FONT = cv2.FONT_HERSHEY_SIMPLEX
DEPTH_COLUMNS = ("photo", "raw depth (final stage)", "depth kept by fusion")
NORMAL_COLUMNS = ("raw normal (final stage)", "normal kept by fusion")
ORBIT_COLUMNS = ("orbit, azimuth 0 deg", "azimuth 60 deg", "azimuth 180 deg", "from input camera 0")
# width / height of the working images of the docs scenes (depth and normal tiles)
SCENE_ASPECT = {"temple": 4 / 3, "dtu24": 4 / 3, "fountain": 3 / 2, "dino": 4 / 3}
ORBIT_ASPECT = 4 / 3  # real_scenes.snapshot renders 480x360 orbit tiles


def band_px(height: int) -> int:
    """Height of the title band for a picture `height` pixels high (about 9 %, 18-30 px)."""
    return int(np.clip(round(0.09 * height), 18, 30))


def _fit_scale(text: str, max_w: int, max_h: int) -> float:
    """Largest Hershey font scale (text about 60 % of max_h high) at which `text` fits max_w px."""
    scale = 0.6 * max_h / 22.0
    while scale > 0.25:
        (w, _), _ = cv2.getTextSize(text, FONT, scale, 1)
        if w <= max_w:
            break
        scale *= 0.9
    return scale


def text_band(width: int, height: int, titles: list[str], spans: list[tuple[int, int]],
              vertical_spans: bool = False, row_px: int = 24) -> np.ndarray:
    """A white (height, width, 3) uint8 band with each title centred in its span.

    spans: [x0, x1) pixel ranges along the band (or [y0, y1) rows when vertical_spans: one title
    per row range of a band `width` wide, for row labels, text sized for a line of row_px).
    """
    band = np.full((height, width, 3), 255, np.uint8)
    for title, (a, b) in zip(titles, spans):
        if not title:
            continue
        room_w, room_h = ((width - 6, min(b - a, row_px)) if vertical_spans else (b - a - 6, height))
        scale = _fit_scale(title, max(room_w, 8), max(room_h, 8))
        (tw, th), base = cv2.getTextSize(title, FONT, scale, 1)
        centre = (a + b) / 2 if vertical_spans else height / 2
        y = int(centre + (th - base) / 2)  # ascenders and descenders both inside
        x = max(2, (width - tw) // 2) if vertical_spans else int(a + max(2, (b - a - tw) / 2))
        org = (x, y)
        cv2.putText(band, title, org, FONT, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return band


def spans_of(total: int, widths: list[float] | None, count: int) -> list[tuple[int, int]]:
    """Pixel ranges of `count` panels of relative `widths` (equal if None) over `total` pixels."""
    w = np.ones(count) if widths is None else np.asarray(widths, np.float64)
    if len(w) != count or (w <= 0).any():
        raise ValueError(f"widths {widths} must be {count} positive numbers")
    edges = np.round(np.concatenate([[0.0], np.cumsum(w)]) / w.sum() * total).astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def label_panel(img: np.ndarray, columns: list[str], widths: list[float] | None = None,
                rows: list[str] | None = None) -> tuple[np.ndarray, dict]:
    """`img` with a title band above (one title per column) and, with `rows`, one left of it.

    img: (H, W, 3) uint8 RGB, panels side by side (relative `widths`, equal if None) and, with
    `rows`, equal-height runs one above the other. Returns ((H + band, W + row band, 3) uint8,
    the label record stored with the PNG).
    """
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"img must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    H, W = img.shape[:2]
    top = band_px(H)
    spans = spans_of(W, widths, len(columns))
    out = np.concatenate([text_band(W, top, list(columns), spans), img])
    left = 0
    if rows:
        scale = _fit_scale(max(rows, key=len), 10_000, top)
        left = cv2.getTextSize(max(rows, key=len), FONT, scale, 1)[0][0] + 12
        side = text_band(left, H + top, list(rows),
                         [(top + a, top + b) for a, b in spans_of(H, None, len(rows))],
                         vertical_spans=True, row_px=top)
        out = np.concatenate([side, out], axis=1)
    record = {"columns": list(columns), "widths": [b - a for a, b in spans], "rows": list(rows or []),
              "band_px": top, "row_band_px": left}
    return out, record


def stack_rows(images: list[np.ndarray], sep_px: int = 4) -> np.ndarray:
    """Pictures (H_i, W_i, 3) uint8 one above the other, each resized to the first's width,
    with white separators of sep_px rows."""
    W = images[0].shape[1]
    rows = []
    for k, im in enumerate(images):
        h = int(round(im.shape[0] * W / im.shape[1]))
        rows.append(im if im.shape[1] == W else cv2.resize(im, (W, h), interpolation=cv2.INTER_AREA))
        if k < len(images) - 1:
            rows.append(np.full((sep_px, W, 3), 255, np.uint8))
    return np.concatenate(rows)


def read_labels(path: Path) -> dict | None:
    """The label record of a PNG written by `write_labelled`, or None."""
    from PIL import Image

    with Image.open(path) as im:
        text = getattr(im, "text", {}) or {}
    return json.loads(text[MARKER]) if MARKER in text else None


def write_labelled(path: Path, rgb: np.ndarray, record: dict) -> None:
    """Write RGB uint8 as PNG with the label record in its `patchflow-labels` text chunk."""
    from PIL import Image, PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text(MARKER, json.dumps(record))
    Image.fromarray(np.ascontiguousarray(rgb)).save(path, pnginfo=info, optimize=True)


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"error: {path}: not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def docs_layout(name: str, hw: tuple[int, int]) -> tuple[list[str], list[float] | None, list[str] | None] | None:
    """(columns, relative widths, rows) of a picture of docs/images by its file name and size
    (H, W), or None for a name of no known layout. Comparisons are ncc above, learned below; the
    temple and DTU comparisons already carry 'ncc' / 'learned' tags in the image (rows None)."""
    stem = Path(name).stem
    scene = stem.split("_")[0]
    compare = "_ncc_vs_learned_" in stem
    n_rows = 2 if compare else 1
    row_h = hw[0] / n_rows
    rows = ["ncc", "learned"] if compare and scene == "fountain" else None
    if "_depth_" in stem:
        w = row_h * SCENE_ASPECT.get(scene, 4 / 3)
        return list(DEPTH_COLUMNS), [w, w, max(hw[1] - 2 * w, 1.0)], rows
    if "_normal_" in stem:
        return list(NORMAL_COLUMNS), None, rows
    if stem.endswith(("_fused", "_mesh")):
        w = row_h * ORBIT_ASPECT
        return list(ORBIT_COLUMNS), [w, w, w, max(hw[1] - 3 * w, 1.0)], rows
    return None


def label_docs(images: Path) -> list[str]:
    """Label every picture of `images` with a known layout that carries no labels yet."""
    done = []
    for path in sorted(images.glob("*.png")):
        if read_labels(path) is not None:
            continue
        rgb = read_rgb(path)
        layout = docs_layout(path.name, rgb.shape[:2])
        if layout is None:
            continue
        out, record = label_panel(rgb, *layout)
        write_labelled(path, out, record)
        done.append(path.name)
    return done


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("label", help="draw column (and row) titles into one picture")
    a.add_argument("image", type=Path)
    a.add_argument("--columns", nargs="+", required=True)
    a.add_argument("--widths", nargs="+", type=float, default=None, help="relative column widths")
    a.add_argument("--rows", nargs="+", default=None, help="titles of equal-height rows")
    a.add_argument("--out", type=Path, default=None, help="default: overwrite the input")
    c = sub.add_parser("compare", help="stack labelled pictures of two runs, one row per run")
    c.add_argument("images", type=Path, nargs="+")
    c.add_argument("--rows", nargs="+", required=True, help="one title per picture (e.g. ncc learned)")
    c.add_argument("--out", type=Path, required=True)
    d = sub.add_parser("docs", help="label the pictures of docs/images that carry no labels")
    d.add_argument("--images", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "images")
    args = ap.parse_args(argv)
    if args.cmd == "docs":
        names = label_docs(args.images)
        print(f"labelled {len(names)} pictures: {', '.join(names) or '-'}")
        return 0
    if args.cmd == "label":
        if read_labels(args.image) is not None:
            print(f"error: {args.image} is labelled already ({MARKER} chunk)", file=sys.stderr)
            return 2
        out, record = label_panel(read_rgb(args.image), args.columns, args.widths, args.rows)
        write_labelled(args.out or args.image, out, record)
        return 0
    return compare(args.images, args.rows, args.out)


def compare(paths: list[Path], rows: list[str], out_path: Path) -> int:
    """Pictures labelled by label_panel (same columns), bands removed, stacked and relabelled."""
    if len(rows) != len(paths):
        print(f"error: {len(paths)} pictures but {len(rows)} --rows titles", file=sys.stderr)
        return 2
    records = [read_labels(p) for p in paths]
    for p, r in zip(paths, records):
        if r is None or r.get("rows"):
            print(f"error: {p}: needs a picture labelled with columns only ({MARKER} chunk)", file=sys.stderr)
            return 2
    bodies = [read_rgb(p)[r["band_px"]:] for p, r in zip(paths, records)]
    out, record = label_panel(stack_rows(bodies), records[0]["columns"], records[0].get("widths"), rows)
    write_labelled(out_path, out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
