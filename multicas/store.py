"""The durable feedback store: every FeedbackRecord of a run in one SQLite file.

Storing is idempotent by ``record_id`` (``INSERT OR IGNORE`` on the primary key), so a record that
arrives twice, or is replayed after a restart, is stored once. Records come back in arrival order
(SQLite's rowid, which an ignored duplicate does not advance). A small ``meta`` table keeps key/value
strings (feature-update versions, the last FeatureUpdate, ...).

Durability: the database runs in WAL mode with ``synchronous=NORMAL``. In WAL mode NORMAL never
corrupts the database; a committed batch survives a crash of the process (it is in the WAL file), and
only an OS crash or power loss can roll back the last few commits. FULL would add an fsync to every
batch commit, which the >= 20,000 records/s target of the discovery service cannot afford on this
hardware, and the feedback of a simulated run can be regenerated from its seed anyway.

Thread safety: one connection guarded by a lock, so the discovery service's writer thread and its
query handler may use the same store.

A file that is not a SQLite database (or not a multicas store) raises
:class:`~multicas.errors.ConfigError` naming it; such a file is never written to.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from multicas.errors import ConfigError
from multicas.feedback import RECORD_COLUMNS, FeedbackRecord

STORE_SCHEMA = "1"
SQLITE_HEADER = b"SQLite format 3\x00"
MEMORY = ":memory:"

COLUMNS = RECORD_COLUMNS
_CREATE = (
    """CREATE TABLE IF NOT EXISTS feedback (
        record_id TEXT PRIMARY KEY,
        run TEXT NOT NULL,
        robot TEXT NOT NULL,
        operator TEXT NOT NULL,
        episode INTEGER NOT NULL,
        step INTEGER NOT NULL,
        action TEXT NOT NULL,
        level INTEGER NOT NULL,
        signal TEXT NOT NULL,
        features TEXT NOT NULL
    )""",
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
)
_INSERT = f"INSERT OR IGNORE INTO feedback ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})"
#: What a single bad row can raise (as opposed to the database failing as a whole).
_ROW_ERRORS = (
    OverflowError,
    UnicodeEncodeError,
    ValueError,
    TypeError,
    sqlite3.IntegrityError,
    sqlite3.InterfaceError,
    sqlite3.ProgrammingError,
)
_SELECT = f"SELECT {', '.join(COLUMNS)} FROM feedback ORDER BY rowid"


class FeedbackStore:
    """SQLite-backed, idempotent store of FeedbackRecords (see the module docstring).

    Args:
        path: the database file (created if missing; its folder must exist), or ``":memory:"``.

    Raises:
        ConfigError: the folder does not exist, the file is not a SQLite database, or it is a SQLite
            database that is not a multicas feedback store. The file is left untouched.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self._lock = threading.Lock()
        self._closed = False
        if self.path != MEMORY:
            self._check_file(Path(self.path))
        try:
            self._conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        except sqlite3.Error as err:
            raise ConfigError(f"{self.path}: cannot open the feedback store: {err}") from err
        try:
            self._setup()
        except sqlite3.DatabaseError as err:
            self._conn.close()
            raise ConfigError(f"{self.path}: not a usable SQLite feedback store: {err}") from err

    @staticmethod
    def _check_file(path: Path) -> None:
        if path.exists():
            if not path.is_file():
                raise ConfigError(f"{path}: the feedback store path is not a file")
            with path.open("rb") as fh:
                header = fh.read(len(SQLITE_HEADER))
            if header and header != SQLITE_HEADER:
                raise ConfigError(f"{path}: not a SQLite database (refusing to overwrite it)")
        elif not path.parent.is_dir():
            raise ConfigError(f"{path}: folder {path.parent} does not exist")
        else:  # created private: the records (and SQLite's -wal/-shm files, which copy its mode) are the run's
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            except FileExistsError:
                pass
            except OSError as err:
                raise ConfigError(f"{path}: cannot create the feedback store: {err.strerror}") from err

    def _setup(self) -> None:
        conn = self._conn
        # Read before writing anything: a damaged header fails here, with the file unchanged.
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if tables and not {"feedback", "meta"} <= tables:
            raise ConfigError(
                f"{self.path}: a SQLite database but not a multicas feedback store "
                f"(tables: {', '.join(sorted(tables))})"
            )
        if "feedback" in tables:
            columns = tuple(r[1] for r in conn.execute("PRAGMA table_info(feedback)"))
            if columns != COLUMNS:
                raise ConfigError(f"{self.path}: feedback table has columns {columns}, expected {COLUMNS}")
        if self.path != MEMORY:
            conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        with self._transaction():
            for statement in _CREATE:
                conn.execute(statement)
            conn.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('store_schema', ?)", (STORE_SCHEMA,))
        schema = self.get_meta("store_schema")
        if schema != STORE_SCHEMA:
            raise ConfigError(f"{self.path}: store schema {schema!r} is not supported (expected {STORE_SCHEMA})")

    def _transaction(self) -> _Transaction:
        return _Transaction(self._conn)

    def _check_open(self) -> None:
        if self._closed:
            raise ConfigError(f"{self.path}: the feedback store is closed")

    def add(self, record: FeedbackRecord) -> bool:
        """Store one record; returns False if a record with its id is already stored."""
        return self.add_many([record]) == 1

    def add_many(self, records: Iterable[FeedbackRecord]) -> int:
        """Store many records in one transaction; returns how many were new."""
        return self.add_rows([r.to_row() for r in records])

    def add_rows(self, rows: Sequence[tuple[object, ...]]) -> int:
        """Store pre-built rows (in :data:`COLUMNS` order, features as JSON) in one transaction.

        The fast path of the discovery service's writer; rows must come from :meth:`FeedbackRecord.to_row` or be
        exactly what it would produce for a valid record. Returns how many were new.
        """
        return self.add_rows_checked(rows)[0]

    def add_rows_checked(self, rows: Sequence[tuple[object, ...]]) -> tuple[int, list[tuple[int, str]]]:
        """Like :meth:`add_rows`, but a row SQLite cannot hold is skipped instead of failing the batch.

        A batch is one transaction; if one of its rows is refused (an integer beyond 64 bits, text that is
        not UTF-8, a wrong column count) the batch is stored row by row in one transaction and the refused
        rows are left out. Errors of the database itself (disk full, read-only file, closed store) are
        raised with nothing stored, so that the caller can retry the batch.

        Returns:
            (how many rows were new, [(index of a refused row, reason)]).
        """
        if not rows:
            return 0, []
        with self._lock:
            self._check_open()
            before = self._conn.total_changes
            try:
                with self._transaction():
                    self._conn.executemany(_INSERT, rows)
                return self._conn.total_changes - before, []
            except _ROW_ERRORS:
                before = self._conn.total_changes
            refused: list[tuple[int, str]] = []
            with self._transaction():
                for i, row in enumerate(rows):
                    try:
                        self._conn.execute(_INSERT, row)
                    except _ROW_ERRORS as err:
                        refused.append((i, f"{type(err).__name__}: {err}"))
            return self._conn.total_changes - before, refused

    def rollback_from(self, episode: int) -> int:
        """Delete every record of ``episode`` or later (a resumed run redoes them); returns how many."""
        with self._lock:
            self._check_open()
            before = self._conn.total_changes
            with self._transaction():
                self._conn.execute("DELETE FROM feedback WHERE episode >= ?", (int(episode),))
            return self._conn.total_changes - before

    def count(self) -> int:
        """Number of stored records."""
        with self._lock:
            self._check_open()
            return int(self._conn.execute("SELECT COUNT(*) FROM feedback").fetchone()[0])

    def __len__(self) -> int:
        return self.count()

    def __contains__(self, record_id: object) -> bool:
        with self._lock:
            self._check_open()
            row = self._conn.execute("SELECT 1 FROM feedback WHERE record_id = ?", (str(record_id),)).fetchone()
        return row is not None

    def rows(self, offset: int = 0) -> list[tuple[Any, ...]]:
        """Stored rows (:data:`COLUMNS`, features as JSON text) in arrival order, skipping the first ``offset``."""
        with self._lock:
            self._check_open()
            return [tuple(r) for r in self._conn.execute(f"{_SELECT} LIMIT -1 OFFSET ?", (int(offset),)).fetchall()]

    def records(self, offset: int = 0) -> list[FeedbackRecord]:
        """Stored records in arrival order, skipping the first ``offset`` (for incremental reads)."""
        with self._lock:
            self._check_open()
            rows = self._conn.execute(f"{_SELECT} LIMIT -1 OFFSET ?", (int(offset),)).fetchall()
        return [
            FeedbackRecord(
                record_id=rid,
                run=run,
                robot=robot,
                operator=op,
                episode=ep,
                step=step,
                action=action,
                level=level,
                signal=signal,
                features=json.loads(features),
            )
            for rid, run, robot, op, ep, step, action, level, signal, features in rows
        ]

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        """The meta value stored under ``key`` (or ``default``)."""
        with self._lock:
            self._check_open()
            row = self._conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else str(row[0])

    def set_meta(self, key: str, value: str) -> None:
        """Store ``value`` under ``key`` (replacing any previous value)."""
        if not isinstance(value, str):
            raise ConfigError(f"meta value for {key!r} must be a string, got {type(value).__name__}")
        with self._lock:
            self._check_open()
            with self._transaction():
                self._conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    def meta(self) -> dict[str, str]:
        """Every meta key and value."""
        with self._lock:
            self._check_open()
            return dict(self._conn.execute("SELECT key, value FROM meta ORDER BY key").fetchall())

    def journal_mode(self) -> str:
        """SQLite's journal mode ("wal" for a file, "memory" for ``:memory:``)."""
        with self._lock:
            self._check_open()
            return str(self._conn.execute("PRAGMA journal_mode").fetchone()[0])

    def close(self) -> None:
        """Close the database (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._conn.close()

    def __enter__(self) -> FeedbackStore:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FeedbackStore({self.path!r})"


class _Transaction:
    """BEGIN ... COMMIT, or ROLLBACK on error (the connection runs in autocommit mode otherwise)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self._conn = conn

    def __enter__(self) -> None:
        self._conn.execute("BEGIN")

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self._conn.execute("COMMIT")
        else:
            self._conn.execute("ROLLBACK")
