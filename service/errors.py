"""User-facing errors of patchflow.

Everything a user can get wrong (spec, scene files, store paths) raises `PatchflowInputError`
with a message that names the file and the field. The CLI prints it and exits with code 2,
the REST API answers 4xx with it; neither shows a traceback. `storage.store.StoreError` (and its
`StoreMismatchError`) are handled the same way.
"""
from __future__ import annotations


class PatchflowInputError(Exception):
    """Bad user input. `str(err)` is the complete message shown to the user."""

    def __init__(self, message: str, *, path: str | None = None, field: str | None = None):
        self.path = path
        self.field = field
        parts = []
        if path:
            parts.append(str(path))
        if field:
            parts.append(f"field '{field}'")
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)


# The store's own errors (a store path that holds a different job, a path that is not a
# store) are defined next to the store, which may not import `service`; the CLI and the REST
# API treat them as user errors too.


class PatchflowClusterError(Exception):
    """A client-side failure talking to a Ray cluster (unreachable or bad address, refused
    request, authentication, an HTTP 5xx of its dashboard). The CLI prints `str(err)` as one
    line and exits with code 1, without a traceback."""
