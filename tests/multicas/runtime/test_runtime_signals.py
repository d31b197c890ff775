"""Tests of multicas.runtime.signals: a stop request set by SIGINT / SIGTERM, checked by the run loop."""

from __future__ import annotations

import signal
import threading

import pytest

from multicas.errors import RunInterrupted
from multicas.runtime.signals import StopRequest, stop_on_signals


def test_a_stop_request_raises_only_once_set_and_names_its_signal() -> None:
    request = StopRequest()
    assert request.signum is None
    request.check()  # nothing asked yet
    request.set()
    assert request.signum == signal.SIGINT
    with pytest.raises(RunInterrupted, match=r"^interrupted by SIGINT$") as info:
        request.check()
    assert info.value.signum == signal.SIGINT
    request.set(signal.SIGTERM)
    with pytest.raises(RunInterrupted, match=r"^interrupted by SIGTERM$") as info:
        request.check()
    assert info.value.signum == signal.SIGTERM
    assert isinstance(request.signum, int)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_the_first_signal_asks_the_run_to_stop_and_the_second_stops_it_at_once(signum: int) -> None:
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    with stop_on_signals() as request:
        assert all(signal.getsignal(sig) is not before[sig] for sig in before)
        signal.raise_signal(signum)  # handled: no KeyboardInterrupt, the run finishes its env step
        assert request.signum == signum
        second = signal.SIGTERM if signum == signal.SIGINT else signal.SIGINT
        with pytest.raises(RunInterrupted, match=rf"^interrupted by {second.name} \(twice\)$") as info:
            signal.raise_signal(second)
        assert info.value.signum == second  # the second signal's number
        assert request.signum == signum  # the first one's stays
        with pytest.raises(RunInterrupted):
            request.check()
    assert {sig: signal.getsignal(sig) for sig in before} == before  # the handlers are restored


def test_the_handlers_are_restored_when_the_run_fails() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(ValueError, match="the run broke"), stop_on_signals():
        raise ValueError("the run broke")
    assert signal.getsignal(signal.SIGTERM) is before


def test_off_the_main_thread_no_handler_is_installed_but_the_request_works() -> None:
    before = signal.getsignal(signal.SIGINT)
    seen: list[object] = []

    def run() -> None:
        with stop_on_signals() as request:
            seen.append(signal.getsignal(signal.SIGINT))
            request.set(signal.SIGTERM)
            try:
                request.check()
            except RunInterrupted as err:
                seen.append(err.signum)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join(5.0)
    assert seen == [before, signal.SIGTERM]
