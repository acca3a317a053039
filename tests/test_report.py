"""The benchmark report machinery on tiny synthetic scenes: all sections, tables, plots.

Runs benchmarks/report.py's `build_report` in its tiny mode (single runs, 48-64 px images) on
synthetic stand-ins for the three real scenes, written as COLMAP workspaces in tmp_path (the
quality scene with a depth_gt/ folder of uint16 millimetres, like hololens_000_dev), with a real
two-node Ray cluster for the scaling section.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from patchflow.pipeline.synthetic import make_scene
from patchflow.service.scenes.demo import write_colmap_scene, write_depth_png_mm
from tests.benchmark_modules import load_benchmark


def _load(name: str):
    return load_benchmark(name)


def _tiny_root(root: Path) -> Path:
    for name, kind, seed in [("hololens_000_dev", "demo", 0), ("dtu_scan24", "training", 1),
                             ("strecha_fountain_p11", "steps", 2)]:
        s = make_scene(kind, num_views=5, height=48, width=64, seed=seed)
        names = [f"{i:05d}.png" for i in range(s.num_views)]
        write_colmap_scene(s, root / name, image_names=names)
        if name == "hololens_000_dev":  # sensor-like ground truth, uint16 millimetres
            write_depth_png_mm(s, root / name / "depth_gt", image_names=names)
    return root


def test_common_helpers():
    common = _load("common")
    t, out = common.time_call(lambda: 7, repeats=3, warmup=1)
    assert out == 7 and len(t.values) == 3 and len(t.warmup) == 1
    assert t.min <= t.median <= t.max
    assert re.fullmatch(r"\d+\.\d\d \[\d+\.\d\d-\d+\.\d\d\]", t.fmt())
    assert common.peak_rss_mb() > 10
    info = common.machine_info()
    assert info["logical_cores"] >= 1 and info["cpu"]
    assert "CPU:" in common.machine_header(info)


def test_measured_child_reports_peak_memory(tmp_path):
    """A child that allocates 200 MiB reports a peak at least that far above its baseline."""
    common = _load("common")
    f = tmp_path / "work.py"
    f.write_text(
        "import numpy as np\n"
        "def prepare(mib):\n"
        "    def run():\n"
        "        a = np.ones(mib * 2**20 // 8)\n"
        "        return {'sum': float(a[:10].sum())}\n"
        "    return run\n"
        "def broken():\n"
        "    raise ValueError('nope')\n")
    m = common.run_measured(f, "prepare", {"mib": 200}, repeats=3, warmup=1, timeout_s=120)
    assert m.ok, m.error
    assert len(m.timing.values) == 3 and len(m.timing.warmup) == 1
    assert m.result == {"sum": 10.0}
    assert m.peak_rss_mb - m.baseline_rss_mb > 190
    bad = common.run_measured(f, "broken", {}, timeout_s=120)
    assert not bad.ok and "ValueError: nope" in bad.error


def test_tiny_report_is_well_formed(tmp_path):
    report = _load("report")
    root = _tiny_root(tmp_path / "scenes")
    out = tmp_path / "out"
    path = report.build_report(report.PROFILES["tiny"], root, out, log=lambda s: None)
    text = path.read_text()
    # all six sections, none failed
    for k, title in report.SECTION_TITLES.items():
        assert f"## {title}" in text, title
    assert "This section failed" not in text, text
    assert "**failed**" not in text, text
    # machine header
    assert "- CPU:" in text and "- GPU:" in text
    # tables with numbers in every section 1-4
    sections = re.split(r"^## ", text, flags=re.M)[2:]
    assert len(sections) == 6
    for body in sections[:5]:
        rows = [ln for ln in body.splitlines() if ln.startswith("| ") and not ln.startswith("| ---")]
        numeric = [ln for ln in rows if re.search(r"\|\s*\d+(\.\d+)?( \[\d+\.\d+-\d+\.\d+\])?\s*\|", ln)]
        assert len(numeric) >= 2, body[:400]
    # plots exist, are referenced, and are valid PNGs
    figs = re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", text)
    assert len(figs) >= 5
    for rel in figs:
        p = out / rel
        assert p.is_file(), rel
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    # the large-scene section ran large_scene.py's store, plan and select commands at tiny sizes
    large = sections[4]
    assert large.startswith(report.SECTION_TITLES[5])
    p = report.PROFILES["tiny"]
    assert f"Store of {p.large_store_views} views" in large
    assert f"Driver of a {p.large_plan_views}-view job" in large
    assert f"`read_scene` ({p.large_store_views} cameras)" in large
    # no absolute path of this machine: scene root, output folder, checkout, temporary folder
    raw = (out / "report.json").read_text()
    for absolute in (str(root), str(out), str(report.REPO), str(tmp_path)):
        assert absolute not in text and absolute not in raw, absolute
    assert f"scenes from `{report.portable_path(root)}`" in text
    # raw runs recorded, with timings and (for measured sections) peak memory
    data = json.loads(raw)
    runs = data["runs"]
    assert {r["section"] for r in runs} >= {1, 2, 3, 4, 5}
    assert all(r["ok"] for r in runs if r["section"] == 5), [r["error"] for r in runs]
    assert all(r["ok"] for r in runs if r["section"] in (1, 3, 4)), [r["error"] for r in runs]
    assert all(r["timing"]["values"] for r in runs if r["ok"])
    assert all(r["peak_rss_mb"] > 50 for r in runs if r["ok"] and r["section"] in (1, 2, 3))
    # quality figures are fractions in [0, 100] percent
    q = next(r for r in runs if r["section"] == 1)["result"]
    assert 0.0 <= q["depth"]["within"]["0.05"] <= 1.0
    assert q["num_gt_points"] > 100
    # the 2-node run used two Ray nodes: two distinct scaling rows with positive times
    s4 = {r["label"]: r for r in runs if r["section"] == 4}
    assert {"1 node", "2 nodes"} <= set(s4)
    assert s4["2 nodes"]["timing"]["median"] > 0


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    report = _load("report")
    assert report.main(["--scene-root", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert report.main(["--scene-root", str(tmp_path), "--sections", "9"]) == 2


def test_quality_windows_are_held_out_frames(shared_data):
    """The full and quick profiles score the learned scorer on hololens_000_dev frames that the
    shipped weights never trained on, and the report says so; a training frame is flagged."""
    from tests.conftest import require_scene

    report = _load("report")
    scene = require_scene(shared_data, "hololens_000_dev")
    for prof in ("full", "quick"):
        p = report.PROFILES[prof]
        for start, count in ((p.quality_start, p.quality_count), (p.ablation_start, p.ablation_count)):
            names = report._image_names(scene, list(range(start, start + count)))
            assert len(names) == count
            assert report.unseen_note(names).startswith(f"All {count} frames"), (prof, names)
    assert "2 of these 3 frames were training frames" in report.unseen_note(["00034.png", "00040.png", "00041.png"])
    assert report.unseen_note(["view_a.png"]) == ""


def test_paths_are_printed_relative_to_the_checkout():
    """The scene root beside the checkout prints as ../shared/data, the checkout as '.', a
    temporary folder as $TMPDIR; a longer name that only starts like a prefix is left alone."""
    import tempfile

    report = _load("report")
    repo, parent = report.REPO, report.REPO.parent
    tmp = Path(tempfile.gettempdir()).resolve()
    assert report.portable_path(parent / "shared" / "data") == "../shared/data"
    text = (f"scenes from `{parent}/shared/data/hololens_000_dev` store {tmp}/patchflow-bench-x/job1.zarr "
            f"figure {repo}/benchmarks/figures/a.png other {parent}x/keep")
    out = report.portable_paths(text)
    assert "`../shared/data/hololens_000_dev`" in out
    assert "$TMPDIR/patchflow-bench-x/job1.zarr" in out
    assert "./benchmarks/figures/a.png" in out
    assert f"{parent}x/keep" in out  # not a path under the checkout's parent


def test_large_scene_tables_from_a_real_run(tmp_path):
    """The job table and the node model of section 5 format the results that
    benchmarks/large_scene.py wrote in the committed report.json (its own --quick run)."""
    report = _load("report")
    data = json.loads((report.REPO / "benchmarks" / "report.json").read_text())
    job = next(r for r in data["runs"] if r["section"] == 5 and r["label"].startswith("large_scene.py job"))
    plan = next(r for r in data["runs"] if r["section"] == 5 and r["label"].startswith("large_scene.py plan"))
    assert job["ok"] and plan["ok"], (job["error"], plan["error"])
    res = {**job["result"], **plan["result"]}
    prof = report.PROFILES["quick"]
    ctx = report.Context(prof, tmp_path, tmp_path, tmp_path / "figures", "cpu",
                         report.Runner(prof, "cpu", lambda s: None), {}, False, "", lambda s: None)
    text = report.LARGE_FORMATTERS["job"]("`large_scene.py job`", res, ctx)
    assert f"Job of {prof.large_job_views} views end to end" in text
    assert re.search(r"\| fused points \| \d+ \|", text), text
    ov = res["overhead"]
    m = _load("large_scene").model(res["job"], ov, res["plan"], driver_s_per_unit=ov["wall_s"] / ov["tasks"])
    text = report.large_model_text(m, ctx)
    assert re.search(r"^\| 100 \| \d+\.\d \| \d+ % \|", text, flags=re.M), text
    assert (tmp_path / "figures" / "large_scene_model.png").is_file()
    assert any(name.startswith("large scenes: Ray") for name, _ in ctx.ratios)


def test_labels_are_drawn_into_the_picture(tmp_path):
    """label_panel adds a title band above (dark text in every column's span) and a row band
    left, and leaves the picture's pixels as they were; labelled files are not labelled twice."""
    labels = _load("labels")
    rng = np.random.default_rng(0)
    img = rng.integers(100, 200, (80, 240, 3), dtype=np.uint8)
    out, record = labels.label_panel(img, ["photo", "depth", "normal"], rows=["ncc", "learned"])
    top, left = record["band_px"], record["row_band_px"]
    assert top > 0 and left > 0 and out.shape == (80 + top, 240 + left, 3)
    assert np.array_equal(out[top:, left:], img)
    band = out[:top, left:]
    for a, b in labels.spans_of(240, None, 3):  # each column's title is drawn in its own span
        assert (band[:, a:b] < 128).any(), (a, b)
    side = out[top:, :left]
    assert (side[:40] < 128).any() and (side[40:] < 128).any()  # 'ncc' and 'learned'
    # a docs picture by name: labelled once, with its record in the PNG; a second pass skips it
    path = tmp_path / "temple_depth_05.png"
    cv2.imwrite(str(path), img)
    assert labels.label_docs(tmp_path) == ["temple_depth_05.png"]
    assert labels.read_labels(path)["columns"] == list(labels.DEPTH_COLUMNS)
    first = cv2.imread(str(path))
    assert first.shape[0] > img.shape[0] and (first[: labels.band_px(80)] < 128).any()
    assert labels.label_docs(tmp_path) == []
    assert np.array_equal(cv2.imread(str(path)), first)
    # two runs' labelled pictures stacked into one comparison with row titles
    cmp = tmp_path / "cmp.png"
    assert labels.compare([path, path], ["ncc", "learned"], cmp) == 0
    rec = labels.read_labels(cmp)
    assert rec["rows"] == ["ncc", "learned"] and rec["columns"] == list(labels.DEPTH_COLUMNS)
    assert cv2.imread(str(cmp)).shape[0] > 2 * img.shape[0]
