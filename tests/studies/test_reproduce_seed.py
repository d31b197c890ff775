"""``multicas study reproduce-seed --quick`` writes every figure, the raw CSVs and the summary."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import pytest

from multicas.cli import main
from studies.reproduce_seed import _found


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One quick run of the study for every test here (it takes most of a minute), and what it printed."""
    out = tmp_path_factory.mktemp("rs") / "rs"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert main(["study", "reproduce-seed", "--quick", "--jobs", "2", "--out", str(out)]) == 0
    return out, buffer.getvalue()


def test_quick_reproduction_writes_figures_and_summary(quick: tuple[Path, str]) -> None:
    out, printed = quick
    for name in ("raw.csv", "discoveries.csv", "summary.md", "summary.json", "competence_small.png", "cost_small.png"):
        assert (out / name).is_file(), name
    with (out / "raw.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    variants = {(r["experiment"], r["variant"]) for r in rows}
    assert variants == {
        (e, v) for e in ("random", "fixed") for v in ("modified", "standard", "level0", "initial", "oracle")
    }
    summary = (out / "summary.md").read_text()
    assert "Published figures" in summary
    assert "| small | random | modified | ga2m |" in summary
    assert "pyCAS Exp 5" in summary
    assert "wrote" in printed
    table = json.loads((out / "summary.json").read_text())
    assert {(r["experiment"], r["cas"]) for r in table} == variants
    keys = {
        "campus",
        "experiment",
        "cas",
        "trials",
        "lo_all_end",
        "lo_obstacle_end",
        "regret_end",
        "signals",
        "cost_error_end",
        "causal_trials",
        "distractor_trials",
        "profile",
    }
    for row in table:
        assert keys <= set(row), row
        assert row["trials"] == 2
        assert 0.0 <= row["lo_obstacle_end"] <= 1.0
        assert 0 <= row["causal_trials"] <= row["trials"]
    by = {(r["experiment"], r["cas"]): r for r in table}
    # The oracle is chi: no regret, every obstacle state at its competence level; the baselines never learn.
    assert by[("random", "oracle")]["regret_end"] == 0.0
    assert by[("random", "oracle")]["lo_obstacle_end"] == 1.0
    assert by[("random", "level0")]["signals"] == 0
    assert by[("random", "modified")]["profile"] == "ga2m"
    assert by[("random", "level0")]["profile"] == "none"


def test_plot_only_redraws_from_the_csvs(quick: tuple[Path, str]) -> None:
    out, _ = quick
    (out / "competence_small.png").unlink()
    (out / "summary.json").unlink()
    assert main(["study", "reproduce-seed", "--plot", "--out", str(out)]) == 0
    assert (out / "competence_small.png").is_file()
    assert json.loads((out / "summary.json").read_text())


def test_a_feature_dropped_later_counts_as_a_distractor_ever_but_not_at_the_end() -> None:
    def row(trial: str, episode: int, features: str, removed: str = "") -> dict[str, str]:
        return {
            "campus": "c",
            "experiment": "random",
            "variant": "modified",
            "trial": trial,
            "episode": str(episode),
            "obstacle": "door",
            "features": features,
            "removed": removed,
        }

    # Trial 0 took colour with mechanism, then size, which made colour redundant; trial 1 kept colour.
    disc = [row("0", 115, "size", "color"), row("0", 16, "color+mechanism"), row("1", 20, "color+mechanism")]
    ever, end = _found(disc, "c", "random", "modified")
    assert ever["0"]["door"] == {"color", "mechanism", "size"}
    assert end["0"]["door"] == {"mechanism", "size"}  # in episode order, whatever the rows' order
    assert end["1"]["door"] == ever["1"]["door"] == {"color", "mechanism"}
    # Rows written before the column existed have no "removed": nothing is dropped.
    old = [{k: v for k, v in row("2", 5, "size+mechanism").items() if k != "removed"}]
    assert _found(old, "c", "random", "modified")[1]["2"]["door"] == {"size", "mechanism"}


def test_the_causal_set_is_the_study_s_pool_s(quick: tuple[Path, str], tmp_path: Path) -> None:
    # Redraw the quick study's summary as if it had run the default pool of three operators: its causal
    # set is read from that pool file (op_daytime's rule adds time of day), and the summary names it.
    out, _ = quick
    copy = tmp_path / "rs"
    copy.mkdir()
    for name in ("raw.csv", "discoveries.csv"):
        (copy / name).write_bytes((out / name).read_bytes())
    settings = json.loads((out / "study.json").read_text())
    assert settings["pool"] == "paper"
    (copy / "study.json").write_text(json.dumps({**settings, "pool": "default"}))
    assert main(["study", "reproduce-seed", "--plot", "--out", str(copy)]) == 0
    summary = (copy / "summary.md").read_text()
    assert "from the pool file `default`" in summary
    table = json.loads((copy / "summary.json").read_text())
    assert {row["pool"] for row in table} == {"default"}
    assert "time_of_day" in table[0]["causal_set"]
    assert "time_of_day" not in json.loads((out / "summary.json").read_text())[0]["causal_set"]


def test_a_broken_pool_fails_before_any_trial(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    broken = tmp_path / "pool.toml"
    broken.write_text('[pool]\nassignment = "round_robin"\n[[operator]]\nid = "x"\nnoise = "loud"\n')
    out = tmp_path / "out"
    assert main(["study", "reproduce-seed", "--pool", str(broken), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "pool.toml" in err[0]
    assert not out.exists()  # nothing written: the pool is checked before the output folder is made
