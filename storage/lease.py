"""The writer lease of a job store: one job at a time may write a store.

Owns the lease records under `<store>/_lease/` and the rules for taking, renewing, releasing
and taking over a lease; it never reads or writes the store's arrays (readers such as inspect,
export and status never need the lease). Works on a local folder and on `s3://` stores.

Records: `_lease/gen-<n>.json`, one per generation n = 1, 2, ..., each a JSON object
{job_id, host, pid, boot_id, token, generation, acquired_at, heartbeat_at (Unix seconds,
the holder's clock), ttl_s, heartbeat_s, store}. The holder is the record with the highest
generation; a generation is created exactly once, by an exclusive create:

- local folder: the record is written to a private temporary file, then hard-linked to its
  name (`os.link` fails with EEXIST when the name exists), so a record is complete whenever it
  is visible and of two takers of one generation exactly one succeeds;
- S3: PutObject with `If-None-Match: *` (s3fs `pipe_file(mode="create")`; AWS S3 since 2024,
  the moto server, recent MinIO), then a read-back of the record's token. A server that ignores
  the condition lets two takers both write a generation; the read-back then rejects the
  earlier writer, but one that reads back before the other's write lands also believes it
  won: on such servers a simultaneous takeover of one stale lease can leave two writers.

Taking a lease: no record, or the top record stale, -> create generation top+1 (then delete
the older records); a live top record -> `StoreLeaseError` naming the holder and the store.
Stale: the heartbeat is older than the TTL (never less than twice the holder's own heartbeat
interval), or the holder is a process on this machine (same host name and boot id) that no
longer exists, so a crashed local run resumes at once. A record that cannot be parsed is
stale. Clocks of the hosts that share a store must agree to well within the TTL.

The holder renews its heartbeat from a daemon thread every `heartbeat_s`; a renewal that finds
a newer generation or its own record gone marks the lease lost (`lost` is set, `check()`
raises): the job must stop writing. Between losing and noticing (at most one heartbeat
interval) the old holder may still write; there is no fencing of the store's own writes.
"""
from __future__ import annotations

import json
import logging
import os
import re
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from patchflow.storage.location import LEASE_DIR, StoreError, fsspec_for, is_url

log = logging.getLogger(__name__)

__all__ = ["StoreLease", "StoreLeaseError", "LeaseHolder", "read_lease", "lease_settings",
           "DEFAULT_HEARTBEAT_S", "DEFAULT_TTL_S"]

DEFAULT_HEARTBEAT_S = 10.0
DEFAULT_TTL_S = 60.0
_GEN_RE = re.compile(r"^gen-(\d+)\.json$")
_ACQUIRE_TRIES = 5


class StoreLeaseError(StoreError):
    """The store is being written by another job (its lease is live), or this job lost it."""


def lease_settings() -> tuple[float, float]:
    """(heartbeat_s, ttl_s) from PATCHFLOW_LEASE_HEARTBEAT_S / PATCHFLOW_LEASE_TTL_S, else the
    defaults (10 s, 60 s); ValueError naming the variable for a value that is no number > 0."""
    out = []
    for name, default in (("PATCHFLOW_LEASE_HEARTBEAT_S", DEFAULT_HEARTBEAT_S),
                          ("PATCHFLOW_LEASE_TTL_S", DEFAULT_TTL_S)):
        text = os.environ.get(name)
        try:
            value = default if text in (None, "") else float(text)
        except ValueError:
            value = -1.0
        if not value > 0:
            raise ValueError(f"environment variable {name}={text!r}: expected seconds > 0")
        out.append(value)
    return out[0], out[1]


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's) or cannot tell: assume alive
    return True


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t))


