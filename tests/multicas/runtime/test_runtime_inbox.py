"""The world's inbox: woken once a round is complete, never losing or reordering an event, never hanging."""

from __future__ import annotations

import threading
import time

from multicas.runtime.inbox import Inbox


def waiting_consumer(
    inbox: Inbox[str], timeout_s: float = 5.0
) -> tuple[threading.Thread, list[tuple[str | None, float]]]:
    """A thread blocked in ``get``; what it got and when (perf_counter) lands in the list."""
    got: list[tuple[str | None, float]] = []

    def consume() -> None:
        got.append((inbox.get(time.monotonic() + timeout_s), time.perf_counter()))

    thread = threading.Thread(target=consume)
    thread.start()
    time.sleep(0.05)  # it is waiting now
    return thread, got


def test_a_reply_the_round_still_waits_beyond_does_not_wake_the_consumer_and_the_last_one_does() -> None:
    inbox: Inbox[str] = Inbox()
    inbox.expect(7, ["a", "b", "c"])
    thread, got = waiting_consumer(inbox)
    inbox.put("reply a", (7, "a"))
    inbox.put("reply b", (7, "b"))
    time.sleep(0.3)
    assert got == []  # two of three: still asleep
    sent = time.perf_counter()
    inbox.put("reply c", (7, "c"))
    thread.join(2.0)
    assert got[0][0] == "reply a"  # the oldest first
    assert got[0][1] - sent < 0.2
    assert [inbox.get(time.monotonic()) for _ in range(3)] == ["reply b", "reply c", None]


def test_anything_else_wakes_the_consumer_at_once() -> None:
    inbox: Inbox[str] = Inbox()
    inbox.expect(7, ["a", "b"])
    for event, reply_of in (("left b", None), ("stale reply a", (6, "a")), ("reply of a stranger", (7, "z"))):
        thread, got = waiting_consumer(inbox)
        sent = time.perf_counter()
        inbox.put(event, reply_of)
        thread.join(2.0)
        assert got[0][0] == event
        assert got[0][1] - sent < 0.2


def test_a_process_forgotten_mid_round_does_not_hold_back_the_others_last_reply() -> None:
    inbox: Inbox[str] = Inbox()
    inbox.expect(3, ["a", "b"])
    inbox.forget("b")  # b left before answering
    thread, got = waiting_consumer(inbox)
    inbox.put("reply a", (3, "a"))
    thread.join(2.0)
    assert got
    assert got[0][0] == "reply a"


def test_after_the_round_every_event_wakes_and_an_empty_inbox_returns_none_at_the_deadline() -> None:
    inbox: Inbox[str] = Inbox()
    inbox.expect(1, ["a", "b"])
    inbox.done()
    thread, got = waiting_consumer(inbox)
    inbox.put("late reply a", (1, "a"))
    thread.join(2.0)
    assert got
    assert got[0][0] == "late reply a"
    begun = time.monotonic()
    assert inbox.get(begun + 0.1) is None
    assert 0.09 <= time.monotonic() - begun < 1.0


def test_events_left_unwoken_are_still_delivered_at_the_deadline() -> None:
    inbox: Inbox[str] = Inbox()
    inbox.expect(2, ["a", "b"])
    begun = time.perf_counter()
    thread, got = waiting_consumer(inbox, timeout_s=0.3)
    inbox.put("reply a", (2, "a"))  # b never answers: nothing wakes the consumer before its deadline
    thread.join(2.0)
    assert got
    assert got[0][0] == "reply a"
    assert 0.25 <= got[0][1] - begun < 1.5
