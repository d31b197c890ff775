"""Golden runs: short fixed-seed runs whose ``metrics.csv`` and ``discoveries.csv`` are stored in the tests.

They pin the behaviour of the whole loop (env, agents, profiles, discovery, metrics) through refactors:
a change that alters any number fails here. When a change *means* to alter results, regenerate the files
deliberately (``python tests/multicas/test_golden_run.py``) and say why in the commit message.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from multicas.runtime import RunConfig, run

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden"

#: name -> the run; small enough to take a few seconds, long enough to add features by discovery.
CASES: dict[str, RunConfig] = {
    "counts": RunConfig(
        campus="small", pool="default", robots=2, episodes=20, seed=3, profile="counts", transport="memory"
    ),
    "ga2m": RunConfig(
        campus="small", pool="default", robots=2, episodes=22, seed=1, profile="ga2m", transport="memory"
    ),
}
FILES = ("metrics.csv", "discoveries.csv")


def _run_into(name: str, out: Path) -> None:
    config = CASES[name]
    run(
        RunConfig(**{**{f: getattr(config, f) for f in config.__dataclass_fields__}, "out": str(out)}),
        progress=False,
        name=f"golden-{name}",
    )


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_fixed_seed_run_is_byte_identical_to_its_golden_files(name: str, tmp_path: Path) -> None:
    _run_into(name, tmp_path)
    for file in FILES:
        expected = (GOLDEN / name / file).read_text(encoding="utf-8")
        actual = (tmp_path / file).read_text(encoding="utf-8")
        assert actual == expected, f"{name}/{file} changed: regenerate deliberately if the change means it"


def test_the_golden_runs_discover_something() -> None:
    """A golden that never reaches discovery would pin much less than it seems to."""
    for name in CASES:
        lines = (GOLDEN / name / "discoveries.csv").read_text(encoding="utf-8").splitlines()
        assert len(lines) >= 2, name


if __name__ == "__main__":
    import shutil
    import tempfile

    for case in sys.argv[1:] or sorted(CASES):
        target = GOLDEN / case
        target.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as folder:  # a run writes only into a folder of its own
            _run_into(case, Path(folder) / "run")
            for file in FILES:
                shutil.copyfile(Path(folder) / "run" / file, target / file)
        print(f"wrote {target}")
