"""patchflow.storage: the chunked Zarr job store (`store`), its writer lease (`lease`) and
exports. Imports patchflow.pipeline only, never patchflow.service (docs/architecture.md)."""
if __name__ != "patchflow.storage":  # one module, one name: never also a top-level `storage`
    raise ImportError(f"patchflow's storage/ folder is the package patchflow.storage; import it "
                      f"by that name, not as {__name__!r}")
from patchflow.storage.lease import StoreLease, StoreLeaseError, read_lease
from patchflow.storage.store import JobStore, StoreError, StoreMismatchError, inspect_store

__all__ = ["JobStore", "StoreError", "StoreMismatchError", "inspect_store", "StoreLease", "StoreLeaseError",
           "read_lease"]
