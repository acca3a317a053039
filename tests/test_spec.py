"""Job spec: schema, presets, bounds and units, relative path resolution, error messages."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from patchflow.pipeline.options import FusionOptions, PatchMatchOptions
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.spec import (
    PRESETS,
    ColmapSource,
    JobSpec,
    LocalCompute,
    MvsnetSource,
    RayCompute,
    apply_preset,
    json_schema,
    load_spec,
    spec_from_dict,
    spec_hash,
    spec_to_yaml,
)


def _d(**kw) -> dict:
    d = {"name": "job", "scene": {"type": "colmap", "path": "/data/s"}, "output": {"store": "/out/s.zarr"}}
    d.update(kw)
    return d


def test_minimal_spec_defaults():
    s = spec_from_dict(_d())
    assert isinstance(s.scene, ColmapSource)
    assert s.scene.images_dir == "images" and s.scene.sparse_dir == "sparse"
    assert isinstance(s.compute, LocalCompute) and s.compute.num_cpus is None
    assert isinstance(s.patchmatch, PatchMatchOptions) and isinstance(s.fusion, FusionOptions)
    assert s.ref_views is None and s.depth_range is None
    assert 1 <= s.num_source_views <= 32 and s.max_image_size_px == 1600


def test_discriminated_unions():
    s = spec_from_dict(
        _d(
            scene={"type": "mvsnet", "path": "/d", "images_dir": "../other/images"},
            compute={"mode": "ray", "address": "ray://head:10001", "num_gpus_per_task": 0.5},
        )
    )
    assert isinstance(s.scene, MvsnetSource) and s.scene.cams_dir == "cams" and s.scene.pair_file == "pair.txt"
    assert isinstance(s.compute, RayCompute)
    assert s.compute.num_gpus_per_task == 0.5 and s.compute.num_cpus_per_task == 1 and s.compute.max_retries == 3
    with pytest.raises(PatchflowInputError, match="scene"):
        spec_from_dict(_d(scene={"type": "nerf", "path": "/d"}))
    with pytest.raises(PatchflowInputError, match="compute.address"):
        spec_from_dict(_d(compute={"mode": "ray"}))


def test_frozen_and_extra_forbidden():
    s = spec_from_dict(_d())
    with pytest.raises(Exception):
        s.name = "other"  # frozen
    with pytest.raises(PatchflowInputError) as ei:
        spec_from_dict(_d(num_source_veiws=3))
    assert ei.value.field == "num_source_veiws" and "unknown field" in str(ei.value)
    with pytest.raises(PatchflowInputError) as ei:
        spec_from_dict(_d(patchmatch={"iterations": 3}))
    assert ei.value.field == "patchmatch.iterations"


@pytest.mark.parametrize(
    "update, field",
    [
        ({"num_source_views": 0}, "num_source_views"),
        ({"num_source_views": 100}, "num_source_views"),
        ({"max_image_size_px": 4}, "max_image_size_px"),
        ({"max_image_size_px": 100000}, "max_image_size_px"),
        ({"depth_range": [2.0, 1.0]}, "depth_range"),
        ({"depth_range": [1.0, 1.0]}, "depth_range"),
        ({"depth_range": [-1.0, 1.0]}, "depth_range"),
        ({"depth_range": [1.0, float("nan")]}, "depth_range"),
        ({"ref_views": []}, "ref_views"),
        ({"ref_views": ["a.png", "a.png"]}, "ref_views"),
        ({"name": "has space"}, "name"),
        ({"compute": {"mode": "ray", "address": "auto", "num_gpus_per_task": -1}}, "compute.num_gpus_per_task"),
        ({"compute": {"mode": "ray", "address": "auto", "max_retries": 1000}}, "compute.max_retries"),
        ({"compute": {"mode": "local", "num_cpus": 0}}, "compute.num_cpus"),
        ({"patchmatch": {"num_selected_views": 0}}, "patchmatch.num_selected_views"),
        ({"fusion": {"median_kernel_px": 4}}, "fusion"),
        ({"output": {"store": ""}}, "output.store"),
    ],
)
def test_bounds(update, field):
    with pytest.raises(PatchflowInputError) as ei:
        spec_from_dict(_d(**update), source="job.yaml")
    assert ei.value.field == field, str(ei.value)
    assert str(ei.value).startswith("job.yaml: ")


def test_all_errors_listed():
    with pytest.raises(PatchflowInputError) as ei:
        spec_from_dict({"name": "j", "scene": {"type": "colmap"}, "num_source_views": -2}, source="x.yaml")
    msg = str(ei.value)
    for f in ("scene.path", "num_source_views", "output"):
        assert f"'{f}'" in msg, msg
    assert "3 errors" in msg


def test_every_field_described_and_numbers_bounded():
    schema = json_schema()
    defs = schema["$defs"]
    assert set(defs) >= {"ColmapSource", "MvsnetSource", "LocalCompute", "RayCompute", "OutputSpec"}

    def walk(props: dict, where: str):
        for name, p in props.items():
            assert p.get("description"), f"{where}.{name} has no description"

    walk(schema["properties"], "JobSpec")
    for dname, d in defs.items():
        walk(d.get("properties", {}), dname)
    # Every plain number of the spec's own models has bounds.
    for model in (JobSpec, LocalCompute, RayCompute):
        for name, f in model.model_fields.items():
            if f.annotation in (int, float) or str(f.annotation) in ("int | None", "float | None"):
                metas = [type(m).__name__ for m in f.metadata]
                assert any(m in metas for m in ("Ge", "Gt", "Interval")), f"{model.__name__}.{name}"
                assert any(m in metas for m in ("Le", "Lt", "Interval")), f"{model.__name__}.{name}"
    assert "max_image_size_px" in JobSpec.model_fields  # unit in the name


def test_relative_paths_resolve_against_spec_folder(tmp_path: Path):
    sub = tmp_path / "jobs"
    sub.mkdir()
    (sub / "job.yaml").write_text(
        yaml.safe_dump(
            {
                "name": "rel",
                "scene": {"type": "mvsnet", "path": "../scenes/a", "images_dir": "../b/images"},
                "output": {"store": "out/a.zarr"},
            }
        )
    )
    s = load_spec(sub / "job.yaml")
    assert Path(s.scene.path) == (tmp_path / "scenes" / "a").resolve()
    assert Path(s.output.store) == (sub / "out" / "a.zarr").resolve()
    assert s.scene.images_dir == "../b/images"  # relative to the scene folder, resolved by the reader
    # JSON too, and absolute paths stay as they are.
    (sub / "job.json").write_text(
        json.dumps({"name": "abs", "scene": {"type": "colmap", "path": "/abs/scene"}, "output": {"store": "/abs/o"}})
    )
    s = load_spec(sub / "job.json")
    assert s.scene.path == "/abs/scene" and s.output.store == "/abs/o"


def test_load_spec_errors_name_the_file(tmp_path: Path):
    with pytest.raises(PatchflowInputError, match="does not exist"):
        load_spec(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(PatchflowInputError, match="bad.yaml: not valid YAML"):
        load_spec(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(PatchflowInputError, match="empty"):
        load_spec(empty)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(PatchflowInputError, match="mapping"):
        load_spec(lst)
    typo = tmp_path / "typo.yaml"
    typo.write_text(
        yaml.safe_dump({"name": "t", "scene": {"type": "colmap", "path": "s", "sparse": "x"}, "output": {"store": "o"}})
    )
    with pytest.raises(PatchflowInputError) as ei:
        load_spec(typo)
    assert str(typo) in str(ei.value) and ei.value.field == "scene.sparse"


def test_yaml_round_trip(tmp_path: Path):
    s = spec_from_dict(_d(ref_views=["a.png"], depth_range=[0.5, 2.0]))
    f = tmp_path / "s.yaml"
    f.write_text(spec_to_yaml(s))
    assert load_spec(f) == s


def test_presets_are_typed_and_hr_is_paper_at_3200_px():
    """Presets are validated option models (a bad value fails at import, not at a user's
    run); `hr` is `paper` with its image cap and fusion chunking, not a second copy."""
    from patchflow.pipeline.options import PatchMatchOptions
    from patchflow.service.job.spec import Preset

    assert all(isinstance(p, Preset) for p in PRESETS.values())
    paper, hr = PRESETS["paper"], PRESETS["hr"]
    assert isinstance(paper.patchmatch, PatchMatchOptions) and hr.patchmatch == paper.patchmatch
    assert (hr.max_image_size_px, paper.max_image_size_px) == (3200, 1920)
    assert hr.num_source_views == paper.num_source_views
    assert hr.fusion.rows_per_chunk == 64 and "rows_per_chunk" not in paper.fields()["fusion"]
    # only the fields a preset sets are merged under a spec, in declaration order
    assert list(paper.fields()) == ["num_source_views", "max_image_size_px", "patchmatch", "fusion"]
    assert "seed" not in paper.fields()["patchmatch"]
    with pytest.raises(ValueError):
        Preset(patchmatch=PatchMatchOptions(scales=(0.5,), iterations_per_scale=(1, 2)))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_apply_and_validate(name: str, tmp_path: Path):
    base = spec_from_dict(_d())
    s = apply_preset(base, name)
    assert isinstance(s, JobSpec)
    assert base == spec_from_dict(_d())  # never mutated
    for key, val in PRESETS[name].fields().items():
        if isinstance(val, dict):
            for k2, v2 in val.items():
                got = getattr(getattr(s, key), k2)
                assert got == (tuple(v2) if isinstance(v2, list) else v2), (key, k2)
        else:
            assert getattr(s, key) == val
    # A preset result survives the YAML round trip and loads as a spec file.
    f = tmp_path / f"{name}.yaml"
    f.write_text(spec_to_yaml(s))
    assert load_spec(f) == s


def test_presets_order_by_cost():
    def cost(s: JobSpec) -> float:
        pm = s.patchmatch
        pix = s.max_image_size_px**2
        return pix * sum(
            it * sc * sc * (pm.adaptive_sampling_k + 1) * s.num_source_views
            for it, sc in zip(pm.iterations_per_scale, pm.scales)
        )

    base = spec_from_dict(_d())
    fast, paper, hr = (apply_preset(base, n) for n in ("fast", "paper", "hr"))
    assert cost(fast) < cost(paper) / 3
    assert cost(hr) > cost(paper)
    assert paper.patchmatch.iterations_per_scale == (8, 3, 3)
    assert paper.patchmatch.num_selected_views == 3 and paper.patchmatch.geometric_consistency
    assert hr.max_image_size_px > paper.max_image_size_px
    # fast saves iterations and sources, not supporting pixels (k=3 starved the ncc scorer).
    assert fast.patchmatch.adaptive_sampling_k == 8
    assert sum(fast.patchmatch.iterations_per_scale) < sum(base.patchmatch.iterations_per_scale)
    assert fast.num_source_views < base.num_source_views
    with pytest.raises(PatchflowInputError, match="unknown preset"):
        apply_preset(base, "ultra")


def test_spec_hash_tracks_results_only():
    a = spec_from_dict(_d())
    assert spec_hash(a) == spec_hash(spec_from_dict(_d()))
    assert len(spec_hash(a)) == 64
    # Name, store and compute do not change the result.
    assert spec_hash(a) == spec_hash(spec_from_dict(_d(name="other", output={"store": "/elsewhere"})))
    assert spec_hash(a) == spec_hash(spec_from_dict(_d(compute={"mode": "ray", "address": "auto"})))
    # Anything that changes the maps does.
    for upd in (
        {"max_image_size_px": 800},
        {"ref_views": ["x.png"]},
        {"depth_range": [1.0, 2.0]},
        {"patchmatch": {"seed": 1}},
        {"fusion": {"min_consistent_views": 3}},
        {"scene": {"type": "colmap", "path": "/data/other"}},
    ):
        assert spec_hash(spec_from_dict(_d(**upd))) != spec_hash(a), upd
    assert spec_hash(apply_preset(a, "fast")) != spec_hash(a)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_run_on_a_reduced_scene(name: str, tmp_path: Path):
    """Each preset's options drive the real engine on a 3-view 32x24 copy of a scene.

    Reduced copy: tiny images, one reference view, plain-PyTorch path (fused_kernel 'off', so
    no JIT build). The learned scorer uses the shipped weights, or a seeded untrained model
    where a checkout has none (this checks that the options run, not their quality).
    """
    import torch

    from patchflow.pipeline import networks
    from patchflow.pipeline.camera import scaled_size
    from patchflow.pipeline.patchmatch import reconstruct_views
    from patchflow.service.scenes import load_working_image, read_scene
    from tests.scene_builders import colmap_spec, make_colmap_scene

    root = make_colmap_scene(tmp_path / "s", n=3, h=24, w=32)
    spec = apply_preset(colmap_spec(root), name)
    spec = spec.model_copy(update={"patchmatch": spec.patchmatch.model_copy(update={"fused_kernel": "off"})})
    scene = read_scene(spec)
    images = [load_working_image(scene, v) for v in range(scene.meta.num_views)]
    model = None
    if spec.patchmatch.scorer == "learned":
        try:
            model = networks.load_pretrained()
        except FileNotFoundError:
            torch.manual_seed(0)
            model = networks.PatchflowModel().eval()
    out = reconstruct_views(spec.patchmatch, scene.meta, images, model=model, views=[1])
    maps = out[1]
    h, w = scaled_size(24, 32, spec.patchmatch.scales[-1])
    assert tuple(maps.depth.shape) == (h, w) and tuple(maps.normal.shape) == (3, h, w)
    lo, hi = scene.meta.depth_ranges[1]
    d = maps.depth[maps.depth > 0]
    assert d.numel() > 0 and torch.isfinite(d).all()
    assert float(d.min()) >= lo * 0.99 and float(d.max()) <= hi * 1.01


def test_preset_keeps_fields_the_spec_sets(tmp_path: Path):
    """A preset only fills the fields a spec leaves unset: the user's explicit fields win."""
    f = tmp_path / "job.yaml"
    f.write_text(
        yaml.safe_dump(
            _d(max_image_size_px=800, patchmatch={"scorer": "ncc", "seed": 7},
               fusion={"max_normal_deg": 25.0})
        )
    )
    spec = load_spec(f)
    paper = apply_preset(spec, "paper")
    assert paper.max_image_size_px == 800  # user's, not paper's 1920
    assert paper.num_source_views == PRESETS["paper"].num_source_views  # unset: preset's
    assert paper.patchmatch.scorer == "ncc" and paper.patchmatch.seed == 7
    assert paper.patchmatch.iterations_per_scale == (8, 3, 3)  # unset nested field: preset's
    assert paper.fusion.max_normal_deg == 25.0
    assert paper.fusion.max_reprojection_px == PRESETS["paper"].fusion.max_reprojection_px
    assert paper.scene == spec.scene and paper.output == spec.output
    # The input is unchanged, and a spec built in code (tag left at its default) works too.
    assert spec.max_image_size_px == 800 and spec.num_source_views == 6
    coded = JobSpec(name="j", scene=ColmapSource(path="/d"), output={"store": "/o.zarr"},
                    num_source_views=2)
    fast = apply_preset(coded, "fast")
    assert isinstance(fast.scene, ColmapSource) and fast.num_source_views == 2
    assert fast.patchmatch.iterations_per_scale == (4, 2, 1)


