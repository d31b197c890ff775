"""The reliability tools of ``benchmarks/`` in their CI sizes: the live-service fuzzer (1,000 payloads per
entry point) and the soak (one minute, with faults). Both start real processes on 127.0.0.1; the on-demand
sizes are ``--payloads 10000`` and ``--minutes 10``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _last_json(script: str, *args: str, timeout: float) -> dict[str, object]:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_services_survive_a_thousand_hostile_payloads_per_entry_point() -> None:
    result = _last_json("fuzz_services.py", "--payloads", "1000", timeout=400)
    assert result["invalid_rows_stored"] == 0
    assert result["worker_restarts"] == 0
    assert result["discovery_alive"] == result["operators_alive"] == 1
    assert result["valid_after_acknowledged"] == 200  # valid records sent after the storm are all stored
    assert result["step_after_ok"] == result["operator_after_ok"] == 1
    assert int(str(result["discovery_bad_records"])) > 0  # the fuzzer really sent garbage that was refused
    assert result["ok"] is True


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_one_minute_soak_with_faults_loses_no_record() -> None:
    result = _last_json("soak.py", "--minutes", "1", timeout=400)
    assert int(str(result["records_produced"])) > 0
    assert result["records_lost"] == 0
    assert result["records_stored"] == result["records_produced"]
    assert result["unexpected_exits"] == 0
    # the schedule ran: an operator and the discovery service killed, the router restarted, both back
    assert result["fault_kill"] == 2
    assert result["fault_restart"] == 1
    assert result["fault_start"] == 2
    assert result["ok"] is True
