"""``multicas study shared-vs-per-robot``: the quick version, its measures by hand, and where trials run."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import pytest

from multicas.cli import main
from studies.shared_vs_per_robot import _signals_to, summary_rows, target

KEYS = {
    "robots",
    "competence",
    "discovery",
    "trials",
    "signals_to_90_per_robot",
    "regret_end",
    "lo_obstacle_end",
    "rohe",
    "features",
}


def _study(out: Path, *flags: str) -> str:
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert main(["study", "shared-vs-per-robot", *flags, "--out", str(out)]) == 0
    return buffer.getvalue()


def test_the_quick_study_writes_its_tables_and_figures(tmp_path: Path) -> None:
    printed = _study(tmp_path / "q", "--quick", "--jobs", "2")
    out = tmp_path / "q"
    for name in ("raw.csv", "discoveries.csv", "baselines.csv", "summary.json", "summary.md"):
        assert (out / name).is_file(), name
    for name in ("signals.png", "competence.png"):
        assert (out / name).stat().st_size > 10_000, name
    rows = json.loads((out / "summary.json").read_text())
    learning = [r for r in rows if r["competence"] in ("shared", "per-robot")]
    assert {(r["robots"], r["competence"], r["discovery"]) for r in learning} == {
        (n, c, d) for n in (1, 3) for c in ("shared", "per-robot") for d in ("shared", "per-robot")
    }
    for r in learning:
        assert set(r) >= KEYS, r
        assert r["trials"] == 1
        assert 0.0 <= r["lo_obstacle_end"] <= 1.0
        assert r["rohe"] > 0  # robots deliver, and humans answer
    baselines = {(r["robots"], r["competence"]) for r in rows if r["discovery"] == "-"}
    assert baselines == {(n, b) for n in (1, 3) for b in ("level0", "initial")}
    assert "## Target" in printed
    assert "wrote" in printed


def test_signals_to_a_level_are_those_received_before_the_first_plan_at_it() -> None:
    rows = [
        {"episode": "0", "lo_obstacle": "0.5", "signals_cumulative": "4"},
        {"episode": "2", "lo_obstacle": "0.95", "signals_cumulative": "12"},
        {"episode": "1", "lo_obstacle": "0.7", "signals_cumulative": "9"},
    ]
    assert _signals_to(rows, 0.9) == 9
    assert _signals_to(rows, 0.6) == 4
    assert _signals_to(rows, 0.4) == 0
    assert math.isnan(_signals_to(rows, 0.99))


def test_the_summary_and_the_target_by_hand() -> None:
    def raw(robots: int, competence: str, robot: str, signals: list[int], lo: list[float]) -> list[dict[str, str]]:
        return [
            {
                "robots": str(robots),
                "competence": competence,
                "discovery": "shared",
                "trial": "0",
                "robot": robot,
                "episode": str(e),
                "policy_regret": "0.5",
                "lo_obstacle": str(lo[e]),
                "signals": str(signals[e] - (signals[e - 1] if e else 0)),
                "signals_cumulative": str(signals[e]),
                "reached_goal": "1",
            }
            for e in range(len(lo))
        ]

    lone = raw(1, "per-robot", "robot_0", [10, 20, 40, 80], [0.1, 0.5, 0.8, 0.95])
    fleet = [r for i in range(8) for r in raw(8, "shared", f"robot_{i}", [5, 10, 15, 20], [0.1, 0.5, 0.92, 0.95])]
    rows = summary_rows(lone + fleet, [], [], 0.6)
    by = {r["robots"]: r for r in rows}
    assert by[1]["signals_to_90_per_robot"] == 40
    assert by[8]["signals_to_90_per_robot"] == 10
    assert by[8]["reached_90"] == 1.0
    assert by[1]["rohe"] == pytest.approx(4 / 80)
    table = target(rows)
    assert "| 0.25 | yes |" in table  # 10 signals against 40

    # Censored: a robot that never gets there within the run needs more than all it received.
    never = raw(1, "per-robot", "robot_0", [10, 20, 40, 80], [0.1, 0.5, 0.8, 0.85])
    rows = summary_rows(never + fleet, [], [], 0.6)
    by = {r["robots"]: r for r in rows}
    assert math.isnan(by[1]["signals_to_90_per_robot"])
    assert by[1]["reached_90"] == 0.0
    assert by[1]["signals_to_90_at_least"] == 80
    assert "| >= 80.0 +- 0.0 (reached 0%) | <= 0.12 | yes |" in target(rows)  # 10 against at least 80
    slow = [r for i in range(8) for r in raw(8, "shared", f"robot_{i}", [5, 10, 15, 20], [0.1, 0.5, 0.8, 0.85])]
    rows = summary_rows(never + slow, [], [], 0.6)
    assert "| - | open |" in target(rows)  # at least 20 against at least 80: the bounds do not decide
    rows = summary_rows(lone + slow, [], [], 0.6)
    assert "| >= 0.50 | NO |" in target(rows)  # at least 20 against exactly 40


def test_the_same_summary_with_one_job_two_jobs_or_dask(tmp_path: Path) -> None:
    flags = ["--robots", "1,2", "--competence", "shared", "--discovery", "shared,per-robot"]
    flags += ["--trials", "2", "--episodes", "3"]
    _study(tmp_path / "one", *flags, "--jobs", "1")
    _study(tmp_path / "two", *flags, "--jobs", "2")
    expected = (tmp_path / "one" / "summary.json").read_text()
    assert (tmp_path / "two" / "summary.json").read_text() == expected
    assert (tmp_path / "two" / "raw.csv").read_text() == (tmp_path / "one" / "raw.csv").read_text()
    distributed = pytest.importorskip("distributed", reason="the optional extra multicas[dask] is not installed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        address = str(cluster.scheduler_address).replace("tcp://", "dask://")
        _study(tmp_path / "dask", *flags, "--executor", address)
    assert (tmp_path / "dask" / "summary.json").read_text() == expected


def test_a_bad_list_is_a_usage_error(tmp_path: Path) -> None:
    assert main(["study", "shared-vs-per-robot", "--robots", "1,x", "--out", str(tmp_path)]) == 2


def test_a_fleet_larger_than_the_campus_fails_before_any_trial_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "s"
    assert main(["study", "shared-vs-per-robot", "--campus", "small", "--robots", "1,16", "--out", str(out)]) == 2
    assert "16 robots but campus 'small' has only 10 offices" in capsys.readouterr().err
    assert not (out / "raw.csv").exists()
