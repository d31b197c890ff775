"""Live-service fuzzer: hostile payloads at the real discovery and operator services, then proof they still work.

Starts ``multicas discovery`` (Algorithm 1 with the counts profile, on a fresh SQLite store) and
``multicas operators`` as child processes on 127.0.0.1 (scouting off) and sends ``--payloads`` payloads
to each of their entry points from a client session:

* records: ``multicas/{run}/feedback/{robot}`` (valid records with one field broken, random bytes,
  deep nesting, 2**63, lone surrogates, unknown actions, oversized payloads; random attachments);
* discovery steps: ``multicas/{run}/discovery/step`` (the same mutations of a step request);
* operator queries: ``multicas/{run}/operators/{op}/feedback`` for every operator;
* status queries: ``multicas/{run}/status/**`` with random payloads and parameters.

Then it checks that nothing died: both processes still run, valid records sent afterwards are
acknowledged and stored, a discovery step and an operator query are answered, the status reports no
worker restart, and every row in the store fits the campus (no invalid row was stored). It prints the
counts; the last line is one JSON object (``ok`` is true when every check passed).

Usage: ``python benchmarks/fuzz_services.py [--payloads 10000] [--seed 0]``
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from multicas.campus import load_campus
from multicas.discovery.client import DiscoveryClient
from multicas.discovery.messages import DiscoveryStepRequest
from multicas.errors import MulticasError
from multicas.feedback import FeedbackRecord
from multicas.messages import FeedbackQuery, decode_record, encode_record
from multicas.transport import RecordPublisher, ZenohBackend, free_port, keys, loopback_endpoint, open_session
from multicas.transport.config import TransportConfig
from multicas.transport.process import ServiceProcess
from multicas.transport.security import generate_credentials, identities
from multicas.transport.status import query_status
from multicas.validation import RecordRules

RUN = "fuzz"
CAMPUS = "small"
OPERATORS = ("op_paper", "op_cautious", "op_daytime")
DOOR = {"region": "b1", "size": "small", "color": "red", "mechanism": "push", "state": "closed"} | {
    "time_of_day": "morning"
}
NASTY: list[object] = [
    None,
    True,
    False,
    0,
    -1,
    2**31,
    2**63,
    -(2**63) - 1,
    1.5,
    float("nan"),
    float("inf"),
    "",
    " ",
    "\ud800",
    "a\udfffb",
    "fly",
    "open",
    "approve",
    "override",
    "robot_1",
    "../../etc",
    "*",
    "x" * 70_000,
    [],
    {},
    [[[[[[[[[[1]]]]]]]]]],
    {"a": {"b": {"c": {"d": 1}}}},
    ["open"],
    {"region": "b1"},
]


def record(i: int, robot: str = "robot_0") -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id(RUN, robot, 900 + i // 1000, i),
        robot=robot,
        operator="op_paper",
        episode=900 + i // 1000,
        step=i % 1000,
        action="open",
        level=1 + i % 2,
        signal=("approve", "none")[i % 2],
        features=DOOR,
        run=RUN,
    )


def _dumps(value: object) -> bytes:
    return json.dumps(value, ensure_ascii=True).encode("utf-8")


def mutations(base: dict[str, object], n: int, rng: np.random.Generator) -> list[bytes]:
    """``n`` hostile payloads derived from the valid message ``base``."""
    out: list[bytes] = []
    fields = [*base, "extra"]
    for _ in range(n):
        kind = rng.random()
        if kind < 0.15:
            out.append(rng.bytes(int(rng.integers(0, 300))))
        elif kind < 0.2:
            depth = int(rng.choice([50, 5_000, 40_000]))
            out.append(b"[" * depth + b"]" * depth)
        elif kind < 0.25:
            out.append(b'{"n": ' + b"9" * int(rng.integers(100, 6000)) + b"}")
        else:
            message = dict(base)
            for _ in range(int(rng.integers(1, 3))):
                name = str(rng.choice(fields))
                if rng.random() < 0.2:
                    message.pop(name, None)
                else:
                    message[name] = NASTY[int(rng.integers(len(NASTY)))]
            features = message.get("features")
            if rng.random() < 0.2 and isinstance(features, dict):
                features = dict(features)
                features[str(rng.choice([*features, "colour"]))] = NASTY[int(rng.integers(len(NASTY)))]
                message["features"] = features
            try:
                out.append(_dumps(message))
            except ValueError:  # NaN is fine, but a float NaN key is not: send the raw form
                out.append(repr(message).encode("utf-8", "surrogatepass"))
    return out


def attachment(rng: np.random.Generator) -> bytes | None:
    choice = rng.random()
    if choice < 0.3:
        return None
    if choice < 0.6:
        return f"{rng.bytes(6).hex()}:{int(rng.integers(0, 100))}:{int(rng.integers(-2, 100))}".encode()
    return rng.bytes(int(rng.integers(0, 80)))


def fuzz(payloads: int, seed: int, folder: Path) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    rules = RecordRules.for_campus(load_campus(CAMPUS))
    store = folder / "feedback.sqlite"
    disc_ep, ops_ep = loopback_endpoint(free_port()), loopback_endpoint(free_port())
    discovery_args = ["-m", "multicas.discovery.cli", "--store", str(store), "--run", RUN, "--campus", CAMPUS]
    discovery_args += ["--profile", "counts", "--wait-timeout", "0.5", "--listen", disc_ep]
    operator_args = ["-m", "operators.service", "--pool", "default", "--campus", CAMPUS, "--run", RUN]
    operator_args += ["--listen", ops_ep]
    credentials = generate_credentials(folder / "credentials", identities(4))
    discovery_args += ["--credentials", str(credentials.path)]
    operator_args += ["--credentials", str(credentials.path)]
    counts: Counter[str] = Counter()
    started = time.monotonic()
    valid_ids: set[str] = set()
    with (
        ServiceProcess(discovery_args) as discovery,
        ServiceProcess(operator_args) as operators,
        open_session(TransportConfig(connect=(disc_ep, ops_ep), auth=credentials.auth(RUN, "agents"))) as session,
    ):
        # records
        base_record = json.loads(encode_record(record(0)))
        robots = [f"robot_{k}" for k in range(4)]
        for i, payload in enumerate(mutations(base_record, payloads, rng)):
            robot = robots[i % 4]
            try:
                decoded = decode_record(payload, rules)
            except MulticasError:
                pass
            else:
                if decoded.robot == robot and decoded.run in ("", RUN):
                    valid_ids.add(decoded.record_id)
            session.put(
                keys.feedback_records(RUN, robot),
                payload,
                attachment=attachment(rng),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        counts["records_sent"] = payloads
        # queries: every kind at once, replies collected afterwards
        base_step = json.loads(DiscoveryStepRequest(episode=1, expected_records=1).to_json())
        query = FeedbackQuery(
            run=RUN, robot="robot_0", robot_index=0, episode=1, step=2, action="open", level=1, features=DOOR
        )
        targets = [(keys.discovery_step(RUN), mutations(base_step, payloads, rng), "step")]
        per_operator = max(payloads // len(OPERATORS), 1)
        for op in OPERATORS:
            targets.append(
                (keys.operator_feedback(RUN, op), mutations(json.loads(query.to_json()), per_operator, rng), "operator")
            )
        targets.append((keys.status_all(RUN), mutations(base_step, max(payloads // 10, 1), rng), "status"))
        for key, batch, what in targets:
            pending = []
            for payload in batch:
                pending.append(session.get(key, payload=payload, timeout=2.0))
                if len(pending) >= 200:
                    _collect(pending, counts, what)
            _collect(pending, counts, what)
        # the services still work
        counts["discovery_alive"] = int(discovery.returncode is None)
        counts["operators_alive"] = int(operators.returncode is None)
        with RecordPublisher(session, RUN, "robot_1") as publisher:
            after = [record(10_000 + i, "robot_1") for i in range(200)]
            publisher.publish_many(after)
            counts["valid_after_acknowledged"] = int(publisher.flush(30.0)) * len(after)
        with sqlite3.connect(store) as conn:
            stored = conn.execute("SELECT COUNT(*) FROM feedback").fetchone()[0]
        with DiscoveryClient(session, RUN) as client:
            try:
                client.step(5, expected_records=stored, timeout_s=30.0)
                counts["step_after_ok"] = 1
            except MulticasError as err:
                counts["step_after_ok"] = 0
                print(f"step after fuzzing failed: {err}", file=sys.stderr)
        with ZenohBackend(session, RUN, timeout_s=5.0) as backend:
            backend.wait_alive(OPERATORS, 10.0)
            counts["operator_after_ok"] = int(backend.ask("op_paper", query).status == "ok")
        statuses = {s["service"]: s for s in query_status(session, RUN, timeout_s=5.0)}
        counts["worker_restarts"] = int(statuses.get("discovery", {}).get("counters", {}).get("worker_restarts", -1))
        counts["discovery_bad_records"] = int(statuses.get("discovery", {}).get("counters", {}).get("bad_records", -1))
        counts["discovery_healthy"] = int(bool(statuses.get("discovery", {}).get("healthy")))
        counts["operators_bad_queries"] = int(statuses.get("operators", {}).get("counters", {}).get("bad", -1))
        counts["discovery_exit"] = discovery.stop()
        counts["operators_exit"] = operators.stop()
    with sqlite3.connect(store) as conn:
        rows = conn.execute("SELECT record_id, robot, action, level, signal, features FROM feedback").fetchall()
    invalid = sum(
        1
        for _, _, action, level, signal, features in rows
        if rules.problem(action, level, signal, json.loads(features))
    )
    ids = {row[0] for row in rows}
    counts["rows_stored"] = len(rows)
    counts["invalid_rows_stored"] = invalid
    counts["fuzzed_valid_records"] = len(valid_ids)
    counts["fuzzed_valid_stored"] = len(valid_ids & ids)
    counts["seconds"] = round(time.monotonic() - started)
    result: dict[str, object] = dict(counts)
    result["ok"] = bool(
        counts["invalid_rows_stored"] == 0
        and counts["worker_restarts"] == 0
        and counts["discovery_healthy"] == 1
        and counts["discovery_alive"] == counts["operators_alive"] == 1
        and counts["discovery_exit"] == counts["operators_exit"] == 0
        and counts["valid_after_acknowledged"] == 200
        and counts["step_after_ok"] == counts["operator_after_ok"] == 1
        and counts["fuzzed_valid_stored"] == counts["fuzzed_valid_records"]
    )
    return result


def _collect(pending: list[Any], counts: Counter[str], what: str) -> None:
    for handler in pending:
        replies = list(handler)
        if not replies:
            counts[f"{what}_no_reply"] += 1
        for reply in replies:
            counts[f"{what}_{'ok' if reply.ok is not None else 'error'}_replies"] += 1
    pending.clear()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--payloads", type=int, default=10_000, help="payloads per service entry point")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    zenoh.init_log_from_env_or("error")
    with tempfile.TemporaryDirectory() as folder:
        result = fuzz(args.payloads, args.seed, Path(folder))
    for key, value in result.items():
        print(f"{key:>28}: {value}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
