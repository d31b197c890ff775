"""Multi-host: the router, the operators, the discovery service and the run, each in a network namespace
of its own, joined to the router's namespace by veth pairs; then a cut link.

Every address stays inside 127.0.0.0/8, as the transport requires: each namespace keeps only 127.0.0.1 on
its loopback device (instead of the whole /8) and enables ``route_localnet``, so that a /24 of 127.78.0.0
on a veth device is routed over the link like any other network. Nothing here can reach the host's network:
the namespaces have no other device. The test needs root (``ip netns``), as CI has, and is skipped where
namespaces cannot be created.
"""

from __future__ import annotations

import csv
import os
import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from service_helpers import episodes_written

from multicas.transport import free_port
from multicas.transport.config import wait_until
from multicas.transport.process import ServiceProcess

pytestmark = pytest.mark.zenoh

#: The pieces that get a namespace (and a link to the router's) of their own, in link order.
PIECES = ("operators", "discovery", "run")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def _can_make_namespaces() -> bool:
    if shutil.which("ip") is None or os.geteuid() != 0:
        return False
    probe = f"mcprobe{os.getpid() % 100000}"
    try:
        _ip("netns", "add", probe)
    except (subprocess.CalledProcessError, OSError):
        return False
    _ip("netns", "del", probe)
    return True


@dataclass(frozen=True)
class Network:
    """Namespaces by piece, and the router address each piece connects to (``tcp/127.78.N.1:PORT``)."""

    namespaces: dict[str, str]
    router_at: dict[str, str]
    links: dict[str, str]  # piece -> the router-side veth device of its link

    def exec(self, piece: str) -> list[str]:
        return ["ip", "netns", "exec", self.namespaces[piece]]

    def cut(self, piece: str) -> None:
        """Take the piece's link down on the router's side: its packets go nowhere from now on."""
        _ip("-n", self.namespaces["router"], "link", "set", self.links[piece], "down")


def _local_only(namespace: str) -> None:
    """Loopback keeps only 127.0.0.1, and 127/8 may be routed over the namespace's other devices."""
    _ip("-n", namespace, "link", "set", "lo", "up")
    _ip("-n", namespace, "addr", "del", "127.0.0.1/8", "dev", "lo")
    _ip("-n", namespace, "addr", "add", "127.0.0.1/32", "dev", "lo")
    for conf in ("all", "default", "lo"):
        _ip("netns", "exec", namespace, "sysctl", "-qw", f"net.ipv4.conf.{conf}.route_localnet=1")


@pytest.fixture
def network() -> Iterator[Network]:
    if not _can_make_namespaces():
        pytest.skip("needs root and `ip netns` (network namespaces)")
    tag = f"mc{os.getpid() % 10000}"
    namespaces = {piece: f"{tag}-{piece}" for piece in ("router", *PIECES)}
    port = free_port()
    router_at, links = {}, {}
    try:
        for name in namespaces.values():
            _ip("netns", "add", name)
            _local_only(name)
        for n, piece in enumerate(PIECES, start=1):
            near, far = f"{tag}r{n}", f"{tag}p{n}"
            _ip("link", "add", near, "type", "veth", "peer", "name", far)
            for device, side, host in ((near, "router", 1), (far, piece, 2)):
                _ip("link", "set", device, "netns", namespaces[side])
                _ip("netns", "exec", namespaces[side], "sysctl", "-qw", f"net.ipv4.conf.{device}.route_localnet=1")
                _ip("-n", namespaces[side], "addr", "add", f"127.78.{n}.{host}/24", "dev", device)
                _ip("-n", namespaces[side], "link", "set", device, "up")
            router_at[piece], links[piece] = f"tcp/127.78.{n}.1:{port}", near
        yield Network(namespaces, router_at, links)
    finally:
        for name in namespaces.values():  # deleting a namespace deletes its veth ends too
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def _start_services(network: Network, tmp_path: Path, run: str, credentials: Path) -> list[ServiceProcess]:
    listen = [x for piece in PIECES for x in ("--listen", network.router_at[piece])]
    auth = ["--credentials", str(credentials)]
    pieces = [
        ServiceProcess(["-m", "multicas.cli", "router", *listen, "--run", run, *auth], prefix=network.exec("router"))
    ]
    common = ["--run", run, "--campus", "small", "--seed", "1", *auth]
    operators = ["operators", *common, "--pool", "default", "--connect", network.router_at["operators"]]
    discovery = ["discovery", *common, "--store", str(tmp_path / "discovery.sqlite"), "--profile", "counts"]
    discovery += ["--connect", network.router_at["discovery"]]
    try:
        for args, piece in ((operators, "operators"), (discovery, "discovery")):
            pieces.append(ServiceProcess(["-m", "multicas.cli", *args], prefix=network.exec(piece)))
    except BaseException:
        for started in reversed(pieces):
            started.stop()
        raise
    return pieces


def _run(network: Network, out: Path, run: str, credentials: Path, episodes: int) -> subprocess.Popen[str]:
    at = network.router_at["run"]
    argv = ["run", "--campus", "small", "--robots", "2", "--episodes", str(episodes), "--profile", "counts"]
    argv += ["--operators-at", at, "--discovery-at", at, "--run-id", run, "--out", str(out), "--quiet"]
    argv += ["--seed", "1", "--credentials", str(credentials)]
    return subprocess.Popen(
        [*network.exec("run"), sys.executable, "-m", "multicas.cli", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _stop(proc: subprocess.Popen[str], pieces: list[ServiceProcess]) -> None:
    """Nothing outlives a test: the run (killed if it still runs), then the services, newest first."""
    if proc.poll() is None:
        proc.kill()
        proc.communicate(timeout=30)
    for piece in reversed(pieces):
        piece.stop()


def test_pieces_in_separate_namespaces_run_over_the_links(network: Network, tmp_path: Path, credentials: Path) -> None:
    run, out = "netns", tmp_path / "run"
    pieces = _start_services(network, tmp_path, run, credentials)
    proc = _run(network, out, run, credentials, episodes=4)
    try:
        _, stderr = proc.communicate(timeout=300)
    finally:
        _stop(proc, pieces)
    assert proc.returncode == 0, stderr
    with (out / "metrics.csv").open(encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 8
    signals = sum(int(r["signals"]) for r in rows)
    with sqlite3.connect(tmp_path / "discovery.sqlite") as conn:
        stored = conn.execute("SELECT COUNT(*), COUNT(DISTINCT operator) FROM feedback").fetchone()
    # The discovery service, in its own namespace, stored the run's records, answered by the operators in theirs.
    assert 0 < stored[0] <= signals
    assert stored[1] >= 1


def test_a_cut_link_to_the_operators_is_reported_and_the_run_ends_non_zero(
    network: Network, tmp_path: Path, credentials: Path
) -> None:
    run, out = "netns-cut", tmp_path / "run"
    pieces = _start_services(network, tmp_path, run, credentials)
    proc = _run(network, out, run, credentials, episodes=400)
    try:
        assert wait_until(lambda: episodes_written(out) >= 2 or proc.poll() is not None, 180.0)
        network.cut("operators")
        _, stderr = proc.communicate(timeout=180)
    finally:
        _stop(proc, pieces)
    lines = stderr.strip().splitlines()
    assert proc.returncode == 1, stderr
    # The error is the last line; the operators' tokens may expire one by one, each then logged first.
    assert lines[-1].startswith("multicas: error: every operator"), stderr
    assert "went away" in lines[-1]
    assert all("WARNING operator(s)" in line and "went away" in line for line in lines[:-1]), stderr
    assert 2 <= episodes_written(out) < 400  # the finished episodes are kept
