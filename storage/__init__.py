"""Storage: the chunked Zarr job store (`storage.store`) and exports. Never imports service/."""
from storage.lease import StoreLease, StoreLeaseError, read_lease
from storage.store import JobStore, StoreError, StoreMismatchError, inspect_store

__all__ = ["JobStore", "StoreError", "StoreMismatchError", "inspect_store", "StoreLease", "StoreLeaseError",
           "read_lease"]
