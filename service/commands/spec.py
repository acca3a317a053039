"""`patchflow spec`: the job spec's JSON schema, the presets, a template, or a check of a spec file.

  patchflow spec --schema                                   JSON schema of a job spec
  patchflow spec --list-presets                             the preset overrides (YAML)
  patchflow spec --scene-type colmap --scene data/temple --store out/temple.zarr > job.yaml
                                                            a spec (YAML) to edit: only what a job
                                                            must set, every default commented out
  patchflow spec --check job.yaml [--preset fast]           validate a spec and read its scene

A preset gives defaults: fields written in the spec file win over it (field by field inside
patchmatch/fusion), and `--check`/`patchflow run` warn when the file overrides fields the
preset sets. `--preset` with a template writes the preset's fields into it. Reads files only;
never writes a store.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import yaml

from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.spec import (
    PRESETS,
    apply_preset,
    json_schema,
    load_spec,
    preset_warning,
    spec_from_dict,
    spec_template,
)


def configure(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--schema", action="store_true", help="print the JSON schema of a job spec")
    what.add_argument("--list-presets", action="store_true", help="print every preset's overrides")
    what.add_argument(
        "--check", metavar="SPEC", help="validate a job spec file (YAML/JSON) and read its scene"
    )
    parser.add_argument(
        "--preset", choices=sorted(PRESETS),
        help="apply a preset (template or --check): it sets the fields the spec file leaves "
        "unset; fields written in the file win (e.g. max_image_size_px: 800 stays 800 with "
        "--preset paper)",
    )
    parser.add_argument(
        "--scene-type", choices=("colmap", "mvsnet"), default="colmap",
        help="scene format of the template (default colmap)",
    )
    parser.add_argument("--scene", metavar="PATH", help="scene folder of the template")
    parser.add_argument(
        "--images-dir", metavar="DIR",
        help="image folder of the template, relative to the scene folder (default 'images')",
    )
    parser.add_argument("--store", metavar="PATH", help="output store of the template")
    parser.add_argument("--name", default="my-job", help="job name of the template")
    parser.add_argument(
        "--no-scene", action="store_true", help="with --check: validate the spec only, do not read the scene"
    )


def learned_weights_path():
    """Path of the weights file that `pipeline.networks.load_pretrained` loads (not loaded here)."""
    from patchflow.pipeline import networks  # imports torch, builds no model

    return networks.WEIGHTS_DIR / networks.DEFAULT_WEIGHTS


def _template(args: argparse.Namespace) -> str:
    if not args.scene or not args.store:
        raise PatchflowInputError(
            "a template needs --scene PATH and --store PATH (or use --schema / --check)",
            field="--scene/--store",
        )
    scene = {"type": args.scene_type, "path": args.scene}
    if args.images_dir:
        scene["images_dir"] = args.images_dir
    spec = spec_from_dict(
        {"name": args.name, "scene": scene, "output": {"store": args.store}}, source="<command line>"
    )
    head = (
        "# patchflow job spec; relative paths resolve against this file's folder.\n"
        + (f"# Written out: what a job must set and the fields of preset '{args.preset}'.\n"
           if args.preset else "# Written out: only what a job must set.\n")
        + "# Commented out: every other field at its default; `patchflow run FILE --preset NAME`\n"
        "# fills them from the preset. Uncomment a line to set that field yourself: a field\n"
        "# written in this file wins over any preset. All fields: `patchflow spec --schema`.\n"
    )
    return head + spec_template(spec, args.preset)


def _check(args: argparse.Namespace) -> int:
    spec = load_spec(args.check)
    if args.preset:
        warning = preset_warning(spec, args.preset, args.check)
        if warning:
            print(warning, file=sys.stderr)
        spec = apply_preset(spec, args.preset)
    print(f"{args.check}: spec ok (job '{spec.name}', scene {spec.scene.type} at {spec.scene.path})")
    if spec.patchmatch.scorer == "learned":
        path = learned_weights_path()
        if not path.is_file():
            raise PatchflowInputError(
                f"scorer 'learned' needs the shipped weights, not found at {path}; reinstall "
                "patchflow with its package data, train them with `patchflow train` and copy the "
                "result there, or set patchmatch.scorer: ncc (no weights)",
                path=args.check, field="patchmatch.scorer",
            )
        print(f"learned weights ok: {path}")
    if args.no_scene:
        return 0
    from patchflow.service.scenes import read_scene

    scene = read_scene(spec)
    m = scene.meta
    h, w = (int(x) for x in m.sizes[0])
    oh, ow = (int(x) for x in m.original_sizes[0])
    no_src = sum(1 for v in m.ref_views if m.pairs[v, 0] < 0)
    print(
        f"scene ok: {m.num_views} views, {len(m.ref_views)} to reconstruct, working size {w}x{h} "
        f"(files {ow}x{oh}), {0 if m.points3d is None else len(m.points3d)} sparse points, "
        f"depth {m.depth_ranges[:, 0].min():.4g}..{m.depth_ranges[:, 1].max():.4g}"
        + (f", {no_src} reference view(s) without a source view" if no_src else "")
    )
    if scene.depth_origin:
        print(f"depth ranges from {scene.depth_origin}")
    return 0


def main(args: argparse.Namespace) -> int:
    try:
        return _main(args)
    except BrokenPipeError:  # `patchflow spec --schema | head`
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silence the flush at exit
        except OSError:
            pass
        return 0


def _main(args: argparse.Namespace) -> int:
    if args.schema:
        json.dump(json_schema(), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    if args.list_presets:
        sys.stdout.write(yaml.safe_dump(json.loads(json.dumps({k: p.fields() for k, p in PRESETS.items()})), sort_keys=False))
        return 0
    if args.check:
        return _check(args)
    sys.stdout.write(_template(args))
    return 0
