"""Tests of multicas.discovery.messages: the step request and its replies round-trip; bad replies are refused."""

from __future__ import annotations

import json

import pytest

from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, decode_step_reply, no_update_json
from multicas.errors import TransportError


def test_step_request_and_replies_round_trip() -> None:
    request = DiscoveryStepRequest(episode=3, expected_records=120)
    assert json.loads(request.to_json()) == {
        "schema": 1,
        "type": "discovery_step",
        "episode": 3,
        "expected_records": 120,
    }
    assert DiscoveryStepRequest.from_json(request.to_json()) == request
    assert decode_step_reply(no_update_json(3)) is None
    update = FeatureUpdate(version=2, active={"door": ("region",)}, episode=3)
    assert decode_step_reply(update.to_json()) == update
    for bad in (b"", b"\xff\xfe", b"[]", b'{"schema": 1, "type": "what"}', b'{"schema": 2, "type": "no_update"}'):
        with pytest.raises(TransportError):
            decode_step_reply(bad)
    with pytest.raises(TransportError, match=">= 0"):
        DiscoveryStepRequest.from_json(b'{"schema": 1, "type": "discovery_step", "episode": -1, "expected_records": 0}')


def test_a_feature_update_carries_what_its_discriminator_scored() -> None:
    import math

    result = {"obstacle": "door", "features": "size", "score": 0.5, "p_value": math.nan, "validation_rows": 8}
    update = FeatureUpdate(version=1, active={"door": ("region", "size")}, added=("size",), result=result)
    back = FeatureUpdate.from_json(update.to_json())
    assert back.result["score"] == 0.5
    assert back.result["validation_rows"] == 8
    assert math.isnan(float(back.result["p_value"]))  # a non-finite score travels as null
    for bad in ({"colour": "red"}, {"score": "high"}, {"validation_rows": 1.5}, []):
        message = json.loads(update.to_json())
        message["result"] = bad
        with pytest.raises(TransportError, match="result"):
            FeatureUpdate.from_json(json.dumps(message))
