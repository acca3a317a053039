"""The `patchflow` console script: argparse front end over service/commands/<name>.py.

Each command module exposes `configure(parser)` and `main(args) -> int` and is imported
lazily, so `patchflow --help` stays fast and lists every command even when one module is
missing (that command then says it is unavailable). User errors (PatchflowInputError,
StoreError) become `error: <message>` on stderr and exit code 2, without a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable, Sequence

# name -> one-line help, in the order shown by `patchflow --help`.
COMMANDS: dict[str, str] = {
    "demo": "reconstruct the built-in synthetic scene locally (the quickest first run)",
    "run": "run a job spec (YAML/JSON) locally with an embedded Ray instance",
    "submit": "submit a job spec to a Ray cluster through the Ray Jobs API",
    "status": "show the status of a submitted Ray job",
    "cancel": "stop a submitted Ray job",
    "logs": "print the logs of a submitted Ray job",
    "inspect": "summarise the contents of a job store",
    "spec": "print the job spec JSON schema, presets or a template",
    "export": "export maps and point clouds from a job store",
    "mesh": "mesh a job's fused cloud (screened Poisson) into a PLY/OBJ",
    "eval": "evaluate depth maps or point clouds against ground truth",
    "train": "train the learned scorer",
    "adapt": "fine-tune the learned scorer on one job's own images (self-supervised)",
    "serve": "start the REST trigger (FastAPI)",
}

EPILOG = """\
examples:
  patchflow demo --out outputs/demo        synthetic scene, local, ~1-3 minutes on 2 cores
  patchflow spec --scene DIR --store out/job.zarr > job.yaml
                                           a job spec: what you must set, defaults commented
  patchflow run job.yaml --preset fast     local run of your own scene (the preset fills
                                           every field job.yaml leaves commented)
  patchflow submit job.yaml --address http://HEAD:8265
  patchflow status raysubmit_XXXX --address http://HEAD:8265

A job writes everything to one Zarr store (spec field output.store); rerunning a job skips
work whose outputs are complete. Exit codes: 0 ok, 1 failure (also: the Ray cluster could not
be reached or refused a request), 2 bad input; `patchflow status` adds 3 FAILED, 4 STOPPED,
5 PENDING/RUNNING (see `patchflow status --help`).
"""


def _user_error_types() -> tuple[type[BaseException], ...]:
    """PatchflowInputError plus the store's StoreError when its module (storage.location) is
    loaded (a StoreError can only come from it, and importing it here would cost a torch
    import: the storage package loads the store)."""
    from patchflow.service.errors import PatchflowInputError

    types: list[type[BaseException]] = [PatchflowInputError]
    location = sys.modules.get("patchflow.storage.location")
    if location is not None:
        types.append(location.StoreError)
    return tuple(types)


def _load_command(name: str):
    """The command module, or None with the reason when it cannot be imported."""
    try:
        return importlib.import_module(f"patchflow.service.commands.{name}"), None
    except ModuleNotFoundError as err:
        return None, f"module {err.name} is not available"
    except Exception as err:  # noqa: BLE001 - a broken module must not break the whole CLI
        return None, f"{type(err).__name__}: {err}"


def _unavailable(name: str, reason: str) -> Callable[[argparse.Namespace], int]:
    def main(args: argparse.Namespace) -> int:
        print(f"error: command '{name}' is unavailable in this installation ({reason})", file=sys.stderr)
        return 1

    return main


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argparse tree. Only the `only` command's module is imported (others are listed with
    their one-line help); with `only=None` no command module is imported."""
    parser = argparse.ArgumentParser(
        prog="patchflow",
        description="patchflow: learned PatchMatch multi-view stereo as a batch service. "
        "Calibrated photos in; per-view depth/normal/visibility maps and a fused, "
        "coloured, oriented point cloud (PLY) out.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"patchflow {_version()}")
    parser.set_defaults(_main=None, _unavailable=False)  # a chosen command's parser sets both
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        if name != only:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        module, reason = _load_command(name)
        doc = (module.__doc__ or "").strip() if module is not None else ""
        p = sub.add_parser(
            name,
            help=help_text,
            description=doc or help_text,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        if module is None:
            p.set_defaults(_main=_unavailable(name, reason), _unavailable=True)
            continue
        module.configure(p)
        p.set_defaults(_main=module.main)
    return parser


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("patchflow")
    except Exception:  # noqa: BLE001
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `patchflow` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # Import only the chosen command (fast startup, and one broken module cannot break others).
    chosen = next((a for a in argv if not a.startswith("-")), None)
    only = chosen if chosen in COMMANDS else None
    parser = build_parser(only=only)
    args, extra = parser.parse_known_args(argv)
    if extra and not args._unavailable:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if args._main is None:
        parser.print_help()
        return 0 if not argv else 2
    try:
        code = args._main(args)
    except Exception as err:
        from patchflow.service.errors import PatchflowClusterError

        if isinstance(err, _user_error_types()):
            print(f"error: {err}", file=sys.stderr)
            return 2
        if isinstance(err, PatchflowClusterError):
            print(f"error: {err}", file=sys.stderr)
            return 1
        raise
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