def test_check_learned_scorer_needs_weights(tmp_path: Path, monkeypatch, capsys):
    """`patchflow spec --check` with scorer 'learned' checks the weights file exists (no model load)."""
    from patchflow.pipeline import networks
    from patchflow.service import cli

    f = tmp_path / "job.yaml"
    f.write_text(yaml.safe_dump(_d(patchmatch={"scorer": "learned"})))
    ncc = tmp_path / "ncc.yaml"
    ncc.write_text(yaml.safe_dump(_d()))
    (tmp_path / "w").mkdir()
    monkeypatch.setattr(networks, "WEIGHTS_DIR", tmp_path / "w")
    assert cli.main(["spec", "--check", str(f), "--no-scene"]) != 0
    err = capsys.readouterr().err
    assert "weights" in err and str(tmp_path / "w" / networks.DEFAULT_WEIGHTS) in err
    assert "patchmatch.scorer" in err
    # The ncc scorer needs none; --preset paper turns learned on, so it checks again.
    assert cli.main(["spec", "--check", str(ncc), "--no-scene"]) == 0
    assert cli.main(["spec", "--check", str(ncc), "--no-scene", "--preset", "paper"]) != 0
    capsys.readouterr()
    (tmp_path / "w" / networks.DEFAULT_WEIGHTS).write_bytes(b"stub")
    assert cli.main(["spec", "--check", str(f), "--no-scene"]) == 0
    assert "learned weights ok" in capsys.readouterr().out


