"""Storage: the chunked Zarr job store (`storage.store`) and exports. Never imports service/."""
from storage.store import JobStore, StoreError, StoreMismatchError, inspect_store

__all__ = ["JobStore", "StoreError", "StoreMismatchError", "inspect_store"]
