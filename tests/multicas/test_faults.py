"""Faults with real processes on loopback: kill -9 and restart of the discovery service, of the router,
of the operators; a service that cannot recover exits non-zero; a run whose operators go away stops loudly."""

from __future__ import annotations

import csv
import json
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from service_helpers import DOOR, episodes_written

from multicas.discovery.client import DiscoveryClient
from multicas.discovery.service import DiscoveryService
from multicas.errors import ServiceFailure
from multicas.feedback import FeedbackRecord
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher, free_port, loopback_endpoint, open_session
from multicas.transport.config import TransportConfig, wait_until
from multicas.transport.process import ServiceProcess, run_service, service_parser
from multicas.transport.security import Auth, load_credentials
from multicas.transport.status import query_status

pytestmark = pytest.mark.zenoh


def record(i: int, robot: str, run: str) -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id(run, robot, i // 100, i),
        robot=robot,
        operator="op_a",
        episode=i // 100,
        step=i,
        action="open",
        level=1 + i % 2,
        signal=("approve", "none")[i % 2],
        features=DOOR,
        run=run,
    )


def as_agents(credentials: Path, run: str) -> Auth:
    return load_credentials(credentials).auth(run, "agents")


def discovery_args(store: Path, run: str, credentials: Path) -> list[str]:
    args = ["-m", "multicas.discovery.cli", "--store", str(store), "--run", run, "--campus", "small", "--store-only"]
    return [*args, "--credentials", str(credentials)]


def stored_ids(path: Path) -> set[str]:
    with sqlite3.connect(path) as conn:
        return {row[0] for row in conn.execute("SELECT record_id FROM feedback")}


def test_killing_and_restarting_the_discovery_service_loses_no_record(tmp_path: Path, credentials: Path) -> None:
    run, store = "kill-disc", tmp_path / "f.sqlite"
    endpoint = loopback_endpoint(free_port())
    args = [*discovery_args(store, run, credentials), "--listen", endpoint]
    records = [record(i, f"robot_{i % 4}", run) for i in range(2400)]
    service = ServiceProcess(args)
    try:
        with open_session(TransportConfig(connect=(endpoint,), auth=as_agents(credentials, run))) as session:
            publishers = {
                f"robot_{k}": RecordPublisher(session, run, f"robot_{k}", resend_after_s=0.5) for k in range(4)
            }
            for i, r in enumerate(records):
                publishers[r.robot].publish(r)
                if i == 800:
                    assert service.kill() == -9  # SIGKILL: whatever it had not committed is gone
                if i == 1600:
                    service = ServiceProcess(args)  # same store, same port: the session reconnects
            assert all(p.flush(30.0) for p in publishers.values()), [p.missing() for p in publishers.values()]
            assert sum(p.resent for p in publishers.values()) > 0
            with DiscoveryClient(session, run) as client:
                assert client.step(0, expected_records=len(records), timeout_s=10.0) is None
            statuses = query_status(session, run)
            assert [s["service"] for s in statuses] == ["discovery"]
            assert statuses[0]["healthy"] is True
            assert statuses[0]["counters"]["stored"] == len(records)
        assert service.stop() == 0
    finally:
        service.stop()
    assert stored_ids(store) == {r.record_id for r in records}


def test_restarting_the_router_loses_no_record(tmp_path: Path, credentials: Path) -> None:
    run, store = "kill-router", tmp_path / "f.sqlite"
    router_endpoint = loopback_endpoint(free_port())
    router_args = ["-m", "multicas.transport.router", "--listen", router_endpoint, "--run", run]
    router_args += ["--credentials", str(credentials)]
    router = ServiceProcess(router_args)
    try:
        with ServiceProcess([*discovery_args(store, run, credentials), "--connect", router_endpoint]) as service:
            records = [record(i, f"robot_{i % 2}", run) for i in range(1200)]
            config = TransportConfig(mode="client", connect=(router_endpoint,), auth=as_agents(credentials, run))
            with open_session(config) as session:
                publishers = {k: RecordPublisher(session, run, k, resend_after_s=0.5) for k in ("robot_0", "robot_1")}
                for i, r in enumerate(records):
                    publishers[r.robot].publish(r)
                    if i == 600:
                        router.kill()
                        router = ServiceProcess(router_args)
                assert all(p.flush(30.0) for p in publishers.values()), [p.missing() for p in publishers.values()]
            assert service.stop() == 0
    finally:
        router.stop()
    assert stored_ids(store) == {r.record_id for r in records}


