"""patchflow.service: job spec, scene readers, steps, Ray DAG, CLI, REST (may import
patchflow.pipeline and patchflow.storage; docs/architecture.md)."""
if __name__ != "patchflow.service":  # one module, one name: never also a top-level `service`
    raise ImportError(f"patchflow's service/ folder is the package patchflow.service; import it "
                      f"by that name, not as {__name__!r}")