@dataclass(frozen=True)
class LeaseHolder:
    """One lease record (see the module docstring); times are Unix seconds."""

    job_id: str
    host: str
    pid: int
    boot_id: str
    token: str
    generation: int
    acquired_at: float
    heartbeat_at: float
    ttl_s: float
    heartbeat_s: float

    @classmethod
    def parse(cls, data: bytes) -> "LeaseHolder | None":
        """The record in `data`, or None when it is not a complete lease record."""
        try:
            d = json.loads(data)
            return cls(job_id=str(d["job_id"]), host=str(d["host"]), pid=int(d["pid"]),
                       boot_id=str(d.get("boot_id", "")), token=str(d["token"]),
                       generation=int(d["generation"]), acquired_at=float(d["acquired_at"]),
                       heartbeat_at=float(d["heartbeat_at"]), ttl_s=float(d["ttl_s"]),
                       heartbeat_s=float(d["heartbeat_s"]))
        except (ValueError, KeyError, TypeError):
            return None

    def to_json(self, store: str) -> bytes:
        return json.dumps({**self.__dict__, "store": store}, indent=1).encode()

    def describe(self, now: float) -> str:
        """'job J (host H, pid P) since <UTC>, last heartbeat N s ago'."""
        return (f"job {self.job_id} (host {self.host}, pid {self.pid}) since {_utc(self.acquired_at)}, "
                f"last heartbeat {max(0.0, now - self.heartbeat_at):.0f} s ago ({_utc(self.heartbeat_at)})")

    def stale(self, now: float, ttl_s: float) -> bool:
        """Whether a taker with TTL `ttl_s` may take this lease over at time `now`."""
        if now - self.heartbeat_at > max(ttl_s, 2.0 * self.heartbeat_s):
            return True
        same_machine = self.host == socket.gethostname() and self.boot_id == _boot_id() and self.boot_id
        return bool(same_machine) and self.pid != os.getpid() and not _pid_alive(self.pid)


class _LocalRecords:
    """Lease records in `<folder>/_lease/` on a local file system."""

    def __init__(self, root: Path):
        self.root = root
        self.dir = root / LEASE_DIR
        self.made_root = False  # the lease created the store folder (tidy removes it if empty)

    def names(self) -> list[str]:
        try:
            return os.listdir(self.dir)
        except (FileNotFoundError, NotADirectoryError):
            return []

    def read(self, name: str) -> bytes | None:
        try:
            return (self.dir / name).read_bytes()
        except (FileNotFoundError, NotADirectoryError):
            return None

    def _tmp(self, name: str, data: bytes) -> Path:
        if self.root.exists() and not self.root.is_dir():
            raise StoreError("exists and is not a folder", path=self.root)
        if not self.root.exists():
            self.root.mkdir(parents=True, exist_ok=True)
            self.made_root = True
        self.dir.mkdir(exist_ok=True)
        tmp = self.dir / f".tmp-{uuid.uuid4().hex}-{name}"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        return tmp

    def create(self, name: str, data: bytes) -> bool:
        """Write `name` only when it does not exist yet (atomic: hard link of a complete file)."""
        tmp = self._tmp(name, data)
        try:
            os.link(tmp, self.dir / name)
            return True
        except FileExistsError:
            return False
        finally:
            tmp.unlink(missing_ok=True)

    def replace(self, name: str, data: bytes) -> None:
        os.replace(self._tmp(name, data), self.dir / name)

    def delete(self, name: str) -> None:
        (self.dir / name).unlink(missing_ok=True)

    def tidy(self) -> None:
        """Remove the lease folder when it is empty, and the store folder when the lease made it
        and it stayed empty (a path left as it was before the job)."""
        for folder, ours in ((self.dir, True), (self.root, self.made_root)):
            try:
                if ours:
                    folder.rmdir()
            except OSError:
                return