def test_a_service_whose_store_breaks_gives_up_and_says_so(tmp_path: Path) -> None:
    run = "fatal"
    fatal: list[str] = []
    with open_session(TransportConfig(listen=(loopback_endpoint(free_port()),))) as session:
        store = FeedbackStore(tmp_path / "f.sqlite")
        service = DiscoveryService(session, store, run=run, on_step=None, on_fatal=fatal.append)
        service.supervisor.window_s, service.supervisor.max_restarts = 60.0, 1
        try:
            with RecordPublisher(session, run, "robot_0") as publisher:
                publisher.publish(record(0, "robot_0", run))
                assert publisher.flush(10.0)
                store.close()  # from now on every batch fails
                for i in range(1, 6):
                    publisher.publish(record(i, "robot_0", run))
                    wait_until(lambda: bool(fatal), 1.0)
            assert wait_until(lambda: bool(fatal), 20.0)
            assert "writer failed" in fatal[0]
            assert service.fatal == fatal[0]
            status = query_status(session, run)
            assert status[0]["healthy"] is False
            assert status[0]["counters"]["worker_restarts"] >= 1
        finally:
            service.close()


def test_a_service_that_gave_up_exits_1_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    parser = service_parser("multicas test", "a service that gives up")

    def serve(args: object, event: threading.Event) -> None:
        raise ServiceFailure("discovery writer failed 6 times within 60 s, last: disk I/O error")

    assert run_service(parser, [], threading.Event(), serve) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["multicas test: error: discovery writer failed 6 times within 60 s, last: disk I/O error"]


def _run_cli(out: Path, endpoint: str, run: str, episodes: int, credentials: Path) -> subprocess.Popen[str]:
    argv = ["run", "--campus", "small", "--robots", "2", "--episodes", str(episodes), "--profile", "counts"]
    argv += ["--operators-at", endpoint, "--run-id", run, "--out", str(out), "--quiet", "--seed", "1"]
    argv += ["--credentials", str(credentials)]
    return subprocess.Popen(
        [sys.executable, "-m", "multicas.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def operators_args(run: str, credentials: Path, *extra: str) -> list[str]:
    args = ["-m", "operators.service", "--pool", "default", "--campus", "small", "--run", run, "--seed", "1", *extra]
    return [*args, "--credentials", str(credentials)]


def test_a_run_whose_operators_die_stops_with_one_line_and_keeps_its_episodes(
    tmp_path: Path, credentials: Path
) -> None:
    run, out = "kill-ops", tmp_path / "run"
    endpoint = loopback_endpoint(free_port())
    operators = ServiceProcess([*operators_args(run, credentials), "--listen", endpoint])
    try:
        proc = _run_cli(out, endpoint, run, episodes=200, credentials=credentials)
        assert wait_until(lambda: episodes_written(out) >= 2 or proc.poll() is not None, 120.0)
        operators.kill()
        _, stderr = proc.communicate(timeout=120)
    finally:
        operators.stop()
    lines = stderr.strip().splitlines()
    assert proc.returncode == 1, stderr
    assert len(lines) == 1, stderr
    assert "every operator" in lines[0]
    assert "went away" in lines[0]
    done = json.loads((out / "config.json").read_text(encoding="utf-8"))
    assert done["status"].startswith("OperatorOutage")
    assert 2 <= done["episodes_done"] < 200
    assert episodes_written(out) == done["episodes_done"]
    assert "stopped after" in (out / "summary.md").read_text(encoding="utf-8")


def test_a_run_carries_on_when_one_of_its_operators_dies(tmp_path: Path, credentials: Path) -> None:
    run, out = "kill-one-op", tmp_path / "run"
    router_endpoint = loopback_endpoint(free_port())
    router_args = ["-m", "multicas.transport.router", "--listen", router_endpoint, "--run", run]
    with ServiceProcess([*router_args, "--credentials", str(credentials)]):
        lone = ServiceProcess(
            [*operators_args(run, credentials, "--operator", "op_paper"), "--connect", router_endpoint]
        )
        others = ServiceProcess(
            [
                *operators_args(run, credentials, "--operator", "op_cautious", "--operator", "op_daytime"),
                "--connect",
                router_endpoint,
            ]
        )
        try:
            proc = _run_cli(out, router_endpoint, run, episodes=8, credentials=credentials)
            assert wait_until(lambda: episodes_written(out) >= 2 or proc.poll() is not None, 120.0)
            lone.kill()
            _, stderr = proc.communicate(timeout=300)
        finally:
            lone.stop()
            others.stop()
    assert proc.returncode == 0, stderr
    with (out / "metrics.csv").open(encoding="utf-8", newline="") as fh:
        reader = csv.DictReader(fh)
        rows, header = list(reader), list(reader.fieldnames or [])
    assert len(rows) == 16
    assert sum(int(r["outage_steps"]) for r in rows[-4:]) > 0  # counted once op_paper was gone
    signals = sum(int(r["signals"]) for r in rows)
    with sqlite3.connect(out / "feedback.sqlite") as conn:
        stored = conn.execute("SELECT COUNT(*), COUNT(DISTINCT record_id) FROM feedback").fetchone()
        operators_after = {r[0] for r in conn.execute("SELECT DISTINCT operator FROM feedback WHERE episode >= 6")}
    assert header[-2:] == ["timeouts", "outage_steps"]
    assert stored[0] == stored[1] > 0
    assert stored[0] <= signals  # records are the obstacle answers among the signals
    assert operators_after <= {"op_cautious", "op_daytime"}
