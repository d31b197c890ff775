"""Tests of multicas.discovery.core: the discovery service without a transport (store, step rule, reply cache)."""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import pytest
from service_helpers import Algorithm, record

from multicas.campus import load_campus
from multicas.discovery.core import ServiceCore
from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, decode_step_reply
from multicas.errors import FeedbackTimeout, TransportError
from multicas.feedback import FeedbackRecord
from multicas.store import FeedbackStore
from multicas.transport.config import wait_until
from multicas.validation import RecordRules


def request(episode: int, expected: int) -> DiscoveryStepRequest:
    return DiscoveryStepRequest(episode=episode, expected_records=expected)


@pytest.fixture
def store() -> FeedbackStore:
    return FeedbackStore(":memory:")


def test_ingest_is_idempotent_by_record_id_and_counts_everything(store: FeedbackStore) -> None:
    core = ServiceCore(store, None)
    records = [record(i) for i in range(5)]
    assert core.ingest(records[:3]) == 3
    assert core.ingest(records) == 2  # the first three are known already
    assert core.ingest_rows([r.to_row() for r in records[:2]], received=4) == 0  # two of four payloads decoded
    assert store.count() == 5
    assert core.stats() == {
        "received": 3 + 5 + 4,
        "stored": 5,
        "duplicates": 3 + 2,
        "bad_records": 0,
        "bad_stored": 0,
        "steps": 0,
        "bad_steps": 0,
        "step_failures": 0,
    }


def test_rows_the_store_refuses_are_counted_bad_and_the_rest_stored(store: FeedbackStore) -> None:
    core = ServiceCore(store, None)
    good = [record(i).to_row() for i in range(3)]
    huge = list(record(3).to_row())
    huge[4] = 2**70  # an episode SQLite cannot hold
    new, refused = core.ingest_checked([good[0], tuple(huge), good[1], good[2]])
    assert new == 3
    assert [i for i, _ in refused] == [1]
    assert "OverflowError" in refused[0][1]
    assert core.stats()["bad_records"] == 1
    assert core.stats()["duplicates"] == 0
    core.count_bad("not JSON")
    assert core.stats()["bad_records"] == 2


def test_a_step_waits_for_the_records_it_expects(store: FeedbackStore) -> None:
    algorithm = Algorithm()
    core = ServiceCore(store, algorithm)
    with pytest.raises(FeedbackTimeout, match=r"discovery step 0: 0 of 3 records stored after 0\.05 s"):
        core.step(request(0, 3), wait_timeout_s=0.05)
    assert algorithm.calls == []
    assert not core.ready(request(0, 3))
    assert core.shortfall(request(0, 3), 1.5) == "discovery step 0: 0 of 3 records stored after 1.5 s"
    threading.Timer(0.05, core.ingest, args=([record(i) for i in range(3)],)).start()
    payload, update = core.step(request(0, 3), wait_timeout_s=5.0)  # woken by the ingest, not by a timeout
    assert update is not None
    assert decode_step_reply(payload) == update
    assert algorithm.calls == [(0, 3)]


