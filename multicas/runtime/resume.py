"""Resume points: the whole learning state of a run after a finished episode, so that it can continue.

A run's results depend on the env (its random streams, traffic, tasks), every agent (its feedback log,
profiles, kappa, plans, random stream), the discovery engines (their logs, active features, random
streams), the operator pool's assignment state (rotation, counters) and the evaluator's record of the
states each robot visited. A :class:`ResumePoint` pickles all of it after an episode
(``resume.pkl``, written to a temporary file and renamed, so a crash leaves the previous point). The
objects a run rebuilds from its configuration (the campus, the authority the env asks) are stored by
name and put back when the point is loaded. Loading a point and running the remaining episodes gives
exactly the outputs of a run that was never interrupted; ``tests/multicas/runtime/test_runtime_resume.py`` checks it
byte for byte.

Points are written when it is cheap: after the first episode, after the last, and after any episode
once the time since the previous point is at least :data:`COST_FACTOR` times what writing the previous
one took (so they cost at most about 1/COST_FACTOR of the run). Resuming redoes the episodes after the
last point (at most a few); their rows and records are dropped first and come out identical.

A point is only read back by the multicas version that wrote it (pickles are code-version specific);
it is trusted data, as it lives in the user's own output folder.
"""

from __future__ import annotations

import io
import os
import pickle
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from multicas import __version__
from multicas.errors import ConfigError

FORMAT = 2
#: The first line of a resume point; anything else is refused before unpickling.
MAGIC = b"multicas resume point\n"
#: A point is written once the time since the last is at least this many times what the last one took.
COST_FACTOR = 20.0


def _mapping_proxy(data: dict[Any, Any]) -> MappingProxyType[Any, Any]:
    return MappingProxyType(data)


def _live_object(name: str) -> object:
    """Where a point names a live object; :class:`_Unpickler` resolves it to the run's own object."""
    raise pickle.UnpicklingError(f"the live object {name!r} can only be put back by load_point")


class _Pickler(pickle.Pickler):
    """Live objects are stored by name through ``reducer_override``, which the C pickler skips for ints, floats,
    strings and the other builtins (a ``persistent_id`` hook was called for every one of them: 250,000 calls
    per point of a 16-robot run, over half of its writing time)."""

    def __init__(self, file: io.BytesIO, live: Mapping[str, object]) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self._live = {id(obj): name for name, obj in live.items()}

    def reducer_override(self, obj: object) -> Any:
        name = self._live.get(id(obj))
        if name is not None:
            return _live_object, (name,)
        if type(obj) is MappingProxyType:
            return _mapping_proxy, (dict(obj),)
        return NotImplemented


class _Unpickler(pickle.Unpickler):
    def __init__(self, file: io.BytesIO, live: Mapping[str, object]) -> None:
        super().__init__(file)
        self._live = live

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == (__name__, "_live_object"):
            return self._live_object
        return super().find_class(module, name)

    def _live_object(self, name: object) -> object:
        if not isinstance(name, str) or name not in self._live:
            raise pickle.UnpicklingError(f"unknown live object {name!r}")
        return self._live[name]


@dataclass(slots=True)
class ResumePoint:
    """The state of a run after ``episode`` (see the module docstring)."""

    episode: int
    state: object


class ResumeWriter:
    """Writes resume points to ``path`` when they are cheap enough (see the module docstring).

    Args:
        path: the point's file.
        live: name -> object to store by name (rebuilt by the run, not pickled).
        last_episode: the run's last episode (always gets a point).
    """

    def __init__(self, path: Path, live: Mapping[str, object], last_episode: int) -> None:
        self.path = path
        self.live = dict(live)
        self.last_episode = last_episode
        self.written = 0
        self.seconds = 0.0
        self._last_cost = 0.0
        self._last_at: float | None = None

    def due(self, episode: int) -> bool:
        """Whether a point should follow ``episode``."""
        if self._last_at is None or episode == self.last_episode:
            return True
        return time.monotonic() - self._last_at >= COST_FACTOR * self._last_cost

    def write(self, point: ResumePoint) -> None:
        """Pickle and write ``point`` atomically."""
        started = time.monotonic()
        buffer = io.BytesIO()
        _Pickler(buffer, self.live).dump({"format": FORMAT, "version": __version__, "point": point})
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("wb") as fh:
            fh.write(MAGIC)
            fh.write(buffer.getbuffer())
            fh.flush()
        os.replace(tmp, self.path)
        done = time.monotonic()
        self._last_cost, self._last_at = done - started, done
        self.written += 1
        self.seconds += done - started


def load_point(path: Path, live: Mapping[str, object]) -> ResumePoint:
    """Read the resume point at ``path``, putting ``live`` objects back in place of their names.

    Raises:
        ConfigError: the file cannot be read or was written by another multicas version or format.
    """
    try:
        blob = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the resume point: {err}") from err
    if not blob.startswith(MAGIC):
        raise ConfigError(f"{path}: not a multicas resume point")
    try:
        data = _Unpickler(io.BytesIO(blob[len(MAGIC) :]), live).load()
    except Exception as err:  # unpickling a damaged file can raise almost anything
        raise ConfigError(f"{path}: cannot read the resume point: {type(err).__name__}: {err}") from err
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("point"), ResumePoint):
        raise ConfigError(f"{path}: not a multicas resume point")
    if data.get("version") != __version__:
        raise ConfigError(f"{path}: written by multicas {data.get('version')}, this is {__version__}; cannot resume")
    point: ResumePoint = data["point"]
    return point
