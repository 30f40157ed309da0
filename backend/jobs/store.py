"""Persistence of jobs in SQLite (the stdlib ``sqlite3``): a restarted server still lists them.

One table ``jobs``; params and result are JSON text. On open, jobs left ``running`` by a
server that died are marked failed ("server restarted") and jobs still ``queued`` are marked
cancelled: nothing starts moving the robot by itself after a restart.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
import uuid
from pathlib import Path

from backend.jobs.model import Job, JobState
from backend.auth import make_private

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    params TEXT NOT NULL,
    state TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '',
    result TEXT,
    error TEXT,
    operator TEXT,
    recording TEXT,
    created REAL NOT NULL,
    started REAL,
    finished REAL
);
CREATE INDEX IF NOT EXISTS jobs_created ON jobs (created);
"""
_COLUMNS = ("id", "kind", "params", "state", "progress", "message", "result", "error", "operator",
            "recording", "created", "started", "finished")
TERMINAL = (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


class JobStore:
    """Thread-safe access to the jobs table."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        os.close(os.open(path, os.O_RDWR | os.O_CREAT, 0o600))   # owner-only; SQLite gives its -wal and
        make_private(path)                                     # -shm files the database's mode
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)
        self._lock = threading.Lock()
        now = time.time()
        with self._lock:
            self._db.execute("UPDATE jobs SET state=?, error=?, finished=? WHERE state=?",
                             (JobState.FAILED.value, "server restarted while the job ran", now,
                              JobState.RUNNING.value))
            self._db.execute("UPDATE jobs SET state=?, error=?, finished=? WHERE state=?",
                             (JobState.CANCELLED.value, "server restarted before the job ran", now,
                              JobState.QUEUED.value))

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @staticmethod
    def _job(row) -> Job:
        d = dict(zip(_COLUMNS, row))
        d["params"] = json.loads(d["params"])
        d["result"] = None if d["result"] is None else json.loads(d["result"])
        return Job(**d)

    def create(self, kind: str, params: dict, operator: str | None) -> Job:
        job_id = uuid.uuid4().hex[:12]
        now = time.time()
        with self._lock:
            self._db.execute("INSERT INTO jobs (id, kind, params, state, operator, created) VALUES (?,?,?,?,?,?)",
                             (job_id, kind, json.dumps(params), JobState.QUEUED.value, operator, now))
        return self.get(job_id)

    def get(self, job_id: str) -> Job | None:
        with self._lock:
            row = self._db.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE id=?", (job_id,)).fetchone()
        return None if row is None else self._job(row)

    def list(self, state: JobState | None = None, kind: str | None = None, limit: int = 100) -> list[Job]:
        where, args = [], []
        if state is not None:
            where.append("state=?")
            args.append(state.value)
        if kind is not None:
            where.append("kind=?")
            args.append(kind)
        sql = f"SELECT {', '.join(_COLUMNS)} FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY created DESC LIMIT ?"
        with self._lock:
            rows = self._db.execute(sql, (*args, int(limit))).fetchall()
        return [self._job(r) for r in rows]

    def update(self, job_id: str, **fields) -> None:
        if not fields:
            return
        for key in fields:
            if key not in _COLUMNS or key == "id":
                raise KeyError(key)
        values = []
        for key, value in fields.items():
            if key == "result":
                value = None if value is None else json.dumps(value)
            elif key == "state":
                value = JobState(value).value
            values.append(value)
        with self._lock:
            self._db.execute(f"UPDATE jobs SET {', '.join(f'{k}=?' for k in fields)} WHERE id=?",
                             (*values, job_id))