class _S3Records:
    """Lease records under `<prefix>/_lease/` of an object store (s3fs); never cached."""

    def __init__(self, url: str):
        self.fs, root = fsspec_for(url)
        self.prefix = f"{root}/{LEASE_DIR}"

    def names(self) -> list[str]:
        try:
            entries = self.fs.ls(self.prefix, detail=False, refresh=True)
        except FileNotFoundError:
            return []
        return [e.rstrip("/").rsplit("/", 1)[-1] for e in entries]

    def read(self, name: str) -> bytes | None:
        self.fs.invalidate_cache(f"{self.prefix}/{name}")  # s3fs checks a cached listing first
        try:
            return self.fs.cat_file(f"{self.prefix}/{name}")
        except FileNotFoundError:
            return None

    def create(self, name: str, data: bytes) -> bool:
        """PutObject with If-None-Match: * (False when the key exists or a concurrent
        conditional write conflicts)."""
        try:
            self.fs.pipe_file(f"{self.prefix}/{name}", data, mode="create")
            return True
        except FileExistsError:
            return False
        except OSError as err:  # 409 ConditionalRequestConflict: another create in flight
            log.info("conditional create of %s/%s failed: %s", self.prefix, name, err)
            return False

    def replace(self, name: str, data: bytes) -> None:
        self.fs.pipe_file(f"{self.prefix}/{name}", data)

    def delete(self, name: str) -> None:
        try:
            self.fs.rm_file(f"{self.prefix}/{name}")
        except FileNotFoundError:
            pass
        self.fs.invalidate_cache(self.prefix)

    def tidy(self) -> None:
        pass  # an object store has no empty folders


def _records(store: str | os.PathLike):
    return _S3Records(str(store).rstrip("/")) if is_url(store) else _LocalRecords(Path(store).expanduser().resolve())


def _generations(records) -> list[int]:
    """Generations present, ascending."""
    return sorted(int(m.group(1)) for m in map(_GEN_RE.match, records.names()) if m)


def _gen_name(gen: int) -> str:
    return f"gen-{gen:09d}.json"


def read_lease(store: str | os.PathLike) -> LeaseHolder | None:
    """The current holder record of `store` (highest generation), None when nobody holds it.
    Read-only; says nothing about whether the holder is still alive (`LeaseHolder.stale`)."""
    records = _records(store)
    for gen in reversed(_generations(records)):
        data = records.read(_gen_name(gen))
        if data is not None:
            return LeaseHolder.parse(data)
    return None


