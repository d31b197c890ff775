"""Callbacks on Zenoh's thread put through CallbackPublisher: every payload arrives, in order, large ones too.

In a launched piece all of Zenoh's tasks share one thread (``PIECE_RUNTIME``), where a plain put of more than
one batch from such a callback never returns (measured: 100 KB and 1 MB puts, neither arrived in 20 s); so the
check runs in a process started with that runtime (the one pytest runs in has Zenoh's default runtime already),
two peers connected to each other (a router in that process would share the thread too).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from multicas.runtime.launch import PIECE_RUNTIME

pytestmark = pytest.mark.zenoh

SCRIPT = r"""
import json, threading, time
import zenoh
from multicas.transport.config import peer_pair
from multicas.transport.direct import DIRECT_PUT_BYTES, CallbackPublisher, on_zenoh_thread

sizes = [100, 1_000_000, 200, 100_000, DIRECT_PUT_BYTES, 300]
got, done = [], threading.Event()
with peer_pair() as (agent, world):
    raw = agent.declare_publisher("t/reply", congestion_control=zenoh.CongestionControl.BLOCK)
    publisher = CallbackPublisher(raw, "test")
    def on_step(sample):
        for k, size in enumerate(sizes[: int(sample.payload.to_bytes())]):
            publisher.put(bytes([k]) * size)
    def on_reply(sample):
        data = sample.payload.to_bytes()
        got.append([len(data), data[0]])
        if len(got) in (1, 1 + len(sizes)):
            done.set()
    sub = agent.declare_subscriber("t/step", on_zenoh_thread(on_step))
    replies = world.declare_subscriber("t/reply", on_reply)
    time.sleep(0.3)
    world.put("t/step", b"1")  # one small reply: put at once, no sender thread
    first = done.wait(10)
    direct = publisher._sender is None
    done.clear()
    world.put("t/step", str(len(sizes)).encode())
    second = done.wait(20)
    publisher.undeclare()
    print(json.dumps({"first": first, "direct": direct, "second": second, "got": got}))
"""


def test_large_and_small_puts_from_a_zenoh_thread_callback_all_arrive_in_order() -> None:
    env = dict(os.environ, ZENOH_RUNTIME=PIECE_RUNTIME)
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["first"]
    assert result["direct"]  # a small payload went out at once, with no sender thread
    assert result["second"], result["got"]
    sizes = [100, 1_000_000, 200, 100_000, 16 * 1024, 300]
    assert result["got"] == [[100, 0]] + [[size, k] for k, size in enumerate(sizes)]
