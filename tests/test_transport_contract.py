"""The transport contract, once for both transports (real Zenoh sessions, real UDP sockets).

Every test runs over Zenoh (peers on 127.0.0.1, scouting off) and over raw UDP (role defaults
from a free port base): delivery of each stream, newest-only delivery, bad payloads and
callback errors counted without killing the subscriber, the size limit, the subscriber wait
and a final close.
"""

from __future__ import annotations

import threading

import pytest

from codec import Decoder, Measurement, encode
from tests.helpers import MESSAGES, Inbox, wait_until

pytestmark = pytest.mark.timeout(30)

#: stream -> (role that sends it, role that receives it), for the UDP role defaults
ROLES = {
    "measurement": ("plant", "estimator"),
    "reference": ("plant", "evaluator"),
    "estimate": ("estimator", "evaluator"),
    "run": ("plant", "estimator"),
}


@pytest.fixture(params=["zenoh", "udp"])
def link(request, zenoh_transports, udp_transports):
    """``make(stream) -> (sender, receiver)`` over the parametrized transport."""

    def make(stream: str):
        if request.param == "zenoh":
            return tuple(zenoh_transports(2))
        send_role, recv_role = ROLES[stream]
        receiver = udp_transports(recv_role)
        return udp_transports(send_role, only_to=(recv_role,)), receiver

    make.kind = request.param
    return make


@pytest.mark.parametrize("stream", list(MESSAGES))
def test_each_stream_is_delivered_and_counted(link, stream):
    a, b = link(stream)
    got = Inbox(Decoder.for_stream(stream))
    b.subscribe(stream, got)
    assert a.wait_for_subscribers(stream, 10)
    a.publisher(stream).put(encode(MESSAGES[stream]))
    assert got.wait(1)
    assert got.messages == [MESSAGES[stream]]
    assert a.counters(stream).sent == 1
    assert b.counters(stream).received == 1
    assert b.counters(stream).rejected == 0


def test_latest_only_delivers_the_newest(link):
    a, b = link("measurement")
    release = threading.Event()
    seen: list[int] = []
    dec = Decoder(Measurement)

    def slow(payload: bytes) -> None:
        seen.append(dec.decode(payload).seq)
        release.wait(10)

    b.subscribe("measurement", slow, latest_only=True)
    assert a.wait_for_subscribers("measurement", 10)
    pub = a.publisher("measurement")
    n = 50
    pub.put(encode(Measurement(0, 0.0, 1.0, 48.0, 25.0)))
    assert wait_until(lambda: seen == [0])  # the callback now holds sample 0
    for i in range(1, n):
        pub.put(encode(Measurement(i, 0.0, 1.0, 48.0, 25.0)))
    c = b.counters("measurement")
    # one sample is in the callback, one waits in the slot, the rest were overwritten
    assert wait_until(lambda: c.superseded == n - 2), c
    release.set()
    assert wait_until(lambda: len(seen) == 2)
    assert seen == [0, n - 1]


def test_bad_payloads_are_counted_and_skipped(link):
    a, b = link("measurement")
    got = Inbox(Decoder(Measurement))
    b.subscribe("measurement", got)
    assert a.wait_for_subscribers("measurement", 10)
    pub = a.publisher("measurement")
    pub.put(b"\xc1 not msgpack")
    pub.put(encode(MESSAGES["estimate"]))  # a valid message of the wrong type
    pub.put(encode(MESSAGES["measurement"]))
    assert got.wait(1)
    c = b.counters("measurement")
    assert wait_until(lambda: c.rejected == 2), c
    assert got.messages == [MESSAGES["measurement"]]


def test_callback_exceptions_are_counted(link):
    a, b = link("run")
    calls = []

    def broken(payload: bytes) -> None:
        calls.append(payload)
        raise RuntimeError("bug in a peer")

    b.subscribe("run", broken)
    assert a.wait_for_subscribers("run", 10)
    for _ in range(3):
        a.publisher("run").put(encode(MESSAGES["run"]))
    assert wait_until(lambda: b.counters("run").errors == 3)
    assert len(calls) == 3


def test_oversized_put_is_refused(link):
    a, _ = link("measurement")
    with pytest.raises(ValueError, match="payload of 1025 bytes exceeds 1024"):
        a.publisher("measurement").put(b"x" * 1025)
    assert a.counters("measurement").sent == 0


def test_wait_for_subscribers(link):
    a, b = link("reference")
    assert a.wait_for_subscribers("reference", 0.2) is False
    result = []
    waiter = threading.Thread(target=lambda: result.append(a.wait_for_subscribers("reference", 10)))
    waiter.start()
    b.subscribe("reference", lambda p: None)
    waiter.join(15)
    assert result == [True]


def test_close_is_idempotent_and_final(link):
    _, b = link("run")
    b.subscribe("run", lambda p: None, latest_only=True)
    b.close()
    b.close()
    with pytest.raises(RuntimeError, match="closed"):
        b.subscribe("run", lambda p: None)
