"""Persistent job table of the REST trigger (one SQLite file), so a restart loses no job.

Owns job records and their state transitions: queued -> running -> done | failed | cancelled
(a queued job may go straight to cancelled). A running job's `phase` is 'starting' from its
claim until its first task finishes (scene import, Ray workers and kernels starting up), then
'running'. A job is failed only for its own errors: a run
cut short by a server restart goes back to the queue without cost, and one cut short by its
worker dying (or its Ray failing) is counted in `interruptions`, bounded so that a job that
kills every worker it gets still ends. `attempts` counts runs started (for the record). It knows nothing about HTTP or Ray; the
executor in `service/server/executor.py` claims queued jobs and records what its workers report. All
access goes through one connection guarded by a lock (the server is one process); WAL mode
keeps a crash from corrupting the file.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Any

FINAL_STATES = ("done", "failed", "cancelled")
STATES = ("queued", "running") + FINAL_STATES
# States a job is shown in (REST job JSON): a running row is 'cancelling' once a cancel is
# requested, else 'starting' in its starting phase, else 'running'.
PUBLIC_STATES = ("queued", "starting", "running", "cancelling") + FINAL_STATES

_STATE_WHERE = {
    "starting": "state='running' AND cancel_requested=0 AND phase='starting'",
    "running": "state='running' AND cancel_requested=0 AND (phase IS NULL OR phase!='starting')",
    "cancelling": "state='running' AND cancel_requested=1",
}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT UNIQUE NOT NULL,
    name TEXT NOT NULL,
    state TEXT NOT NULL,
    store TEXT NOT NULL,
    spec_json TEXT NOT NULL,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    interruptions INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    summary_json TEXT,
    progress_json TEXT NOT NULL DEFAULT '{}',
    note TEXT,
    phase TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
"""

_JSON_FIELDS = {"summary_json": "summary", "progress_json": "progress", "spec_json": "spec"}


def shown_state(job: dict) -> str:
    """The state a job row is shown in (one of PUBLIC_STATES); `JobsDB.list(state=...)`
    selects by the same rule."""
    if job["state"] == "running" and job.get("cancel_requested"):
        return "cancelling"
    if job["state"] == "running" and job.get("phase") == "starting":
        return "starting"  # claimed; scene import, Ray workers, kernels: no task done yet
    return job["state"]


def new_job_id() -> str:
    return "j" + uuid.uuid4().hex[:15]