class StoreLease:
    """The writer lease of one store, held by one job's driver.

    store: a local folder or an 's3://bucket/prefix' URL (the store itself need not exist
        yet: take the lease first, then create the store).
    job_id: who writes (a REST job id, a Ray submission id, a local run id); shown to others.
    heartbeat_s / ttl_s: renewal interval and the age after which a heartbeat counts as stale
        (seconds; None = `lease_settings()`, i.e. the environment or 10 s / 60 s).
    clock: Unix time in seconds (tests pass a fake one).

    Use as `with StoreLease(url, job_id): ...` or `acquire()` ... `release()`; `release` also
    runs when the body raises, and it deletes only this lease's own record.
    """

    def __init__(self, store: str | os.PathLike, job_id: str, *, heartbeat_s: float | None = None,
                 ttl_s: float | None = None, clock: Callable[[], float] = time.time):
        env_hb, env_ttl = lease_settings() if heartbeat_s is None or ttl_s is None else (0.0, 0.0)
        self.heartbeat_s = float(heartbeat_s if heartbeat_s is not None else env_hb)
        self.ttl_s = float(ttl_s if ttl_s is not None else env_ttl)
        if not (self.heartbeat_s > 0 and self.ttl_s > 0):
            raise ValueError(f"lease heartbeat_s and ttl_s must be > 0, got {self.heartbeat_s}, {self.ttl_s}")
        self.store = str(store).rstrip("/") if is_url(store) else str(Path(store).expanduser().resolve())
        self.job_id = str(job_id)
        self.clock = clock
        self.token = uuid.uuid4().hex
        self.generation: int | None = None
        self.acquired_at: float | None = None
        self.took_over: LeaseHolder | None = None  # the stale holder this lease replaced
        self.lost = threading.Event()
        self._records = _records(store)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __repr__(self) -> str:
        return f"StoreLease({self.store!r}, job {self.job_id!r}, generation {self.generation})"

    def __enter__(self) -> "StoreLease":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def _record(self, gen: int, now: float) -> LeaseHolder:
        return LeaseHolder(job_id=self.job_id, host=socket.gethostname(), pid=os.getpid(),
                           boot_id=_boot_id(), token=self.token, generation=gen,
                           acquired_at=self.acquired_at if self.acquired_at is not None else now,
                           heartbeat_at=now, ttl_s=self.ttl_s, heartbeat_s=self.heartbeat_s)

    def _busy(self, holder: LeaseHolder, now: float) -> StoreLeaseError:
        return StoreLeaseError(
            f"is being written by {holder.describe(now)}; wait until that job ends or cancel it "
            f"(a lease whose heartbeat is older than {self.ttl_s:.0f} s is taken over)", path=self.store)

    def acquire(self, heartbeat: bool = True) -> "StoreLease":
        """Take the lease (see the module docstring) and, with `heartbeat`, start renewing it.

        Raises StoreLeaseError naming the live holder (job id, host, pid, since when, last
        heartbeat) and the store; StoreError when the store path is a file.
        """
        if self.generation is not None:
            raise RuntimeError(f"{self!r} is already held")
        for _ in range(_ACQUIRE_TRIES):
            gens = _generations(self._records)
            top = gens[-1] if gens else 0
            now = self.clock()
            data = self._records.read(_gen_name(top)) if top else None
            if top and data is None:
                continue  # released or tidied away between the listing and the read
            holder = LeaseHolder.parse(data) if data is not None else None
            if holder is not None and not holder.stale(now, self.ttl_s):
                raise self._busy(holder, now)
            self.acquired_at = now
            record = self._record(top + 1, now)
            if self._records.create(_gen_name(top + 1), record.to_json(self.store)) and self._verify(top + 1):
                self.generation = top + 1
                self.took_over = holder
                if holder is not None:
                    log.warning("store %s: took over the stale lease of %s", self.store, holder.describe(now))
                for old in gens:
                    self._records.delete(_gen_name(old))
                if heartbeat:
                    self._start_heartbeat()
                return self
            self.acquired_at = None  # another taker won this generation: look again
        raise StoreLeaseError(f"could not take the writer lease after {_ACQUIRE_TRIES} tries "
                              "(other jobs are taking it at the same moment)", path=self.store)

    def _verify(self, gen: int) -> bool:
        """Read-back: the record of `gen` carries this lease's token."""
        data = self._records.read(_gen_name(gen))
        holder = LeaseHolder.parse(data) if data is not None else None
        return holder is not None and holder.token == self.token

    def renew(self) -> bool:
        """Write a fresh heartbeat; False (and `lost` set) when a newer generation exists or
        this lease's record is gone or not its own."""
        if self.generation is None or self.lost.is_set():
            return False
        gens = _generations(self._records)
        if (gens and gens[-1] > self.generation) or not self._verify(self.generation):
            self.lost.set()
            newer = read_lease(self.store)
            who = newer.describe(self.clock()) if newer is not None else "nobody (its record was deleted)"
            log.error("store %s: job %s lost its writer lease; now held by %s", self.store, self.job_id, who)
            return False
        self._records.replace(_gen_name(self.generation), self._record(self.generation, self.clock()).to_json(self.store))
        return True

    def check(self, verify: bool = False) -> None:
        """Raise StoreLeaseError when the lease was lost (the job must stop writing); with
        `verify`, look at the records now (a renewal) instead of trusting the last heartbeat."""
        if verify and self.generation is not None:
            self.renew()
        if self.lost.is_set():
            holder = read_lease(self.store)
            who = holder.describe(self.clock()) if holder is not None else "nobody"
            raise StoreLeaseError(f"job {self.job_id} lost its writer lease (its heartbeat was older than "
                                  f"{self.ttl_s:.0f} s); now held by {who}", path=self.store)

    def _start_heartbeat(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name=f"lease-{self.job_id}", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                if not self.renew():
                    return
            except Exception:  # noqa: BLE001 - a failed renewal is retried next interval
                log.exception("store %s: could not renew the writer lease", self.store)

    def release(self) -> None:
        """Stop renewing and delete this lease's record (only when it is still its own); a
        lease never taken or already released is left alone. Never raises for I/O errors."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=max(5.0, self.heartbeat_s))
            self._thread = None
        gen, self.generation = self.generation, None
        if gen is None:
            return
        try:
            if self._verify(gen):
                self._records.delete(_gen_name(gen))
            if not _generations(self._records):
                self._records.tidy()
        except Exception:  # noqa: BLE001 - the job's own outcome matters more
            log.exception("store %s: could not release the writer lease", self.store)
