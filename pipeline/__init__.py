"""patchflow.pipeline: pure tensor functions (geometry, PatchMatch, networks, training, fusion
maths, evaluation, synthetic scenes, masks and ROI geometry, meshing). Imports nothing of
patchflow.storage or patchflow.service (docs/architecture.md, tests/test_layers.py)."""
if __name__ != "patchflow.pipeline":  # one module, one name: never also a top-level `pipeline`
    raise ImportError(f"patchflow's pipeline/ folder is the package patchflow.pipeline; import it "
                      f"by that name, not as {__name__!r}")
