"""Tests of multicas.store: idempotent SQLite storage, arrival order, reopen, meta, bad files."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from multicas.errors import ConfigError
from multicas.feedback import FeedbackRecord
from multicas.store import COLUMNS, FeedbackStore


def record(i: int, robot: str = "robot_0", **overrides: object) -> FeedbackRecord:
    fields: dict[str, object] = dict(
        record_id=FeedbackRecord.new_id("run", robot, i // 10, i),
        robot=robot,
        operator="op_paper",
        episode=i // 10,
        step=i,
        action="open" if i % 2 else "cross",
        level=1 + i % 2,
        signal="approve" if i % 2 else "override",
        features={"region": "b1", "size": "small" if i % 3 else "large", "time_of_day": "morning"},
        run="run",
    )
    fields.update(overrides)
    return FeedbackRecord(**fields)  # type: ignore[arg-type]


def test_add_is_idempotent_and_keeps_arrival_order(tmp_path: Path) -> None:
    with FeedbackStore(tmp_path / "f.sqlite") as store:
        records = [record(i) for i in (5, 1, 9, 3)]
        assert store.add(records[0]) is True
        assert store.add(records[0]) is False
        assert store.add_many(records) == 3  # the first one is a duplicate
        assert store.add_many([records[2], records[1]]) == 0
        assert store.add_many([]) == 0
        assert store.count() == len(store) == 4
        assert store.records() == records  # features, ints and strings round-trip exactly
        assert store.records(offset=2) == records[2:]
        assert records[1].record_id in store
        assert "nope" not in store


def test_duplicates_within_one_batch_are_stored_once(tmp_path: Path) -> None:
    with FeedbackStore(tmp_path / "f.sqlite") as store:
        r = record(1)
        assert store.add_many([r, r, record(2), r]) == 2
        assert [x.record_id for x in store.records()] == [r.record_id, record(2).record_id]


def test_reopen_recovers_everything(tmp_path: Path) -> None:
    path = tmp_path / "f.sqlite"
    records = [record(i, robot=f"robot_{i % 3}") for i in range(500)]
    with FeedbackStore(path) as store:
        store.add_many(records[:300])
        store.set_meta("feature_version", "3")
    with FeedbackStore(path) as store:
        assert store.count() == 300
        assert store.add_many(records) == 200
        assert store.get_meta("feature_version") == "3"
    with FeedbackStore(path) as store:
        assert store.records() == records
        assert store.journal_mode() == "wal"


def test_meta_table(tmp_path: Path) -> None:
    with FeedbackStore(tmp_path / "f.sqlite") as store:
        assert store.get_meta("missing") is None
        assert store.get_meta("missing", "d") == "d"
        store.set_meta("a", "1")
        store.set_meta("a", "2")
        assert store.get_meta("a") == "2"
        assert store.meta() == {"a": "2", "store_schema": "1"}
        with pytest.raises(ConfigError, match="must be a string"):
            store.set_meta("a", 2)  # type: ignore[arg-type]


def test_a_non_sqlite_file_is_refused_and_left_untouched(tmp_path: Path) -> None:
    path = tmp_path / "notes.sqlite"
    content = b"these are my precious notes, not a database\n" * 20
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=r"notes\.sqlite: not a SQLite database"):
        FeedbackStore(path)
    assert path.read_bytes() == content
    assert not (tmp_path / "notes.sqlite-wal").exists()


def test_a_corrupt_sqlite_file_is_refused_and_left_untouched(tmp_path: Path) -> None:
    path = tmp_path / "f.sqlite"
    with FeedbackStore(path) as store:
        store.add_many([record(i) for i in range(50)])
    data = bytearray(path.read_bytes())
    data[16:100] = b"\xff" * 84  # damage the header after the magic string (page size etc.)
    path.write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=r"f\.sqlite"):
        FeedbackStore(path)
    assert path.read_bytes() == bytes(data)


def test_another_sqlite_database_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE people (name TEXT)")
    conn.commit()
    conn.close()
    with pytest.raises(ConfigError, match="not a multicas feedback store"):
        FeedbackStore(path)


def test_bad_paths(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        FeedbackStore(tmp_path / "no" / "such" / "dir" / "f.sqlite")
    with pytest.raises(ConfigError, match="not a file"):
        FeedbackStore(tmp_path)


def test_an_empty_file_becomes_a_store(tmp_path: Path) -> None:
    path = tmp_path / "empty.sqlite"
    path.touch()
    with FeedbackStore(path) as store:
        assert store.add(record(1))


def test_memory_store_and_closed_store() -> None:
    store = FeedbackStore(":memory:")
    store.add_many([record(i) for i in range(10)])
    assert store.count() == 10
    store.close()
    store.close()
    with pytest.raises(ConfigError, match="closed"):
        store.count()


def test_record_row_matches_the_columns() -> None:
    r = record(4)
    row = r.to_row()
    assert len(row) == len(COLUMNS)
    assert dict(zip(COLUMNS, row, strict=True))["record_id"] == r.record_id


def test_concurrent_writers_and_readers(tmp_path: Path) -> None:
    with FeedbackStore(tmp_path / "f.sqlite") as store:
        batches = [[record(i, robot=f"robot_{k}") for i in range(200)] for k in range(4)]
        counts: list[int] = []
        threads = [threading.Thread(target=lambda b=b: store.add_many(b)) for b in batches]
        threads.append(threading.Thread(target=lambda: counts.extend(store.count() for _ in range(50))))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert store.count() == 800
        assert counts == sorted(counts)
