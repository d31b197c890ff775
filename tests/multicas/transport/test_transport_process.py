"""Tests of multicas.transport.process: a service child process that dies is reported."""

from __future__ import annotations

import pytest

from multicas.errors import TransportError
from multicas.transport.process import ServiceProcess


def test_service_process_reports_a_service_that_dies() -> None:
    with pytest.raises(TransportError, match="not ready"):
        ServiceProcess(["-m", "multicas.transport.router", "--listen", "tcp/8.8.8.8:7447"], ready_timeout_s=20.0)
