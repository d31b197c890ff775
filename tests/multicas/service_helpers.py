"""Feedback records and a stand-in for Algorithm 1, shared by the tests of the discovery service, its memory twin,
its CLI and the record encoders; how far a run in another process has got; any JSON value (the fuzz tests of
the total decoders)."""

from __future__ import annotations

from pathlib import Path

from hypothesis import strategies as st

from multicas.discovery.messages import FeatureUpdate
from multicas.feedback import FeedbackRecord

#: Complete feature values that fit every built-in campus (the CLI checks records against its campus).
DOOR = {
    "region": "b1",
    "size": "small",
    "color": "red",
    "mechanism": "push",
    "state": "closed",
    "time_of_day": "morning",
}
CROSSWALK = {"region": "r1", "visibility": "high", "street": "one_way", "traffic": "light", "time_of_day": "morning"}


def record(i: int, robot: str = "robot_0", run: str = "run") -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id(run, robot, i // 50, i),
        robot=robot,
        operator=f"op_{i % 3}",
        episode=i // 50,
        step=i % 50,
        action="open" if i % 2 else "cross",
        level=1 + i % 2,
        signal=("approve", "none")[i % 2] if i % 5 else ("disapprove", "override")[i % 2],
        features=DOOR | {"size": ("small", "large")[i // 2 % 2]} if i % 2 else CROSSWALK,
        run=run,
    )


class Algorithm:
    """A stand-in for Algorithm 1: accepts one feature after every episode with a disapproval."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, int]] = []
        self.version = 0

    def __call__(self, episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        self.calls.append((episode, len(records)))
        if episode % 2:
            return None
        self.version += 1
        return FeatureUpdate(
            version=self.version, active={"door": ("region", "size")}, episode=episode, added=("size",)
        )


def episodes_written(out: Path, robots: int = 2) -> int:
    """Episodes a run of ``robots`` robots has written to ``out/metrics.csv`` so far (one row per robot)."""
    path = out / "metrics.csv"
    return max(len(path.read_text(encoding="utf-8").splitlines()) - 1, 0) // robots if path.is_file() else 0


#: Any small JSON value (nested lists and objects of scalars), for the decoders that must be total.
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=20,
)
