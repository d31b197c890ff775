"""The main job over real Zenoh sessions on 127.0.0.1 (multicas.runtime.transports).

Determinism, equality with memory, every record stored once, operators in another process.
"""

from __future__ import annotations

import json
import sqlite3

import pytest

from multicas.errors import ConfigError
from multicas.runtime import RunConfig, run
from multicas.store import FeedbackStore

pytestmark = pytest.mark.zenoh


def _config(transport: str, **kw: object) -> RunConfig:
    base = {
        "campus": "small",
        "pool": "default",
        "robots": 3,
        "episodes": 8,
        "seed": 5,
        "discovery": "shared",
        "profile": "counts",
        "transport": transport,
    }
    base.update(kw)
    return RunConfig(**base)  # type: ignore[arg-type]


def test_zenoh_twice_and_memory_give_identical_metrics():
    first = run(_config("zenoh"), progress=False)
    second = run(_config("zenoh"), progress=False)
    memory = run(_config("memory"), progress=False)
    assert json.dumps(first.metrics) == json.dumps(second.metrics)
    assert json.dumps(first.metrics) == json.dumps(memory.metrics)
    assert first.discoveries == memory.discoveries
    answered = sum(s["answered"] for s in first.operators.values())
    assert answered > 0
    assert first.operators == memory.operators


def test_every_record_reaches_the_store_once(tmp_path):
    out = tmp_path / "run"
    result = run(_config("zenoh", out=str(out)), progress=False)
    signals = sum(int(m["signals"]) for m in result.metrics)
    with sqlite3.connect(out / "feedback.sqlite") as conn:
        (stored,) = conn.execute("SELECT COUNT(*) FROM feedback").fetchone()
        (distinct,) = conn.execute("SELECT COUNT(DISTINCT record_id) FROM feedback").fetchone()
    assert stored == distinct == signals > 0


def test_operators_in_another_process_answer_exactly_like_in_process_ones(credentials):
    """Distributed: `multicas operators --listen` in a child process, the run connects to it."""
    from multicas.transport.config import free_port, loopback_endpoint
    from multicas.transport.process import ServiceProcess

    endpoint = loopback_endpoint(free_port())
    args = [
        "-m",
        "multicas.cli",
        "operators",
        "--pool",
        "default",
        "--campus",
        "small",
        "--run",
        "dist-test",
        "--seed",
        "5",
        "--listen",
        endpoint,
        "--credentials",
        str(credentials),
    ]
    with ServiceProcess(args, ready_timeout_s=30.0) as service:
        config = _config("zenoh", operators_at=endpoint, run_id="dist-test", episodes=4, credentials=str(credentials))
        remote = run(config, progress=False)
        assert service.returncode is None  # still serving
    local = run(_config("memory", episodes=4), progress=False)
    assert json.dumps(remote.metrics) == json.dumps(local.metrics)
    assert sum(s["answered"] for s in remote.operators.values()) > 0


def test_an_external_discovery_service_gives_the_metrics_of_the_in_process_one(tmp_path, credentials):
    """`multicas run --discovery-at`: a `multicas discovery` process with the run's seed discovers alike."""
    from multicas.transport.config import free_port, loopback_endpoint
    from multicas.transport.process import ServiceProcess

    endpoint = loopback_endpoint(free_port())
    args = ["-m", "multicas.cli", "discovery", "--store", str(tmp_path / "service.sqlite"), "--run", "ext-disc"]
    args += ["--campus", "small", "--profile", "counts", "--seed", "5", "--listen", endpoint]
    args += ["--credentials", str(credentials)]
    out = tmp_path / "run"
    with ServiceProcess(args, ready_timeout_s=30.0) as service:
        config = _config(
            "zenoh", discovery_at=endpoint, run_id="ext-disc", credentials=str(credentials), out=str(out), max_cycles=60
        )
        remote = run(config, progress=False)
        assert service.returncode is None
    local = run(_config("memory", max_cycles=60), progress=False)
    assert remote.discoveries  # something was discovered, by the external service
    assert json.dumps(remote.discoveries) == json.dumps(local.discoveries)
    assert json.dumps(remote.metrics) == json.dumps(local.metrics)
    with FeedbackStore(out / "feedback.sqlite") as mine, FeedbackStore(tmp_path / "service.sqlite") as theirs:
        assert {r.record_id for r in mine.records()} == {r.record_id for r in theirs.records()} != set()


def test_discovery_at_needs_credentials_and_shared_discovery():
    with pytest.raises(ConfigError, match="--discovery-at needs --credentials"):
        _config("zenoh", discovery_at="tcp/127.0.0.1:7447")
    with pytest.raises(ConfigError, match="--discovery shared"):
        _config("zenoh", discovery_at="tcp/127.0.0.1:7447", discovery="off", insecure=True)
