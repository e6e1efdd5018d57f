"""The calibration registry: an embedded SQLite database (the standard library's `sqlite3`) of every
calibration a fleet run made: serial, calibration id (`gyroid.fleet.calibration_id`), time, gyroid version,
verdict, and the paths of its documents.

Every write is one transaction, so a crash leaves the registry as it was before or after it. The database
runs in write-ahead-log mode with a busy timeout, so two fleet runs writing at once queue rather than fail or
corrupt it. Like `gyroid.io`, this module does file access; nothing else touches the database.
"""

from __future__ import annotations

import json
import sqlite3
from datetime import datetime, timezone
from pathlib import Path

from .errors import InputError

SCHEMA = """
CREATE TABLE IF NOT EXISTS calibrations (
    calibration_id TEXT PRIMARY KEY,
    serial TEXT NOT NULL,
    time_utc TEXT NOT NULL,
    version TEXT NOT NULL,
    verdict TEXT NOT NULL,
    reason TEXT,
    fleet_dir TEXT NOT NULL,
    paths TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS calibrations_by_serial ON calibrations (serial, time_utc);
"""

COLUMNS = ("calibration_id", "serial", "time_utc", "version", "verdict", "reason", "fleet_dir", "paths")

BUSY_TIMEOUT_S = 60.0
"""How long a writer waits for another one (a second fleet run) before giving up."""


class Registry:
    """The registry at `path` (created on first use): ``with Registry(p) as reg: reg.record(...)``."""

    def __init__(self, path, create: bool = True):
        self.path = Path(path)
        if not create and not self.path.exists():
            raise InputError(self.path, None, "no registry here (a fleet run creates it: gyroid fleet run)")
        import time

        deadline = time.monotonic() + BUSY_TIMEOUT_S
        while True:
            self.db = None
            try:
                self.db = sqlite3.connect(str(self.path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
                # switching to WAL takes a lock that the busy handler does not wait for: retried below
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.execute("PRAGMA synchronous=NORMAL")
                self.db.executescript("BEGIN IMMEDIATE;" + SCHEMA + "COMMIT;")
                break
            except sqlite3.OperationalError as err:
                if self.db is not None:
                    self.db.close()
                if "locked" not in str(err) and "busy" not in str(err) or time.monotonic() > deadline:
                    raise InputError(self.path, None, f"cannot open the registry ({err})") from None
                time.sleep(0.05)
            except sqlite3.DatabaseError as err:
                raise InputError(self.path, None, f"not a gyroid registry ({err})") from None

    def __enter__(self) -> "Registry":
        return self

    def __exit__(self, *exc) -> None:
        self.db.close()

    def record(self, calibration_id: str, serial: str, version: str, verdict: str, reason: str | None,
               fleet_dir, paths: dict) -> None:
        """One calibration, in one transaction (a re-run of the same id replaces its row)."""
        row = (calibration_id, serial, datetime.now(timezone.utc).isoformat(timespec="seconds"), version, verdict,
               reason, str(fleet_dir), json.dumps(paths, sort_keys=True))
        self.db.execute("BEGIN IMMEDIATE")
        try:
            self.db.execute(f"INSERT OR REPLACE INTO calibrations ({', '.join(COLUMNS)}) VALUES "
                            f"({', '.join('?' * len(COLUMNS))})", row)
            self.db.execute("COMMIT")
        except BaseException:
            self.db.execute("ROLLBACK")
            raise

    def get(self, calibration_id: str) -> dict | None:
        cur = self.db.execute(f"SELECT {', '.join(COLUMNS)} FROM calibrations WHERE calibration_id = ?",
                              (calibration_id,))
        row = cur.fetchone()
        return self._dict(row) if row else None

    def latest(self, serial: str) -> dict | None:
        """The most recent calibration of `serial` (None if it has none)."""
        cur = self.db.execute(f"SELECT {', '.join(COLUMNS)} FROM calibrations WHERE serial = ? "
                              "ORDER BY time_utc DESC, rowid DESC LIMIT 1", (serial,))
        row = cur.fetchone()
        return self._dict(row) if row else None

    def list(self, version: str | None = None, verdict: str | None = None) -> list[dict]:
        """Every calibration, oldest first, optionally of one gyroid version and/or verdict."""
        where, args = [], []
        if version is not None:
            where.append("version = ?")
            args.append(version)
        if verdict is not None:
            where.append("verdict = ?")
            args.append(verdict)
        sql = f"SELECT {', '.join(COLUMNS)} FROM calibrations" + (" WHERE " + " AND ".join(where) if where else "") \
            + " ORDER BY time_utc, rowid"
        return [self._dict(r) for r in self.db.execute(sql, args)]

    def count(self) -> int:
        return int(self.db.execute("SELECT COUNT(*) FROM calibrations").fetchone()[0])

    @staticmethod
    def _dict(row) -> dict:
        d = dict(zip(COLUMNS, row))
        d["paths"] = json.loads(d["paths"])
        return d


def export_parquet(rows: list[dict], path) -> None:
    """The registry rows as a Parquet table (paths as a JSON string column), written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .io import staged_file

    table = pa.table({c: [json.dumps(r[c], sort_keys=True) if c == "paths" else r[c] for r in rows] for c in COLUMNS},
                     schema=pa.schema([pa.field(c, pa.string()) for c in COLUMNS]))
    with staged_file(path) as tmp:
        pq.write_table(table, str(tmp))
