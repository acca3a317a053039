"""patchflow: learned PatchMatch multi-view stereo as a dataflow batch service (Ray + Zarr).

One import namespace over the repository's three top-level folders: `patchflow.pipeline`
(pipeline/: pure tensor code), `patchflow.storage` (storage/: the Zarr job store and exports)
and `patchflow.service` (service/: job spec, scene readers, steps, Ray DAG, CLI, REST); each
imports only the layers below it (docs/architecture.md, enforced by tests/test_layers.py).
An installed wheel holds them as patchflow/{pipeline,storage,service} (pyproject.toml's
package-dir maps the folders), so nothing generic lands in site-packages. Run from a source
checkout without installing (the checkout root on sys.path), this package adds that root to
its `__path__`, so `patchflow.pipeline` is the checkout's pipeline/. `python -m patchflow` is
the `patchflow` command.
"""
from __future__ import annotations

from pathlib import Path as _Path

__version__ = "0.1.0"


def _checkout_root() -> _Path | None:
    """The source checkout this package sits in (its pyproject.toml names patchflow), else None."""
    root = _Path(__file__).resolve().parent.parent
    try:
        project = (root / "pyproject.toml").read_text(encoding="utf-8")
    except OSError:
        return None
    if 'name = "patchflow"' in project and (root / "pipeline" / "__init__.py").is_file():
        return root
    return None


_root = _checkout_root()
if _root is not None and str(_root) not in __path__:  # noqa: F821 - the package's own __path__
    __path__.append(str(_root))  # noqa: F821
del _root
