"""``multicas study operator-consistency --quick`` writes its pools, figures, raw CSV and summaries."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

from multicas.campus import load_campus
from multicas.cli import main
from operators.pool import load_pool
from studies.operator_consistency import conditions, pool_text


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("oc") / "oc"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert main(["study", "operator-consistency", "--quick", "--jobs", "2", "--out", str(out)]) == 0
    return out, buffer.getvalue()


def test_quick_study_writes_everything(quick: tuple[Path, str]) -> None:
    out, printed = quick
    for name in ("raw.csv", "summary.md", "summary.json", "heldout.png", "competence.png"):
        assert (out / name).is_file(), name
    assert len(list((out / "pools").glob("*.toml"))) == 3
    rows = json.loads((out / "summary.json").read_text())
    assert {r["operator_model"] for r in rows} == {"pooled", "per-operator", "mixture", "level0", "initial"}
    keys = {"condition", "operator_model", "heldout_logloss", "heldout_accuracy", "regret_end", "signals"}
    assert keys | {"false_features", "trials", "size", "share", "policy"} <= set(rows[0])
    learning = [r for r in rows if r["operator_model"] in ("pooled", "per-operator", "mixture")]
    assert all(r["heldout_logloss"] is not None and r["heldout_logloss"] > 0 for r in learning)
    summary = (out / "summary.md").read_text()
    assert "## Targets" in summary
    assert "wrote" in printed


def test_the_study_pools_are_pool_files_with_populations(tmp_path: Path) -> None:
    campus = load_campus("small")
    for condition in conditions("oat"):
        text = pool_text(condition, 0.05)
        assert "count = " in text
    big = next(c for c in conditions("oat") if c["size"] == 16)
    path = tmp_path / "pool16.toml"
    path.write_text(pool_text(big, 0.05), encoding="utf-8")
    pool = load_pool(path, campus)
    assert len(pool.operators) == 16
    assert sum(op.id.startswith("dissent_") for op in pool.operators) == 8
    assert len(conditions("full")) > len(conditions("oat"))
