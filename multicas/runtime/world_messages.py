"""The messages between ``multicas world`` and ``multicas agent`` processes, with total decoders.

Each round the world sends every agent process a :class:`WorldMessage` of its own on
``multicas/{run}/world/step/{proc}``, carrying the observations of that process's robots, keyed by robot
(and, at the end of an episode and the start of the next, the fleet-wide profiles the world fitted on every
robot's records: :mod:`multicas.runtime.fleet_wire`); each agent process answers with one
:class:`AgentReply` on ``multicas/{run}/world/action/{proc}`` carrying the actions (and the records,
scores, baselines) of all its robots. A process thus decodes its own robots' observations only, and an
agent's identity reads no other robot's observations (the access control says so too). ``round`` numbers
every message that expects replies; a reply for another round is stale.

Kinds of world message: ``welcome`` (the run's settings and which process drives which robots), ``reset``
(an execution starts: poses, goals, tasks, feature updates to apply first), ``step`` (the outcome of the
last step and who acts next), ``end`` (the episode is over: refit and update kappa), ``finish`` (the run
is over). Kinds of reply: ``join`` (a process offers its robots), ``ready``, ``act``.

Every decoder is total: any bytes decode or raise :class:`~multicas.errors.TransportError` with a one-line
reason (the receiver counts it and goes on).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar, cast

from multicas.errors import ConfigError, TransportError
from multicas.feedback import KIND_OF_ACTION, FeedbackRecord
from multicas.messages import SCHEMA_VERSION, decode_record, encode_message, encode_record, message_field
from multicas.runtime.evaluation import PlanReport
from multicas.runtime.fleet_wire import check_tables
from multicas.runtime.plan_wire import decode_report, reports_field
from multicas.types import ACTIONS, N_ACTIONS, N_LEVELS, AnswerStatus, Signal, StepInfo
from multicas.validation import MAX_COUNTER, RecordRules, is_clean, text_map, validate_id

WORLD_KIND = "world_step"
REPLY_KIND = "agent_reply"
WORLD_KINDS = ("welcome", "reset", "step", "end", "finish")
REPLY_KINDS = ("join", "ready", "act")
#: The env actions: domain action x levels.
N_ENV_ACTIONS = N_ACTIONS * N_LEVELS
_STATUSES = frozenset(s.value for s in AnswerStatus)
_SIGNALS = frozenset(s.value for s in Signal)
T = TypeVar("T")
#: The largest world message or reply (a step message carries about 350 bytes per robot).
MAX_MESSAGE_BYTES = 1024 * 1024


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldMessage:
    """What the world sends every agent process (see the module docstring).

    ``robots`` maps robot -> its reset or step observation (plain JSON values); ``fleet`` holds the
    fleet-wide profiles the world fitted (JSON objects, checked against the campus by the agent process:
    :func:`multicas.runtime.fleet_wire.decode_tables`).
    """

    kind: str
    round: int = 0
    robots: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    live: tuple[str, ...] = ()
    fleet: tuple[dict[str, Any], ...] = ()
    episode: int = 0
    trial: int = 0
    number: int = 0
    checkpoint: bool = False
    updates: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    run: str = ""
    config: Mapping[str, Any] = field(default_factory=dict)
    procs: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def to_json(self) -> bytes:
        """Encode (the message as it is: :meth:`encode_for` encodes the parts of several processes)."""
        return self._shared_json()[:-1] + b"," + self._own_json(self.robots, self.live, self.updates)[1:]

    def encode_for(self, procs: Mapping[str, Sequence[str]], *, skip_empty: bool = False) -> dict[str, bytes]:
        """Each process's message, encoded: the observations, liveness and updates of its own robots only
        (``procs``: process -> its robots), and what every process gets (the fleet's tables), encoded once.
        ``skip_empty``: leave out a process with nothing in its part and no tables."""
        shared = self._shared_json()[:-1] + b","
        out = {}
        for proc, robots in procs.items():
            mine = set(robots)
            own = {a: o for a, o in self.robots.items() if a in mine}
            live = [a for a in self.live if a in mine]
            if skip_empty and not (own or live or self.fleet):
                continue
            updates = {a: u for a, u in self.updates.items() if a in mine}
            out[proc] = shared + self._own_json(own, live, updates)[1:]
        return out

    def _shared_json(self) -> bytes:
        """The fields every process gets; those at their default are left out (a step message carries its
        kind, round and observations only, and is decoded by every agent process every step)."""
        body: dict[str, Any] = {"kind": self.kind, "round": self.round}
        if self.fleet:
            body["fleet"] = list(self.fleet)
        body.update((k, v) for k, v in (("episode", self.episode), ("trial", self.trial), ("number", self.number)) if v)
        if self.checkpoint:
            body["checkpoint"] = True
        if self.run:
            body["run"] = self.run
        if self.config:
            body["config"] = self.config
        if self.procs:
            body["procs"] = {k: list(v) for k, v in self.procs.items()}
        shared = encode_message(WORLD_KIND, body)
        if len(shared) > MAX_MESSAGE_BYTES // 2:  # an agent would refuse it: say so here, once, and stop
            raise ConfigError(
                f"a world {self.kind} message would be {len(shared)} bytes before its robots' part, over half the "
                f"{MAX_MESSAGE_BYTES}-byte limit ({len(self.fleet)} fleet tables: the campus has too many contexts)"
            )
        return shared

    @staticmethod
    def _own_json(robots: Mapping[str, Any], live: Sequence[str], updates: Mapping[str, Any]) -> bytes:
        own = {"robots": robots, "live": list(live), **({"updates": updates} if updates else {})}
        return json.dumps(own, separators=(",", ":")).encode()

    @classmethod
    def from_json(cls, payload: bytes | str) -> WorldMessage:
        """Decode a world message; TransportError with the reason."""
        return _total(WORLD_KIND, lambda: cls._decode(payload))

    @classmethod
    def _decode(cls, payload: bytes | str) -> WorldMessage:
        kind = WORLD_KIND
        data = _decode_message(payload, kind)
        what = _choice(message_field(data, kind, "kind", str), WORLD_KINDS, f"{kind}: kind")
        robots = _mapping(message_field(data, kind, "robots", dict), f"{kind}: robots")
        updates = _mapping(_optional(data, kind, "updates", dict, {}), f"{kind}: updates")
        procs = {_id(p, "proc"): _ids(v, f"{kind}: procs") for p, v in _optional(data, kind, "procs", dict, {}).items()}
        return cls(
            kind=what,
            round=_count(message_field(data, kind, "round", int), f"{kind}: round"),
            robots=robots,
            live=_ids(message_field(data, kind, "live", list), f"{kind}: live"),
            fleet=check_tables(_optional(data, kind, "fleet", list, []), f"{kind}: fleet"),
            episode=_count(_optional(data, kind, "episode", int, 0), f"{kind}: episode"),
            trial=_count(_optional(data, kind, "trial", int, 0), f"{kind}: trial"),
            number=_count(_optional(data, kind, "number", int, 0), f"{kind}: number"),
            checkpoint=_optional(data, kind, "checkpoint", bool, False),
            updates=updates,
            run=_optional(data, kind, "run", str, ""),
            config=_optional(data, kind, "config", dict, {}),
            procs=procs,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentReply:
    """What an agent process answers (see the module docstring).

    ``starts`` maps robot -> what it says of its start (its plan, V(s0), its features), which the world
    scores against the truth (:mod:`multicas.runtime.plan_wire`).
    """

    kind: str
    proc: str
    round: int = 0
    robots: tuple[str, ...] = ()
    actions: Mapping[str, int] = field(default_factory=dict)
    records: tuple[FeedbackRecord, ...] = ()
    starts: Mapping[str, PlanReport] = field(default_factory=dict)

    def to_json(self) -> bytes:
        """Encode (records as their own JSON text)."""
        body: dict[str, Any] = {"kind": self.kind, "proc": self.proc, "round": self.round}
        if self.robots:
            body["robots"] = list(self.robots)
        body["actions"] = dict(self.actions)
        if self.records:
            body["records"] = [encode_record(r).decode("utf-8") for r in self.records]
        if self.starts:
            body["starts"] = reports_field(self.starts)
        return encode_message(REPLY_KIND, body)

    @classmethod
    def from_json(cls, payload: bytes | str, rules: RecordRules | None = None) -> AgentReply:
        """Decode and check a reply (records against ``rules`` too); TransportError with the reason."""
        return _total(REPLY_KIND, lambda: cls._decode(payload, rules))

    @classmethod
    def _decode(cls, payload: bytes | str, rules: RecordRules | None) -> AgentReply:
        kind = REPLY_KIND
        data = _decode_message(payload, kind)
        actions = {}
        for robot, action in message_field(data, kind, "actions", dict).items():
            if type(action) is not int or not 0 <= action < N_ENV_ACTIONS:
                raise TransportError(f"{kind}: action of {robot!r} must be an integer in 0..{N_ENV_ACTIONS - 1}")
            actions[_id(robot, "robot")] = action
        starts = {
            robot: decode_report(start, f"{kind}: starts.{robot[:40]}")
            for robot, start in _mapping(_optional(data, kind, "starts", dict, {}), f"{kind}: starts").items()
        }
        return cls(
            kind=_choice(message_field(data, kind, "kind", str), REPLY_KINDS, f"{kind}: kind"),
            proc=_id(message_field(data, kind, "proc", str), "proc"),
            round=_count(message_field(data, kind, "round", int), f"{kind}: round"),
            robots=_ids(_optional(data, kind, "robots", list, []), f"{kind}: robots"),
            actions=actions,
            records=_records(_optional(data, kind, "records", list, []), rules),
            starts=starts,
        )


def reset_observation(pose: Sequence[Any], globals_: Mapping[str, str], task: tuple[str, str], goal: Any) -> dict:
    """A robot's observation at a reset, as a world message carries it."""
    return {"pose": _pose_out(pose), "globals": dict(globals_), "task": list(task), "goal": [int(g) for g in goal]}


def step_observation(info: Mapping[str, Any], reward: float, executed: int) -> dict:
    """A robot's observation after a step (``executed``: the env action the world applied for it).

    The episode's globals came with the reset (they do not change within an episode); the features where
    the robot acted come only with an obstacle action (``open``, ``cross``: the only ones a record holds).
    """
    status = info["status"]
    return {
        "pose": _pose_out(info["pose"]),
        "status": None if status is None else str(status.value),
        "signal": None if info["signal"] is None else str(info["signal"]),
        "operator": info["operator"],
        "action": info["action"],
        "level": int(info["level"]),
        "features": dict(info["features"]) if info["action"] in KIND_OF_ACTION else {},
        "step": int(info["step"]),
        "waited": bool(info["waited"]),
        "at_goal": bool(info["at_goal"]),
        "reward": float(reward),
        "executed": int(executed),
    }


def decode_reset(data: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A reset observation as the agent's ResetInfo (plus ``task``); TransportError with the reason."""
    return _total(where, lambda: _decode_reset(data, where))


def _decode_reset(data: Mapping[str, Any], where: str) -> dict[str, Any]:
    task = data.get("task")
    goal = data.get("goal")
    if not isinstance(task, list) or len(task) != 2 or not all(isinstance(t, str) and is_clean(t) for t in task):
        raise TransportError(f"{where}: task must be [start office, goal office]")
    if not isinstance(goal, list) or len(goal) != 2 or not all(type(g) is int and 0 <= g < 10_000 for g in goal):
        raise TransportError(f"{where}: goal must be [row, col]")
    return {
        "pose": _pose_in(data.get("pose"), where),
        "globals": text_map(data.get("globals"), f"{where}: globals"),
        "task": (task[0], task[1]),
        "goal": (goal[0], goal[1]),
    }


def decode_step(
    data: Mapping[str, Any], where: str, globals_: Mapping[str, str] | None = None
) -> tuple[StepInfo, float]:
    """A step observation as the agent's StepInfo (with the episode's ``globals_``) and the reward;
    TransportError with the reason."""
    return _total(where, lambda: _decode_step(data, where, globals_ or {}))


def _decode_step(data: Mapping[str, Any], where: str, globals_: Mapping[str, str]) -> tuple[StepInfo, float]:
    status, signal, operator, action = (data.get(k) for k in ("status", "signal", "operator", "action"))
    if status is not None and status not in _STATUSES:
        raise TransportError(f"{where}: unknown status {status!r}")
    if signal is not None and signal not in _SIGNALS:
        raise TransportError(f"{where}: unknown signal {signal!r}")
    if operator is not None:
        operator = _id(operator, "operator")
    if action not in ACTIONS:
        raise TransportError(f"{where}: unknown action {action!r}")
    ints = {k: data.get(k) for k in ("level", "step", "executed")}
    for k, v in ints.items():
        if type(v) is not int or not 0 <= v <= MAX_COUNTER:
            raise TransportError(f"{where}: {k} must be a counter")
    flags = {k: data.get(k) for k in ("waited", "at_goal")}
    if not all(isinstance(v, bool) for v in flags.values()):
        raise TransportError(f"{where}: waited and at_goal must be booleans")
    info = {
        "pose": _pose_in(data.get("pose"), where),
        "globals": dict(globals_),
        "status": None if status is None else AnswerStatus(status),
        "signal": None if signal is None else Signal(signal),
        "operator": operator,
        "action": action,
        "level": ints["level"],
        "cost": {"domain": 0.0, "autonomy": 0.0, "human": 0.0},
        "features": text_map(data.get("features"), f"{where}: features"),
        "step": ints["step"],
        "executed": ints["executed"],
        **flags,
    }
    # Every key of StepInfo is set above (with its value checked), plus the step's `executed` count.
    return cast(StepInfo, info), _number(data.get("reward"), f"{where}: reward")


def _total(kind: str, decode: Callable[[], T]) -> T:
    """``decode()``, with every error of a malformed value turned into a one-line TransportError."""
    try:
        return decode()
    except TransportError:
        raise
    except (ValueError, TypeError, AttributeError, KeyError, IndexError, RecursionError) as err:
        raise TransportError(f"{kind}: {type(err).__name__}: {str(err)[:200]}") from None


@functools.lru_cache(maxsize=4096)
def _known_id(value: str, what: str) -> str:
    return validate_id(value, what)


def _id(value: object, what: str) -> str:
    """:func:`~multicas.validation.validate_id`, remembered for the ids that come back every step."""
    if not isinstance(value, str):
        return validate_id(value, what)
    return _known_id(value, what)


def _optional(data: Mapping[str, Any], kind: str, name: str, types: type, default: Any) -> Any:
    """:func:`~multicas.messages.message_field`, or ``default`` when the message leaves the field out."""
    return message_field(data, kind, name, types) if name in data else default


def _decode_message(payload: bytes | str, kind: str) -> dict[str, Any]:
    """Parse a message of at most :data:`MAX_MESSAGE_BYTES` and check its schema and type.

    Unlike :func:`multicas.messages.decode_message` it lets the JSON parser itself refuse deep nesting
    (RecursionError, caught) instead of scanning the text first: a step message of many robots holds
    more brackets than that scan lets pass cheaply, and it is decoded by every agent process every step.
    """
    if isinstance(payload, str):
        payload = payload.encode("utf-8", "surrogatepass")
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise TransportError(f"{kind}: payload must be bytes or text")
    if len(payload) > MAX_MESSAGE_BYTES:
        raise TransportError(f"{kind}: payload of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        data = json.loads(bytes(payload).decode("utf-8"))
    except UnicodeDecodeError:
        raise TransportError(f"{kind}: payload is not UTF-8") from None
    except json.JSONDecodeError as err:
        raise TransportError(f"{kind}: not JSON ({err.msg} at char {err.pos})") from None
    except (ValueError, RecursionError) as err:
        raise TransportError(f"{kind}: not usable JSON ({type(err).__name__})") from None
    if not isinstance(data, dict):
        raise TransportError(f"{kind}: expected a JSON object")
    if data.get("schema") != SCHEMA_VERSION:
        raise TransportError(f"{kind}: unsupported schema {str(data.get('schema'))[:20]!r} (expected {SCHEMA_VERSION})")
    if data.get("type") != kind:
        raise TransportError(f"{kind}: message type is {str(data.get('type'))[:40]!r}")
    return data


def _pose_out(pose: Sequence[Any]) -> list[Any]:
    return [int(pose[0]), int(pose[1]), int(pose[2]), str(pose[3])]


def _pose_in(value: object, where: str) -> tuple[int, int, int, str]:
    if (
        not isinstance(value, list)
        or len(value) != 4
        or not all(type(v) is int and -1 <= v < 10_000 for v in value[:3])
        or not isinstance(value[3], str)
        or not is_clean(value[3])
    ):
        raise TransportError(f"{where}: pose must be [row, col, heading, dynamic value]")
    return (value[0], value[1], value[2], value[3])


def _choice(value: str, allowed: Sequence[str], where: str) -> str:
    if value not in allowed:
        raise TransportError(f"{where} must be one of {', '.join(allowed)}, got {value[:40]!r}")
    return value


def _count(value: int, where: str) -> int:
    if not 0 <= value <= MAX_COUNTER:
        raise TransportError(f"{where} is outside 0..{MAX_COUNTER}")
    return value


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TransportError(f"{where} must be a number")
    number = float(value)
    if math.isinf(number) and number < 0:
        raise TransportError(f"{where} must not be -inf")
    return number


def _ids(value: list[Any], where: str) -> tuple[str, ...]:
    try:
        return tuple(_id(v, "id") for v in value)
    except ValueError as err:
        raise TransportError(f"{where}: {err}") from None


def _mapping(value: dict[str, Any], where: str) -> dict[str, dict[str, Any]]:
    out = {}
    for key, item in value.items():
        if not isinstance(item, dict):
            raise TransportError(f"{where}: the entry of {key[:40]!r} must be an object")
        try:
            out[_id(key, "robot")] = item
        except ValueError as err:
            raise TransportError(f"{where}: {err}") from None
    return out


def _records(value: list[Any], rules: RecordRules | None) -> tuple[FeedbackRecord, ...]:
    records = []
    for item in value:
        if not isinstance(item, str):
            raise TransportError("records must be JSON texts")
        records.append(decode_record(item, rules))
    return tuple(records)
