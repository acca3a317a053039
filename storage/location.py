"""Where a store's bytes live: a local folder or an object-store URL (`s3://bucket/prefix`).

The lowest layer of storage/: the store's error type, the URL test, the fsspec filesystem of an
object-store URL (credentials and endpoint from the environment), and the names of the root
entries that are not store content. `storage.store` (the arrays) and `storage.lease` (the
writer lease) both build on it and on nothing of each other's internals.
"""
from __future__ import annotations

import os
from typing import Any

__all__ = ["StoreError", "is_url", "s3_storage_options", "fsspec_for", "LEASE_DIR", "NON_CONTENT"]


class StoreError(Exception):
    """A store path is unusable (missing, not a patchflow store, wrong contents).

    `path` names the store. The CLI and the REST API treat it as a user error.
    """

    def __init__(self, message: str, *, path: str | os.PathLike | None = None):
        self.path = str(path) if path is not None else None
        self.field = None
        super().__init__(f"{self.path}: {message}" if self.path else message)


def is_url(location: str | os.PathLike) -> bool:
    """True for an object-store URL such as 's3://bucket/prefix' (anything 'proto://' except
    file://); such stores go through fsspec, local folders through the file system."""
    s = str(location)
    return "://" in s and not s.startswith("file://")


def s3_storage_options() -> dict:
    """fsspec/s3fs options for s3:// stores. Credentials come from botocore's usual chain
    (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_SESSION_TOKEN, AWS_PROFILE and
    ~/.aws/credentials, instance roles); AWS_ENDPOINT_URL_S3 or AWS_ENDPOINT_URL points at an
    S3-compatible server (MinIO, Ceph, a test server)."""
    opts: dict[str, Any] = {}
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if endpoint:
        opts["endpoint_url"] = endpoint
    if os.environ.get("AWS_PROFILE"):
        opts["profile"] = os.environ["AWS_PROFILE"]
    return opts


def fsspec_for(url: str, *, asynchronous: bool = False):
    """(fsspec filesystem, root path without protocol) of an object-store URL such as
    's3://bucket/prefix'; StoreError naming the URL when its protocol cannot be served."""
    try:
        import fsspec  # noqa: PLC0415 - object-store URLs only (local stores never load it)
    except ImportError:  # pragma: no cover - fsspec comes with zarr
        raise StoreError("object-store URLs need fsspec", path=url) from None
    proto = url.split("://", 1)[0]
    opts = s3_storage_options() if proto in ("s3", "s3a") else {}
    try:
        fs = fsspec.filesystem(proto, asynchronous=asynchronous, **opts)
    except ImportError as err:
        raise StoreError(f"{proto}:// stores need an extra package ({err}); install patchflow[s3]",
                         path=url) from None
    except ValueError as err:
        raise StoreError(f"unsupported store URL ({err})", path=url) from None
    return fs, url.split("://", 1)[1].rstrip("/")


# Root entries that are no store content: `adapt/` (written by `patchflow adapt` before the
# job's first run) and the writer lease (storage/lease.py, taken before the store exists).
LEASE_DIR = "_lease"
NON_CONTENT = frozenset({"adapt", LEASE_DIR})