def test_store_mismatch_names_the_differing_fields(tmp_path: Path):
    """A store made for one spec refuses another and names the job fields that differ."""
    from patchflow.storage.store import JobStore, StoreMismatchError

    a = spec_from_dict(_d())
    b = spec_from_dict(_d(max_image_size_px=800, patchmatch={"seed": 3}))
    store = tmp_path / "job.zarr"
    JobStore.create(store, a.model_dump_json(), spec_hash=spec_hash(a))
    with pytest.raises(StoreMismatchError) as info:
        JobStore.create(store, b.model_dump_json(), spec_hash=spec_hash(b))
    msg = str(info.value)
    assert "max_image_size_px" in msg and "patchmatch.seed" in msg and "spec hash" in msg
    assert "fusion" not in msg and "name" not in msg.split("job differs in:")[1].split(";")[0]
    # The same job reopens.
    JobStore.create(store, a.model_dump_json(), spec_hash=spec_hash(a))


# ------------------------------------------------------------------ export of a real job store
from tests.test_export import job_store  # noqa: E402,F401 - the real-store fixture


def test_export_makes_only_requested_folders_and_robust_previews(job_store, tmp_path):  # noqa: F811
    """--formats ply,png makes no map folders; depth previews colour over the map's own
    2nd-98th percentile unless a range is given."""
    import cv2

    from patchflow.service.job.export import export_store
    from patchflow.service.job.fusion_step import fusion_step
    from patchflow.storage import export as ex

    spec, store, sc = job_store
    fusion_step(spec, store, list(range(sc.num_views)), 0)
    out = tmp_path / "a"
    export_store(store, out, ["ply", "png"], progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["fused.ply", "preview"]

    out = tmp_path / "b"
    export_store(store, out, ["npy", "png"], views=[0], progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["confidence", "depth", "depth_raw", "normal", "normal_raw",
                                                     "preview"]
    stem = sc.names[0].rsplit(".", 1)[0]
    for kind in ("depth", "depth_raw"):
        d = np.load(out / kind / f"{stem}.npy")
        png = cv2.cvtColor(cv2.imread(str(out / "preview" / f"{stem}_{kind}.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(png, ex.depth_preview(d, ex.robust_depth_range(d)))
        lo, hi = ex.robust_depth_range(d)
        vals = d[d > 0]
        assert vals.min() <= lo < hi <= vals.max()
    # An explicit range is used as given.
    out = tmp_path / "c"
    export_store(store, out, ["png"], views=[0], progress=False, depth_range=(0.1, 100.0))
    png = cv2.cvtColor(cv2.imread(str(out / "preview" / f"{stem}_depth_raw.png")), cv2.COLOR_BGR2RGB)
    d = np.load(tmp_path / "b" / "depth_raw" / f"{stem}.npy")
    np.testing.assert_array_equal(png, ex.depth_preview(d, (0.1, 100.0)))
    assert not np.array_equal(png, ex.depth_preview(d))
    assert ex.robust_depth_range(np.zeros((3, 3))) == (0.0, 1.0)


# --- templates and presets (issue 13 item 7)
def _cli(argv):
    import contextlib
    import io

    from patchflow.service import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def test_template_leaves_preset_fields_to_the_preset(tmp_path: Path):
    """`patchflow spec ... > job.yaml` then `--preset fast` must use fast's values. Before,
    the template wrote every field, so the file's defaults won over the preset."""
    code, out, err = _cli(["spec", "--scene-type", "mvsnet", "--scene", "scene", "--store", "o.zarr"])
    assert code == 0, err
    f = tmp_path / "job.yaml"
    f.write_text(out)
    spec = load_spec(f)
    assert spec == spec_from_dict(
        {"name": "my-job", "scene": {"type": "mvsnet", "path": str(tmp_path / "scene")},
         "output": {"store": str(tmp_path / "o.zarr")}}
    )
    for name in PRESETS:
        applied = apply_preset(spec, name)
        pm = PRESETS[name].fields()["patchmatch"]
        assert applied.patchmatch.iterations_per_scale == tuple(pm["iterations_per_scale"]), name
        assert applied.num_source_views == PRESETS[name].fields().get("num_source_views", 6), name
    # The commented defaults are true: uncommenting every field line gives the same spec.
    import re

    text = out[out.index("\nname:") + 1:]  # the header comment ends where the fields start
    lines = [re.sub(r"^(\s*)# ", r"\1", ln) for ln in text.splitlines()]
    g = tmp_path / "all.yaml"
    g.write_text("\n".join(lines) + "\n")
    assert load_spec(g) == spec
    assert len(yaml.safe_load(g.read_text())["patchmatch"]) == len(PatchMatchOptions.model_fields)


def test_template_with_a_preset_writes_its_fields(tmp_path: Path):
    code, out, _ = _cli(["spec", "--preset", "fast", "--scene", "s", "--store", "o.zarr"])
    assert code == 0
    f = tmp_path / "job.yaml"
    f.write_text(out)
    spec = load_spec(f)
    assert spec.patchmatch.iterations_per_scale == (4, 2, 1) and spec.num_source_views == 4
    assert "\nnum_source_views: 4\n" in out and "\n# max_image_size_px: 1600\n" in out


def test_preset_warns_when_the_file_overrides_it(tmp_path: Path):
    """A file that sets every field (an old full template) makes --preset a no-op: `spec
    --check --preset` and `run --preset` say so on stderr; a partial override is listed."""
    full = tmp_path / "full.yaml"
    full.write_text(spec_to_yaml(spec_from_dict(_d())))
    code, out, err = _cli(["spec", "--check", str(full), "--preset", "fast", "--no-scene"])
    assert code == 0 and "spec ok" in out
    assert "warning:" in err and "--preset fast changes nothing" in err
    assert "patchmatch.iterations_per_scale" in err and "num_source_views" in err
    # `run` warns the same way before it starts (here it then stops: the scene is missing).
    ghost = tmp_path / "ghost.yaml"
    ghost.write_text(spec_to_yaml(spec_from_dict(_d(scene={"type": "colmap", "path": str(tmp_path / "none")},
                                                    output={"store": str(tmp_path / "g.zarr")}))))
    code, _, err = _cli(["run", str(ghost), "--preset", "fast", "--no-progress"])
    assert code == 2 and "--preset fast changes nothing" in err and "field 'scene.path'" in err
    part = tmp_path / "part.yaml"
    part.write_text(yaml.safe_dump(_d(patchmatch={"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [2, 2, 2]})))
    code, _, err = _cli(["spec", "--check", str(part), "--preset", "fast", "--no-scene"])
    assert code == 0 and "1 of the 14 fields" in err and "patchmatch.iterations_per_scale" in err
    assert "changes nothing" not in err
    same = tmp_path / "same.yaml"  # setting a field to the preset's own value loses nothing
    same.write_text(yaml.safe_dump(_d(num_source_views=4)))
    code, _, err = _cli(["spec", "--check", str(same), "--preset", "fast", "--no-scene"])
    assert code == 0 and "warning" not in err
    from patchflow.service.job.spec import preset_overrides

    lost, total = preset_overrides(load_spec(full), "paper")
    assert total == 19 and "patchmatch.scorer" in lost and "max_image_size_px" in lost


def test_help_example_writes_a_template_that_the_preset_can_fill():
    """`patchflow --help` shows `spec ... > job.yaml` before `run job.yaml --preset fast`
    (tests/test_scenes_mvsnet.py::test_mvsnet_frame_ids_end_to_end runs exactly that)."""
    from patchflow.service.cli import EPILOG

    lines = [ln.strip() for ln in EPILOG.splitlines()]
    spec_line = next(i for i, ln in enumerate(lines) if ln.startswith("patchflow spec ") and "> job.yaml" in ln)
    run_line = next(i for i, ln in enumerate(lines) if ln.startswith("patchflow run job.yaml --preset fast"))
    assert spec_line < run_line
