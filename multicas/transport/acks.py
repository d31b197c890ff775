"""Acknowledged record streams: what lets a robot know its records are in the store, and resend the rest.

Each :class:`~multicas.transport.records.RecordPublisher` is one *stream*: a random stream id and a
sequence number per record (0, 1, 2, ...). Every record's Zenoh attachment is ``stream:seq:acked``
(ASCII), where ``acked`` is the highest sequence number the publisher knows to be stored with every
earlier one (-1 at first). The discovery service, after each committed batch, publishes on
``multicas/{run}/acks/{robot}`` a ``record_ack`` message per stream it touched::

    {"schema": 1, "type": "record_ack", "stream": "3f9a0c1b2d4e", "acked": 41, "rejected": 0, "reason": ""}

meaning "every record of this stream up to 41 is stored (or was rejected, counted in ``rejected``)".
The publisher forgets acknowledged records and resends the others when they stay unacknowledged, or at
once when the discovery service's liveliness token comes back (a restart). A restarted service learns
where each stream stands from the ``acked`` field of the stream's next record, since the store, not
the service, holds the records. Storing is idempotent by record id, so a resent record that was stored
already costs nothing but the trip.

:class:`AckTracker` is the service's side: per stream the highest contiguous sequence number processed
and the processed ones above it (bounded).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from multicas.errors import TransportError
from multicas.messages import decode_message, encode_message, message_field
from multicas.validation import clean_text

ACK_KIND = "record_ack"
#: Sequence numbers beyond this are refused (a stream would need centuries to get there).
MAX_SEQ = 2**62
_STREAM_CHARS = frozenset("0123456789abcdef")
_STREAM_LENGTH = 12


def new_stream_id(token: bytes) -> str:
    """A stream id from random bytes (12 lower-case hex digits)."""
    return token.hex()[:_STREAM_LENGTH].ljust(_STREAM_LENGTH, "0")


def is_stream_id(value: object) -> bool:
    """Whether ``value`` looks like a stream id of :func:`new_stream_id`."""
    return isinstance(value, str) and len(value) == _STREAM_LENGTH and set(value) <= _STREAM_CHARS


def format_attachment(stream: str, seq: int, acked: int) -> bytes:
    """The attachment of one record: ``stream:seq:acked``."""
    return f"{stream}:{seq}:{acked}".encode("ascii")


def parse_attachment(raw: bytes | None) -> tuple[str, int, int] | None:
    """(stream, seq, acked) of an attachment, or None if it is missing or malformed (never raises)."""
    if raw is None or len(raw) > 64:
        return None
    parts = raw.split(b":")
    if len(parts) != 3:
        return None
    # Only the digits format_attachment writes: int() alone would take " 1", "+1" and "1_0" as well.
    if not parts[1].isdigit() or not (parts[2].isdigit() or parts[2] == b"-1"):
        return None
    try:
        stream = parts[0].decode("ascii")
        seq, acked = int(parts[1]), int(parts[2])
    except (UnicodeDecodeError, ValueError):
        return None
    if not is_stream_id(stream) or not 0 <= seq <= MAX_SEQ or not -1 <= acked < seq:
        return None
    return stream, seq, acked


@dataclass(frozen=True, slots=True)
class RecordAck:
    """The store's acknowledgement of one stream (see the module docstring)."""

    stream: str
    acked: int
    rejected: int = 0
    reason: str = ""

    def to_json(self) -> bytes:
        """Encode as JSON bytes."""
        body = {"stream": self.stream, "acked": self.acked, "rejected": self.rejected, "reason": self.reason}
        return encode_message(ACK_KIND, body)

    @classmethod
    def from_json(cls, payload: bytes | str) -> RecordAck:
        """Decode and validate; TransportError with the reason."""
        data = decode_message(payload, ACK_KIND)
        stream = message_field(data, ACK_KIND, "stream", str)
        acked = message_field(data, ACK_KIND, "acked", int)
        rejected = message_field(data, ACK_KIND, "rejected", int)
        if not is_stream_id(stream) or acked < -1 or rejected < 0:
            raise TransportError(f"{ACK_KIND}: bad stream id, acked or rejected count")
        return cls(stream, acked, rejected, clean_text(data.get("reason", ""), f"{ACK_KIND}: reason"))


@dataclass(slots=True)
class _Stream:
    robot: str
    contiguous: int
    ahead: set[int] = field(default_factory=set)
    rejected: int = 0
    reason: str = ""
    last_used: int = 0


class AckTracker:
    """Per stream: the highest sequence number processed with every earlier one (the service's side).

    Args:
        max_streams: streams remembered; the least recently used one is forgotten beyond this (its
            publisher then resends from what it last heard, which is safe).
        max_ahead: processed sequence numbers kept above a gap per stream; beyond it the stream is
            reset to its publisher's own ``acked`` (safe for the same reason).
    """

    def __init__(self, *, max_streams: int = 4096, max_ahead: int = 100_000) -> None:
        self.max_streams = max_streams
        self.max_ahead = max_ahead
        self._streams: dict[str, _Stream] = {}
        self._clock = 0

    def __len__(self) -> int:
        return len(self._streams)

    def processed(self, robot: str, stream: str, seq: int, acked: int, rejected: str | None = None) -> None:
        """Note that record ``seq`` of ``stream`` (from ``robot``) is stored, or was rejected with a reason."""
        self._clock += 1
        state = self._streams.get(stream)
        if state is None or state.robot != robot:
            if state is None and len(self._streams) >= self.max_streams:  # a taken-over stream keeps its slot
                oldest = min(self._streams, key=lambda s: self._streams[s].last_used)
                del self._streams[oldest]
            state = self._streams[stream] = _Stream(robot=robot, contiguous=acked)
        state.last_used = self._clock
        if acked > state.contiguous:  # the publisher heard of more (from an earlier incarnation of us)
            state.contiguous = acked
            state.ahead = {s for s in state.ahead if s > acked}
        new = seq > state.contiguous and seq not in state.ahead
        if rejected is not None and new:  # a resent rejected record is counted once
            state.rejected += 1
            state.reason = rejected[:200]
        if seq == state.contiguous + 1:
            state.contiguous = seq
        elif seq > state.contiguous + 1:
            state.ahead.add(seq)
            if len(state.ahead) > self.max_ahead:
                state.contiguous, state.ahead = acked, set()
        while state.contiguous + 1 in state.ahead:  # also after a higher acked reached processed records
            state.contiguous += 1
            state.ahead.discard(state.contiguous)

    def acks(self, streams: Iterable[str]) -> list[tuple[str, RecordAck]]:
        """(robot, ack) for each of ``streams`` that is known."""
        out = []
        for stream in dict.fromkeys(streams):
            state = self._streams.get(stream)
            if state is not None:
                out.append((state.robot, RecordAck(stream, state.contiguous, state.rejected, state.reason)))
        return out

    def gaps(self) -> dict[str, list[tuple[int, int]]]:
        """Per robot: (first, last) sequence ranges seen to be missing below a processed record."""
        out: dict[str, list[tuple[int, int]]] = {}
        for state in self._streams.values():
            if state.ahead:
                first, top = state.contiguous + 1, max(state.ahead)
                missing = [s for s in range(first, top) if s not in state.ahead][:1000]
                if missing:
                    out.setdefault(state.robot, []).append((missing[0], missing[-1]))
        return out
