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
reason (the receiver counts it and goes on). The observations a message carries are
:mod:`multicas.runtime.observations`. Every agent process decodes a step message and the world an act reply
of every process each step: those of the usual shape (a step with its round, observations and live robots
only; an act without records or starts) are checked in line (:func:`_plain_step`, :func:`_plain_act`), with
the full decoder's result; anything else, a bad message included, goes to the full decoder and its reasons.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from multicas.errors import ConfigError, TransportError
from multicas.feedback import COMPACT_JSON, FeedbackRecord
from multicas.messages import SCHEMA_VERSION, decode_record, encode_message, encode_record, message_field
from multicas.runtime.evaluation import PlanReport
from multicas.runtime.fleet_wire import check_tables
from multicas.runtime.observations import checked_id, known_id, total
from multicas.runtime.plan_wire import decode_report, reports_field
from multicas.types import N_ACTIONS, N_LEVELS
from multicas.validation import MAX_COUNTER, RecordRules

WORLD_KIND = "world_step"
REPLY_KIND = "agent_reply"
WORLD_KINDS = ("welcome", "reset", "step", "end", "finish")
REPLY_KINDS = ("join", "ready", "act")
#: The env actions: domain action x levels.
N_ENV_ACTIONS = N_ACTIONS * N_LEVELS
#: The keys of a step message as the world sends most of them (:func:`_plain_step`), and of an act reply
#: without records or starts (:func:`_plain_act`).
_STEP_KEYS = frozenset({"schema", "type", "kind", "round", "robots", "live"})
_ACT_KEYS = frozenset({"schema", "type", "kind", "proc", "round", "actions"})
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
        live_ones = set(self.live)
        for proc, robots in procs.items():
            own = {a: self.robots[a] for a in robots if a in self.robots}
            live = [a for a in robots if a in live_ones]
            if skip_empty and not (own or live or self.fleet):
                continue
            updates = {a: self.updates[a] for a in robots if a in self.updates}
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
        return COMPACT_JSON.encode(own).encode()

    @classmethod
    def from_json(cls, payload: bytes | str) -> WorldMessage:
        """Decode a world message; TransportError with the reason."""
        return total(WORLD_KIND, cls._decode, payload)

    @classmethod
    def _decode(cls, payload: bytes | str) -> WorldMessage:
        kind = WORLD_KIND
        data = _decode_message(payload, kind)
        plain = _plain_step(data)
        if plain is not None:
            return plain
        what = _choice(message_field(data, kind, "kind", str), WORLD_KINDS, f"{kind}: kind")
        robots = _mapping(message_field(data, kind, "robots", dict), f"{kind}: robots")
        updates = _mapping(_optional(data, kind, "updates", dict, {}), f"{kind}: updates")
        procs = {
            checked_id(p, "proc"): _ids(v, f"{kind}: procs")
            for p, v in _optional(data, kind, "procs", dict, {}).items()
        }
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
        return total(REPLY_KIND, cls._decode, payload, rules)

    @classmethod
    def _decode(cls, payload: bytes | str, rules: RecordRules | None) -> AgentReply:
        kind = REPLY_KIND
        data = _decode_message(payload, kind)
        plain = _plain_act(data)
        if plain is not None:
            return plain
        actions = {}
        for robot, action in message_field(data, kind, "actions", dict).items():
            if type(action) is not int or not 0 <= action < N_ENV_ACTIONS:
                raise TransportError(f"{kind}: action of {robot!r} must be an integer in 0..{N_ENV_ACTIONS - 1}")
            actions[checked_id(robot, "robot")] = action
        starts = {
            robot: decode_report(start, f"{kind}: starts.{robot[:40]}")
            for robot, start in _mapping(_optional(data, kind, "starts", dict, {}), f"{kind}: starts").items()
        }
        return cls(
            kind=_choice(message_field(data, kind, "kind", str), REPLY_KINDS, f"{kind}: kind"),
            proc=checked_id(message_field(data, kind, "proc", str), "proc"),
            round=_count(message_field(data, kind, "round", int), f"{kind}: round"),
            robots=_ids(_optional(data, kind, "robots", list, []), f"{kind}: robots"),
            actions=actions,
            records=_records(_optional(data, kind, "records", list, []), rules),
            starts=starts,
        )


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


def _usual(data: dict[str, Any], keys: frozenset[str], kind: str) -> bool:
    """Whether ``data`` has exactly ``keys``, is of ``kind`` and has a round the full decoder accepts."""
    number = data.get("round")
    return data.keys() == keys and data["kind"] == kind and type(number) is int and 0 <= number <= MAX_COUNTER


def _plain_step(data: dict[str, Any]) -> WorldMessage | None:
    """A step message of the usual shape (kind, round, robots and live, nothing else) decoded in line, or None
    for any other message and for anything the full decoder might refuse (it then decides, with its reason).
    Every agent process decodes one every step: this is the same result without a call per field."""
    if not _usual(data, _STEP_KEYS, "step"):
        return None
    robots, live = data["robots"], data["live"]
    if type(robots) is not dict or type(live) is not list:
        return None
    try:
        for robot, item in robots.items():
            if type(item) is not dict or type(robot) is not str:
                return None
            known_id(robot, "robot")
        for robot in live:
            if type(robot) is not str:
                return None
            known_id(robot, "id")
    except ValueError:
        return None
    return WorldMessage(kind="step", round=data["round"], robots=robots, live=tuple(live))


def _plain_act(data: dict[str, Any]) -> AgentReply | None:
    """An act reply without records or starts decoded in line, or None (as :func:`_plain_step`): the world
    decodes one per agent process every step."""
    if not _usual(data, _ACT_KEYS, "act"):
        return None
    proc, actions = data["proc"], data["actions"]
    if type(proc) is not str or type(actions) is not dict:
        return None
    try:
        known_id(proc, "proc")
        for robot, action in actions.items():
            if type(robot) is not str or type(action) is not int or not 0 <= action < N_ENV_ACTIONS:
                return None
            known_id(robot, "robot")
    except ValueError:
        return None
    return AgentReply(kind="act", proc=proc, round=data["round"], actions=actions)


def _choice(value: str, allowed: Sequence[str], where: str) -> str:
    if value not in allowed:
        raise TransportError(f"{where} must be one of {', '.join(allowed)}, got {value[:40]!r}")
    return value


def _count(value: int, where: str) -> int:
    if not 0 <= value <= MAX_COUNTER:
        raise TransportError(f"{where} is outside 0..{MAX_COUNTER}")
    return value


def _ids(value: list[Any], where: str) -> tuple[str, ...]:
    try:
        return tuple(checked_id(v, "id") for v in value)
    except ValueError as err:
        raise TransportError(f"{where}: {err}") from None


def _mapping(value: dict[str, Any], where: str) -> dict[str, dict[str, Any]]:
    out = {}
    for key, item in value.items():
        if not isinstance(item, dict):
            raise TransportError(f"{where}: the entry of {key[:40]!r} must be an object")
        try:
            out[checked_id(key, "robot")] = item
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
