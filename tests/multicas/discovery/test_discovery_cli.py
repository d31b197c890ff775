"""Tests of multicas.discovery.cli: ``multicas discovery`` refuses bad input, serves in a thread and as a process."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from service_helpers import record

from multicas.discovery.cli import main
from multicas.discovery.client import DiscoveryClient
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher, free_port, loopback_endpoint, open_session
from multicas.transport.config import TransportConfig
from multicas.transport.process import ServiceProcess
from multicas.transport.security import load_credentials


def test_main_rejects_bad_input(tmp_path: Path, capsys, credentials: Path) -> None:
    bad = tmp_path / "bad.sqlite"
    bad.write_text("hello")
    assert (
        main(["--store", str(bad), "--run", "r", "--listen", "tcp/127.0.0.1:0", "--credentials", str(credentials)]) == 2
    )
    assert "not a SQLite database" in capsys.readouterr().err
    assert main(["--store", str(tmp_path / "f.sqlite"), "--run", "r", "--connect", "tcp/192.168.1.1:7447"]) == 2
    assert "outside 127.0.0.0/8" in capsys.readouterr().err
    assert bad.read_text() == "hello"


@pytest.mark.zenoh
def test_main_serves_in_a_thread_until_stopped(tmp_path: Path, credentials: Path) -> None:
    port = free_port()
    stop = threading.Event()
    codes: list[int] = []
    argv = ["--store", str(tmp_path / "f.sqlite"), "--run", "m", "--listen", loopback_endpoint(port)]
    argv += ["--credentials", str(credentials)]
    thread = threading.Thread(target=lambda: codes.append(main(argv, stop=stop)))
    thread.start()
    try:
        auth = load_credentials(credentials).auth("m", "agents")
        with (
            open_session(TransportConfig(connect=(loopback_endpoint(port),), auth=auth)) as session,
            DiscoveryClient(session, "m") as discovery,
            RecordPublisher(session, "m", "robot_0") as publisher,
        ):
            assert discovery.wait_service(10.0)
            publisher.publish(record(1, run="m"))
            assert discovery.step(0, expected_records=1) is None
    finally:
        stop.set()
        thread.join(10.0)
    assert codes == [0]
    with FeedbackStore(tmp_path / "f.sqlite") as store:
        assert store.count() == 1


@pytest.mark.zenoh
def test_main_as_a_process(tmp_path: Path, credentials: Path) -> None:
    port = free_port()
    with ServiceProcess(
        [
            "-m",
            "multicas.discovery.cli",
            "--store",
            str(tmp_path / "f.sqlite"),
            "--run",
            "p",
            "--listen",
            loopback_endpoint(port),
            "--credentials",
            str(credentials),
        ]
    ) as proc:
        auth = load_credentials(credentials).auth("p", "agents")
        with (
            open_session(TransportConfig(connect=(loopback_endpoint(port),), auth=auth)) as session,
            DiscoveryClient(session, "p") as discovery,
        ):
            assert discovery.step(0, expected_records=0, timeout_s=10.0) is None
        assert proc.stop() == 0
