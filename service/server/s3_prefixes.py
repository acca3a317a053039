"""S3 prefixes a REST server accepts for scenes and stores (`patchflow serve --allow-s3`).

Owns the strict reading of `s3://bucket/key` URLs (bucket and key segments, no '.', '..' or
empty segments, no '?', '#', '%' or backslash that s3fs or a proxy could read differently)
and the match of a URL against allowed prefixes on segment boundaries: `s3://b/pre` allows
`s3://b/pre` and `s3://b/pre/x`, never `s3://b/prefix2`. Touches no object store except in
`s3_prefix_exists`; knows nothing about HTTP.
"""
from __future__ import annotations

import re

__all__ = ["parse_s3_url", "normalise_s3_url", "allowed_prefix", "s3_prefix_exists"]

_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.\-]{1,61}[a-z0-9]$")
_FORBIDDEN = set("?#%\\") | {chr(c) for c in range(32)} | {"\x7f"}


def parse_s3_url(url: str) -> tuple[str, tuple[str, ...]]:
    """(bucket, key segments) of `url`, e.g. 's3://b/scenes/temple/' -> ('b', ('scenes',
    'temple')); a trailing '/' is dropped. Raises ValueError saying what is wrong: another
    scheme, a bad bucket name, an empty, '.' or '..' segment, or a character in _FORBIDDEN."""
    if not isinstance(url, str) or not url.startswith("s3://"):
        raise ValueError(f"{url!r} is not an s3:// URL")
    bad = sorted({ch for ch in url if ch in _FORBIDDEN})
    if bad:
        raise ValueError(f"{url!r} holds characters an S3 path here may not have: {bad!r}")
    bucket, _, key = url[len("s3://"):].partition("/")
    if not _BUCKET.match(bucket) or ".." in bucket:
        raise ValueError(f"{url!r}: {bucket!r} is not a valid S3 bucket name")
    segments = tuple(key.split("/")) if key else ()
    if segments and segments[-1] == "":
        segments = segments[:-1]
    for seg in segments:
        if seg in ("", ".", ".."):
            raise ValueError(f"{url!r}: empty, '.' and '..' path segments are not accepted")
    return bucket, segments


def normalise_s3_url(url: str) -> str:
    """`url` in one spelling ('s3://bucket' or 's3://bucket/a/b', no trailing '/');
    ValueError as `parse_s3_url`."""
    bucket, segments = parse_s3_url(url)
    return "/".join((f"s3://{bucket}",) + segments)


def allowed_prefix(url: str, prefixes: tuple[str, ...] | list[str]) -> str | None:
    """The first of `prefixes` (normalised s3:// URLs) that `url` lies under, comparing whole
    segments; None when none does. ValueError when `url` is not a valid s3:// URL."""
    bucket, segments = parse_s3_url(url)
    for prefix in prefixes:
        p_bucket, p_segments = parse_s3_url(prefix)
        if p_bucket == bucket and segments[:len(p_segments)] == p_segments:
            return prefix
    return None


def s3_prefix_exists(url: str) -> bool:
    """Whether any object lies at or under the normalised s3:// URL `url` (credentials and
    endpoint as for s3:// stores: storage.store.s3_storage_options). Raises OSError (or
    PermissionError) when the object store cannot be asked."""
    import fsspec  # noqa: PLC0415 - only servers that allow S3 load it

    from patchflow.storage.store import s3_storage_options  # noqa: PLC0415 - zarr and numpy

    fs = fsspec.filesystem("s3", **s3_storage_options())
    path = url[len("s3://"):]
    fs.invalidate_cache(path)
    return bool(fs.exists(path))
