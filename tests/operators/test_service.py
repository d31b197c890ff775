"""Tests of operators.service over real Zenoh sessions on 127.0.0.1 (scouting off, free ports).

One pair of peer sessions serves the whole module; each test uses its own run id, so keys never clash.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from multicas.campus import Campus
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.transport import ZenohBackend, free_port, keys, loopback_endpoint, open_session, peer_pair
from multicas.transport.config import TransportConfig
from multicas.transport.process import ServiceProcess
from multicas.transport.security import load_credentials
from operators.authority import InProcessBackend, PoolAuthority
from operators.pool import OperatorPool, load_pool
from operators.service import OperatorService, main

pytestmark = pytest.mark.zenoh

_runs = itertools.count()
FEATURES = {
    "region": "b1",
    "mechanism": "push",
    "size": "small",
    "color": "red",
    "state": "closed",
    "time_of_day": "morning",
}


@pytest.fixture(scope="module")
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    with peer_pair() as sessions:
        yield sessions


@pytest.fixture
def run() -> str:
    return f"svc{next(_runs)}"


@pytest.fixture(scope="module")
def pool(reference_campus: Campus) -> OperatorPool:
    return load_pool("default", reference_campus)


def query(
    run: str, robot: int = 0, episode: int = 0, step: int = 0, level: int = 1, action: str = "open"
) -> FeedbackQuery:
    return FeedbackQuery(
        run=run,
        robot=f"robot_{robot}",
        robot_index=robot,
        episode=episode,
        step=step,
        action=action,
        level=level,
        features=FEATURES,
    )


def raw_get(session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float = 2.0) -> list[zenoh.Reply]:
    return list(session.get(key, payload=payload, timeout=timeout_s))


def test_round_trip_one_key_per_operator_and_prompt_replies(pair, run, pool) -> None:
    server, client = pair
    with OperatorService(server, pool, run=run, seed=5) as service, ZenohBackend(client, run, timeout_s=2.0) as backend:
        assert backend.wait_alive(pool.ids, 5.0)
        reference = InProcessBackend(pool, seed=5)
        for op in pool.ids:
            q = query(run, step=3, level=2)
            start = time.monotonic()
            answer = backend.ask(op, q)
            elapsed = time.monotonic() - start
            assert elapsed < 0.5  # the query is dropped at once, not held until the 2 s timeout
            assert answer == reference.ask(op, q)
            assert answer.operator == op
        # A wildcard get reaches every operator, each on its own key, with one reply each.
        replies = raw_get(client, keys.operators_feedback_all(run), query(run, level=0).to_json())
        assert sorted(FeedbackAnswer.from_json(r.ok.payload.to_bytes()).operator for r in replies) == sorted(pool.ids)
        assert sorted(str(r.ok.key_expr) for r in replies) == sorted(keys.operator_feedback(run, op) for op in pool.ids)
        assert service.good == 3 + 3
        assert service.bad == 0


def test_garbage_payloads_get_error_replies_and_the_service_keeps_serving(pair, run, pool) -> None:
    server, client = pair
    rng = np.random.default_rng(0)
    good = json.loads(query(run).to_json())
    garbage: dict[str, bytes | None] = {
        "random bytes": rng.bytes(200),
        "empty": None,
        "not an object": b"[1, 2, 3]",
        "wrong schema": json.dumps({**good, "schema": 99}).encode(),
        "wrong type": json.dumps({**good, "type": "feedback_answer"}).encode(),
        "wrong field type": json.dumps({**good, "step": "three"}).encode(),
        "bool as int": json.dumps({**good, "episode": True}).encode(),
        "missing field": json.dumps({k: v for k, v in good.items() if k != "action"}).encode(),
        "bad level": json.dumps({**good, "level": 3}).encode(),
        "negative step": json.dumps({**good, "step": -1}).encode(),
        "features not strings": json.dumps({**good, "features": {"size": 3}}).encode(),
        "other run": json.dumps({**good, "run": "elsewhere"}).encode(),
        "1 MB": b"{" + b" " * 1_000_000 + b"}",
    }
    key = keys.operator_feedback(run, "op_paper")
    with OperatorService(server, pool, run=run, seed=0) as service, ZenohBackend(client, run) as backend:
        assert backend.wait_alive(["op_paper"], 5.0)
        for name, payload in garbage.items():
            replies = raw_get(client, key, payload)
            assert len(replies) == 1, name
            assert replies[0].err is not None, name
            reason = replies[0].err.payload.to_string()
            assert reason.startswith("feedback_query:"), (name, reason)
            assert "\n" not in reason
        assert service.bad == len(garbage)
        assert service.stats()["op_paper"] == {"good": 0, "bad": len(garbage)}
        answer = backend.ask("op_paper", query(run))
        assert answer.status == "ok"
        assert answer.signal == "approve"
        assert service.good == 1


def test_client_maps_error_replies_and_times_out_instead_of_hanging(pair, run, pool) -> None:
    server, client = pair
    held: list[zenoh.Query] = []
    # A broken "operator" that never answers (keeps every query), and one that replies garbage.
    silent = server.declare_queryable(keys.operator_feedback(run, "op_silent"), held.append)
    rude = server.declare_queryable(
        keys.operator_feedback(run, "op_rude"), lambda q: (q.reply(q.key_expr, b"nonsense"), q.drop())
    )
    tokens = [server.liveliness().declare_token(keys.operator_alive(run, op)) for op in ("op_silent", "op_rude")]
    try:
        backend = ZenohBackend(client, run, timeout_s=0.3)
        assert backend.wait_alive(["op_silent", "op_rude"], 5.0)
        start = time.monotonic()
        answer = backend.ask("op_silent", query(run))
        elapsed = time.monotonic() - start
        assert answer.status == "timeout"
        assert answer.operator == "op_silent"
        assert 0.25 < elapsed < 1.5
        rude_answer = backend.ask("op_rude", query(run))
        assert rude_answer.status == "error"
        assert "not JSON" in rude_answer.reason
        nobody = backend.ask("op_nobody", query(run))
        assert nobody.status == "timeout"
        assert "no reply" in nobody.reason
        backend.close()
    finally:
        for token in tokens:
            token.undeclare()
        silent.undeclare()
        rude.undeclare()
        for q in held:
            q.drop()


def test_an_operator_that_leaves_is_no_longer_assigned(pair, run, pool) -> None:
    server, client = pair
    with OperatorService(server, pool, run=run, seed=1) as service, ZenohBackend(client, run, timeout_s=1.0) as backend:
        assert backend.wait_alive(pool.ids, 5.0)
        authority = PoolAuthority(pool, seed=1, backend=backend)
        before = [authority.request(query(run, step=t)).operator for t in range(3)]
        assert before == list(pool.ids)
        service.remove("op_paper")
        assert backend.wait_gone(["op_paper"], 5.0)
        assert service.serving == ["op_cautious", "op_daytime"]
        start = time.monotonic()
        after = [authority.request(query(run, step=t)) for t in range(10, 16)]
        assert time.monotonic() - start < 1.0  # nobody waits for the departed operator
        assert {a.operator for a in after} == {"op_cautious", "op_daytime"}
        assert all(a.status == "ok" for a in after)
        # Asking the departed operator directly returns at once with no approval.
        gone = backend.ask("op_paper", query(run))
        assert gone.status == "timeout"


@pytest.mark.parametrize("policy", ["round_robin", "least_busy", "fixed"])
def test_zenoh_and_in_process_backends_give_identical_answers(pair, run, pool, policy) -> None:
    server, client = pair
    rng = np.random.default_rng(42)
    queries = [
        query(
            run,
            robot=int(rng.integers(4)),
            episode=e,
            step=t,
            level=int(rng.integers(3)),
            action=str(rng.choice(["open", "cross"])),
        )
        for e in range(2)
        for t in range(40)
    ]
    with OperatorService(server, pool, run=run, seed=11), ZenohBackend(client, run, timeout_s=2.0) as backend:
        assert backend.wait_alive(pool.ids, 5.0)
        over_zenoh = PoolAuthority(pool, seed=11, backend=backend, policy=policy)
        in_process = PoolAuthority(pool, seed=11, policy=policy)
        zenoh_answers = [over_zenoh.request(q) for q in queries]
        local_answers = [in_process.request(q) for q in queries]
    assert zenoh_answers == local_answers
    assert over_zenoh.stats() == in_process.stats()
    assert {a.status for a in zenoh_answers} <= {"ok", "busy"}


def test_main_rejects_bad_input_with_exit_2(capsys) -> None:
    assert main(["--pool", "default", "--run", "r", "--listen", "tcp/10.1.2.3:7447"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "outside 127.0.0.0/8" in err[0]
    assert main(["--pool", "no_such_pool.toml", "--run", "r", "--listen", "tcp/127.0.0.1:0"]) == 2
    assert "no such pool file" in capsys.readouterr().err
    assert main(["--pool", "default", "--run", "bad/run", "--listen", "tcp/127.0.0.1:0"]) == 2
    assert main(["--pool", "default", "--run", "r"]) == 2  # no endpoint at all
    assert main(["--pool", "default"]) == 2  # argparse: --run is required


def test_main_serves_until_sigterm(pool, credentials) -> None:
    port = free_port()
    run = "svcmain"
    with ServiceProcess(
        [
            "-m",
            "operators.service",
            "--pool",
            "default",
            "--run",
            run,
            "--seed",
            "4",
            "--listen",
            loopback_endpoint(port),
            "--credentials",
            str(credentials),
        ]
    ) as proc:
        assert any("ready: operators op_paper,op_cautious,op_daytime" in line for line in proc.lines)
        auth = load_credentials(credentials).auth(run, "agents")
        with (
            open_session(TransportConfig(connect=(loopback_endpoint(port),), auth=auth)) as session,
            ZenohBackend(session, run, timeout_s=2.0) as backend,
        ):
            assert backend.wait_alive(pool.ids, 10.0)
            q = query(run, robot=2, step=7, level=1)
            assert backend.ask("op_cautious", q) == InProcessBackend(pool, seed=4).ask("op_cautious", q)
        assert proc.stop() == 0