def test_each_step_gets_the_records_stored_since_the_previous_one(store: FeedbackStore) -> None:
    seen: list[tuple[int, list[str]]] = []

    def on_step(episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        seen.append((episode, [r.record_id for r in records]))
        return None

    core = ServiceCore(store, on_step)
    records = [record(i) for i in range(6)]
    core.ingest(records[:4])
    payload, update = core.run_step(request(0, 4))
    assert update is None
    assert decode_step_reply(payload) is None
    core.ingest([records[1], *records[4:]])  # a duplicate and two new ones
    core.step(request(1, 6), 1.0)
    core.step(request(2, 6), 1.0)
    assert seen == [(0, [r.record_id for r in records[:4]]), (1, [r.record_id for r in records[4:]]), (2, [])]
    assert core.stats()["steps"] == 3
    assert core.handed == 6


def test_a_retried_step_is_answered_from_the_cache(store: FeedbackStore) -> None:
    algorithm = Algorithm()
    core = ServiceCore(store, algorithm)
    core.ingest([record(0)])
    first = core.run_step(request(0, 1))
    assert core.ready(request(0, 999))  # the cached episode is ready whatever it expects
    assert core.step(request(0, 999), 0.01) == first
    assert algorithm.calls == [(0, 1)]
    assert core.stats()["steps"] == 1
    core.run_step(request(1, 1))
    assert algorithm.calls == [(0, 1), (1, 0)]
    assert core.run_step(request(0, 1)) != first  # only the last step is cached: episode 0 runs again
    assert algorithm.calls[-1] == (0, 0)


def test_an_update_is_kept_in_the_store_and_recovered_by_a_new_core(tmp_path: Path) -> None:
    path = tmp_path / "f.sqlite"
    with FeedbackStore(path) as store:
        core = ServiceCore(store, Algorithm())
        core.ingest([record(i) for i in range(4)])
        _, update = core.run_step(request(0, 4))
        assert update is not None
        assert core.last_update == update
        assert store.get_meta("feature_version") == "1"
        assert FeatureUpdate.from_json(store.get_meta("feature_update") or "") == update
    with FeedbackStore(path) as store:
        again = Algorithm()
        restarted = ServiceCore(store, again)
        assert restarted.last_update == update
        assert restarted.stored == 4
        restarted.run_step(request(1, 4))
        assert again.calls == [(1, 4)]  # a restarted service hands over the whole log on its first step
        resumed = Algorithm()
        ServiceCore(store, resumed, skip_stored=True).run_step(request(1, 4))
        assert resumed.calls == [(1, 0)]  # unless its algorithm holds the stored records already


def test_a_stored_update_that_does_not_decode_is_ignored(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with FeedbackStore(tmp_path / "f.sqlite") as store:
        store.set_meta("feature_update", '{"schema": 1, "type": "feature_update"}')
        core = ServiceCore(store, None)
        assert core.last_update is None
        assert "ignoring the stored feature update" in caplog.text


def test_a_failing_algorithm_is_an_error_reply_and_gets_the_records_again(store: FeedbackStore) -> None:
    calls: list[int] = []

    def flaky(episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        calls.append(len(records))
        if len(calls) == 1:
            raise ValueError("the model exploded")
        return None

    core = ServiceCore(store, flaky)
    core.ingest([record(i) for i in range(3)])
    with pytest.raises(TransportError, match="discovery step 0: on_step failed: ValueError: the model exploded"):
        core.step(request(0, 3), 1.0)
    assert core.stats()["step_failures"] == 1
    assert core.stats()["steps"] == 0
    assert core.handed == 0
    core.step(request(0, 3), 1.0)  # nothing was cached: the retry runs, on the same records
    assert calls == [3, 3]
    assert core.stats()["steps"] == 1


def test_without_an_algorithm_every_step_is_no_update(store: FeedbackStore) -> None:
    core = ServiceCore(store, None)
    core.ingest([record(0)])
    payload, update = core.step(request(4, 1), 1.0)
    assert update is None
    assert json.loads(payload) == {"schema": 1, "type": "no_update", "episode": 4}
    assert core.handed == 0


def test_stored_rows_that_do_not_fit_the_rules_are_skipped(store: FeedbackStore) -> None:
    records = [record(i) for i in range(4)]
    misfit = dataclasses.replace(record(5), features={**records[1].features, "color": "ultraviolet"})
    store.add_many([*records, misfit])  # written by another writer, without the rules
    handed: list[list[FeedbackRecord]] = []
    core = ServiceCore(
        store, lambda e, r: handed.append(r) and None, rules=RecordRules.for_campus(load_campus("small"))
    )
    core.run_step(request(0, 5))
    assert handed == [records]
    assert core.stats()["bad_stored"] == 1
    assert core.handed == 5  # the misfit is not handed over again


def test_cancel_wakes_a_waiting_step_which_says_the_service_is_closing(store: FeedbackStore) -> None:
    core = ServiceCore(store, Algorithm())
    errors: list[Exception] = []

    def wait() -> None:
        try:
            core.step(request(0, 10), wait_timeout_s=30.0)
        except TransportError as err:
            errors.append(err)

    waiter = threading.Thread(target=wait)
    waiter.start()
    assert not core.closing
    core.cancel()
    waiter.join(5.0)
    assert not waiter.is_alive()
    assert core.closing
    assert len(errors) == 1
    assert not isinstance(errors[0], FeedbackTimeout)
    assert str(errors[0]) == "discovery step 0: the service is closing"
    assert core.wait_stored(10, 30.0) is False  # at once


def test_stepping_tells_whether_a_step_runs_and_steps_do_not_overlap(store: FeedbackStore) -> None:
    inside, release = threading.Event(), threading.Event()
    running: list[int] = []

    def slow(episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        running.append(episode)
        inside.set()
        release.wait(5.0)
        running.remove(episode)
        return None

    core = ServiceCore(store, slow)
    assert not core.stepping
    first = threading.Thread(target=core.run_step, args=(request(0, 0),))
    first.start()
    assert inside.wait(5.0)
    assert core.stepping
    second = threading.Thread(target=core.run_step, args=(request(1, 0),))
    second.start()
    assert not wait_until(lambda: len(running) > 1, 0.1)  # the second waits for the first
    release.set()
    first.join(5.0)
    second.join(5.0)
    assert not core.stepping
    assert core.stats()["steps"] == 2
    core.count_bad_step()
    assert core.stats()["bad_steps"] == 1