class JobsDB:
    """The job table. Every method is atomic; rows come back as plain dicts."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._conn.row_factory = sqlite3.Row
        with self._lock:
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=NORMAL")
            self._conn.executescript(_SCHEMA)
            cols = {r[1] for r in self._conn.execute("PRAGMA table_info(jobs)").fetchall()}
            if "interruptions" not in cols:  # a table written by an older server
                self._conn.execute(
                    "ALTER TABLE jobs ADD COLUMN interruptions INTEGER NOT NULL DEFAULT 0")
            if "phase" not in cols:  # a table written by an older server
                self._conn.execute("ALTER TABLE jobs ADD COLUMN phase TEXT")

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _row(r: sqlite3.Row | None) -> dict | None:
        if r is None:
            return None
        d = dict(r)
        for col, key in _JSON_FIELDS.items():
            raw = d.pop(col, None)
            d[key] = json.loads(raw) if raw else ({} if key == "progress" else None)
        d["cancel_requested"] = bool(d["cancel_requested"])
        return d

    def _exec(self, sql: str, args: tuple = ()) -> sqlite3.Cursor:
        return self._conn.execute(sql, args)

    # ------------------------------------------------------------------ API
    def add(self, job_id: str, name: str, store: str, spec_json: str) -> dict:
        with self._lock:
            self._exec(
                "INSERT INTO jobs (id, name, state, store, spec_json, created_at) VALUES (?,?,?,?,?,?)",
                (job_id, name, "queued", store, spec_json, time.time()),
            )
            return self._row(self._exec("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone())

    def get(self, job_id: str) -> dict | None:
        with self._lock:
            return self._row(self._exec("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone())

    def list(self, state: str | None = None, limit: int = 100, offset: int = 0) -> tuple[list[dict], int]:
        """Jobs newest first (without their spec), and the total count.

        state: one of PUBLIC_STATES, matching exactly the jobs shown in that state ('running'
        leaves out the starting and cancelling ones); None for all jobs.
        """
        if state is not None and state not in PUBLIC_STATES:
            raise ValueError(f"unknown state {state!r} (one of {', '.join(PUBLIC_STATES)})")
        where, args = "", ()
        if state in _STATE_WHERE:
            where = f"WHERE {_STATE_WHERE[state]}"
        elif state:
            where, args = "WHERE state=?", (state,)
        cols = ("seq, id, name, state, store, created_at, started_at, finished_at, attempts, "
                "interruptions, cancel_requested, error, note, progress_json, phase")
        with self._lock:
            rows = self._exec(
                f"SELECT {cols} FROM jobs {where} ORDER BY seq DESC LIMIT ? OFFSET ?",
                args + (int(limit), int(offset)),
            ).fetchall()
            total = self._exec(f"SELECT COUNT(*) FROM jobs {where}", args).fetchone()[0]
        return [self._row(r) for r in rows], int(total)

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._exec("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()
        return {r[0]: int(r[1]) for r in rows}

    def active_on_store(self, store: str) -> bool:
        """Whether a queued, running or cancelling job writes to `store`."""
        with self._lock:
            row = self._exec(
                "SELECT 1 FROM jobs WHERE store=? AND state IN ('queued', 'running', 'cancelling') LIMIT 1",
                (store,),
            ).fetchone()
        return row is not None

    def claim_next(self, busy_stores: set[str]) -> dict | None:
        """Mark the oldest queued job whose store is not busy as running and return it."""
        with self._lock:
            rows = self._exec(
                "SELECT id, store FROM jobs WHERE state='queued' ORDER BY seq LIMIT 200"
            ).fetchall()
            for r in rows:
                if r["store"] in busy_stores:
                    continue
                cur = self._exec(
                    "UPDATE jobs SET state='running', phase='starting', started_at=?, "
                    "attempts=attempts+1, progress_json='{}' WHERE id=? AND state='queued'",
                    (time.time(), r["id"]),
                )
                if cur.rowcount == 1:
                    return self._row(self._exec("SELECT * FROM jobs WHERE id=?", (r["id"],)).fetchone())
            return None

    def set_progress(self, job_id: str, group: str, done: int, total: int) -> None:
        with self._lock:
            r = self._exec("SELECT progress_json FROM jobs WHERE id=?", (job_id,)).fetchone()
            if r is None:
                return
            prog = json.loads(r[0] or "{}")
            prog[group] = {"done": int(done), "total": int(total)}
            self._exec("UPDATE jobs SET progress_json=?, phase='running' WHERE id=?",
                       (json.dumps(prog), job_id))

    def set_plan(self, job_id: str, counts: dict[str, int], skipped: dict[str, int]) -> None:
        """Progress of a job whose task graph is planned but none of whose tasks has finished
        yet: every group with its complete (skipped) tasks as done; the phase stays."""
        prog = {str(g): {"done": int(skipped.get(g, 0)), "total": int(n)} for g, n in counts.items()}
        with self._lock:
            self._exec("UPDATE jobs SET progress_json=? WHERE id=? AND state='running'",
                       (json.dumps(prog), job_id))

    def finish(self, job_id: str, state: str, *, summary: dict | None = None, error: str | None = None) -> None:
        """Record the end of a running job (a job re-queued meanwhile is left alone)."""
        if state not in FINAL_STATES:
            raise ValueError(f"not a final state: {state}")
        with self._lock:
            self._exec(
                "UPDATE jobs SET state=?, finished_at=?, summary_json=?, error=? WHERE id=? "
                "AND state='running'",
                (state, time.time(), json.dumps(summary) if summary is not None else None, error, job_id),
            )

    def requeue(self, job_id: str, note: str, *, interrupted: bool = False) -> None:
        """Put a running job back in the queue (its store keeps what was computed).

        interrupted: its worker died or its Ray failed during the run (counted in
        `interruptions`); False for a server shutdown, which costs the job nothing.
        """
        with self._lock:
            self._exec(
                "UPDATE jobs SET state='queued', phase=NULL, note=?, started_at=NULL, "
                "interruptions=interruptions+? WHERE id=? AND state='running'",
                (note, 1 if interrupted else 0, job_id),
            )

    def request_cancel(self, job_id: str) -> str | None:
        """Cancel a job: a queued one is cancelled at once; a running one is flagged.

        Returns the job's state after the call ('cancelled', 'running' (flagged), or the final
        state it already had), or None when there is no such job.
        """
        with self._lock:
            now = time.time()
            cur = self._exec(
                "UPDATE jobs SET state='cancelled', cancel_requested=1, finished_at=? "
                "WHERE id=? AND state='queued'",
                (now, job_id),
            )
            if cur.rowcount == 0:
                self._exec("UPDATE jobs SET cancel_requested=1 WHERE id=? AND state='running'", (job_id,))
            r = self._exec("SELECT state FROM jobs WHERE id=?", (job_id,)).fetchone()
            return None if r is None else str(r[0])

    def recover(self) -> dict[str, int]:
        """After a server restart: jobs left 'running' are re-queued (resumable through their
        store; the restart is not the job's fault, so it costs no interruption); those with a
        cancel request become cancelled."""
        out = {"requeued": 0, "cancelled": 0}
        with self._lock:
            rows = self._exec("SELECT id, cancel_requested FROM jobs WHERE state='running'").fetchall()
            now = time.time()
            for r in rows:
                if r["cancel_requested"]:
                    self._exec("UPDATE jobs SET state='cancelled', finished_at=?, error=? WHERE id=?",
                               (now, "cancelled (the server stopped during the run)", r["id"]))
                    out["cancelled"] += 1
                else:
                    self._exec(
                        "UPDATE jobs SET state='queued', phase=NULL, started_at=NULL, note=? "
                        "WHERE id=?",
                        ("re-queued after a server restart; completed work in the store is reused",
                         r["id"]),
                    )
                    out["requeued"] += 1
        return out

    def row_field(self, job_id: str, field: str) -> Any:
        if field not in ("state", "cancel_requested", "attempts", "interruptions", "store", "name"):
            raise ValueError(f"unknown field {field}")
        with self._lock:
            r = self._exec(f"SELECT {field} FROM jobs WHERE id=?", (job_id,)).fetchone()  # noqa: S608
        return None if r is None else r[0]
