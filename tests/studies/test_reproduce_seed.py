"""``multicas study reproduce-seed --quick`` writes every figure, the raw CSVs and the summary."""

from __future__ import annotations

import csv

from multicas.cli import main


def test_quick_reproduction_writes_figures_and_summary(tmp_path, capsys):
    out = tmp_path / "rs"
    assert main(["study", "reproduce-seed", "--quick", "--jobs", "1", "--out", str(out)]) == 0
    for name in ("raw.csv", "discoveries.csv", "summary.md", "competence_small.png", "cost_small.png"):
        assert (out / name).is_file(), name
    with (out / "raw.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    variants = {(r["experiment"], r["variant"]) for r in rows}
    assert variants == {("random", "modified"), ("random", "standard"), ("fixed", "modified"), ("fixed", "standard")}
    summary = (out / "summary.md").read_text()
    assert "Published figures" in summary
    assert "| small | random | modified |" in summary
    assert "pyCAS Exp 5" in summary
    assert "wrote" in capsys.readouterr().out


def test_plot_only_redraws_from_the_csvs(tmp_path):
    out = tmp_path / "rs"
    assert main(["study", "reproduce-seed", "--quick", "--jobs", "1", "--out", str(out)]) == 0
    (out / "competence_small.png").unlink()
    assert main(["study", "reproduce-seed", "--plot", "--out", str(out)]) == 0
    assert (out / "competence_small.png").is_file()
