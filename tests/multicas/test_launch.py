"""`multicas launch`: a topology of real processes over one authenticated router gives the in-process run."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
import zenoh

from multicas.runtime import RunConfig, run
from multicas.runtime.launch import (
    PIECE_RUNTIME,
    ROUTER_RUNTIME,
    Launch,
    launch_main,
    load_topology,
    piece_environment,
)
from multicas.transport.config import (
    TransportConfig,
    free_port,
    is_matched,
    loopback_endpoint,
    open_session,
    wait_until,
)
from multicas.transport.process import ServiceProcess

pytestmark = pytest.mark.zenoh

TOPOLOGY = """
[run]
campus = "small"
robots = 2
episodes = {episodes}
profile = "counts"
seed = 5
max_cycles = 60
out = "{out}"
run_id = "launched"

[[operators]]
ids = ["op_paper"]
[[operators]]
ids = ["op_cautious", "op_daytime"]
"""


def write_topology(tmp_path: Path, episodes: int) -> Path:
    path = tmp_path / "topology.toml"
    path.write_text(TOPOLOGY.format(episodes=episodes, out=tmp_path / "run"), encoding="utf-8")
    return path


def test_a_launched_topology_writes_the_run_folder_of_the_in_process_run(tmp_path: Path) -> None:
    assert launch_main([str(write_topology(tmp_path, episodes=5))]) == 0
    local = tmp_path / "memory"
    run(
        RunConfig(
            campus="small",
            robots=2,
            episodes=5,
            profile="counts",
            seed=5,
            max_cycles=60,
            transport="memory",
            out=str(local),
        ),
        progress=False,
    )
    for name in ("metrics.csv", "discoveries.csv", "baselines.csv"):
        assert (tmp_path / "run" / name).read_text() == (local / name).read_text(), name
    assert (tmp_path / "run" / "credentials").stat().st_mode & 0o777 == 0o600
    for role in ("operators", "discovery", "agents"):  # each piece held its own password only
        own = tmp_path / "run" / "credentials.d" / role
        assert own.read_text().splitlines() == [
            line for line in (tmp_path / "run" / "credentials").read_text().splitlines() if line.startswith(f"{role}:")
        ]
        assert own.stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize(("piece", "episodes"), [("discovery", 500), ("operators-1", 6)])
def test_a_piece_that_dies_is_named_and_the_launch_ends_non_zero(
    tmp_path: Path, capsys, piece: str, episodes: int
) -> None:
    """Without discovery the run is stopped at once; without some operators it finishes with the others."""
    job = Launch(load_topology(write_topology(tmp_path, episodes=episodes)))
    try:
        job.start()
        metrics = tmp_path / "run" / "metrics.csv"
        assert wait_until(lambda: metrics.is_file() and len(metrics.read_text().splitlines()) > 2, 120.0)
        job.pieces[piece].kill()
        assert job.supervise() == 1
    finally:
        job.stop()
    assert f"{piece} exited with code -9" in capsys.readouterr().err
    assert job.run is not None
    assert job.run.returncode is not None  # nothing hangs
    done = len(metrics.read_text().splitlines()) - 1
    if piece == "discovery":
        assert done < 2 * 500
    else:
        assert done == 2 * episodes  # every episode, answered by op_paper alone from then on


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("[run]\ncampus = 'small'\n", "needs out = FOLDER"),
        ("[run]\nout = 'x'\ncolour = 1\n", "unknown key 'colour'"),
        ("[run]\nout = 'x'\n[world]\n", "unknown table 'world'"),
        ("[run]\nout = 'x'\nrobots = 0\n", "--robots must be >= 1"),
        ("[run]\nout = 'x'\n[router]\nlisten = 'tcp/10.0.0.1:7447'\n", "outside 127.0.0.0/8"),
    ],
)
def test_a_bad_topology_exits_2_with_one_line(tmp_path: Path, capsys, text: str, reason: str) -> None:
    path = tmp_path / "t.toml"
    path.write_text(text, encoding="utf-8")
    assert launch_main([str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert reason in err[0]
    assert str(path) in err[0]


def test_run_processes_is_the_default_topology(tmp_path: Path) -> None:
    from multicas.cli import main

    out = tmp_path / "run"
    argv = ["run", "--processes", "--campus", "small", "--robots", "1", "--episodes", "2", "--profile", "counts"]
    assert main([*argv, "--max-cycles", "40", "--seed", "2", "--out", str(out), "--quiet"]) == 0
    assert len((out / "metrics.csv").read_text().splitlines()) == 3
    assert {"credentials", "discovery.sqlite", "feedback.sqlite", "summary.md"} <= {p.name for p in out.iterdir()}


def test_launched_pieces_share_one_zenoh_thread_pool_unless_the_caller_chose(monkeypatch) -> None:
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    assert piece_environment()["ZENOH_RUNTIME"] == PIECE_RUNTIME
    monkeypatch.setenv("ZENOH_RUNTIME", "(rx: (worker_threads: 3))")
    assert piece_environment()["ZENOH_RUNTIME"] == "(rx: (worker_threads: 3))"
    monkeypatch.setenv("MULTICAS_SOMETHING", "kept")
    assert piece_environment()["MULTICAS_SOMETHING"] == "kept"


@pytest.mark.parametrize("size", [100_000, 1024 * 1024])
def test_a_message_of_many_batches_passes_a_launched_router(size: int) -> None:
    """A router on the launched pieces' runtime forwards a world message or reply of up to the 1 MiB limit (on
    PIECE_RUNTIME itself, measured: a 100 KB message never arrived)."""
    endpoint = loopback_endpoint(free_port())
    args = ["-m", "multicas.cli", "router", "--listen", endpoint, "--run", "big", "--insecure"]
    got = threading.Event()
    with ServiceProcess(args, env=piece_environment(ROUTER_RUNTIME)) as router:
        client = TransportConfig(mode="client", connect=(endpoint,))
        with open_session(client) as sender, open_session(client) as receiver:

            def heard(sample: zenoh.Sample) -> None:
                if len(sample.payload.to_bytes()) == size:
                    got.set()

            sub = receiver.declare_subscriber("multicas/big/t", heard)
            publisher = sender.declare_publisher("multicas/big/t", congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_until(lambda: is_matched(publisher), 5.0)
            publisher.put(b"x" * size)
            assert got.wait(10.0)
            sub.undeclare()
        assert router.stop() == 0
