"""UDP transport on real loopback sockets (port base chosen at run time)."""

from __future__ import annotations

import logging
import socket
import threading
import time

import pytest

from codec import MAX_PAYLOAD_BYTES, Decoder, Estimate, Measurement, Reference, RunControl, encode
from nodes.transport import parse_transport_args, udp_config_from_args, udp_defaults
from nodes.transport.udp import Addr, UdpTransport, parse_addr
from tests.helpers import Inbox, wait_until

pytestmark = pytest.mark.timeout(30)

M0 = Measurement(0, 0.0, 12.5, 50.1, 25.0)


def send_raw(data: bytes, target: Addr, source: tuple[str, int] = ("127.0.0.1", 0)) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(source)
        s.sendto(data, (target.host, target.port))


def test_all_streams_with_role_defaults(udp_transports):
    plant, estimator, evaluator = (udp_transports(r) for r in ("plant", "estimator", "evaluator"))
    got = {
        ("estimator", "measurement"): Inbox(Decoder(Measurement)),
        ("estimator", "run"): Inbox(Decoder(RunControl)),
        ("evaluator", "reference"): Inbox(Decoder(Reference)),
        ("evaluator", "estimate"): Inbox(Decoder(Estimate)),
        ("evaluator", "run"): Inbox(Decoder(RunControl)),
        ("evaluator", "measurement"): Inbox(Decoder(Measurement)),
        ("plant", "estimate"): Inbox(Decoder(Estimate)),
    }
    peers = {"plant": plant, "estimator": estimator, "evaluator": evaluator}
    for (role, stream), c in got.items():
        peers[role].subscribe(stream, c)
    run = RunControl(0, "start", "r", "test_a", 3, 0.1, 0.9)
    ref = Reference(0, 0.0, 0.9, 1.0)
    est = Estimate(0, 0.0, 0.88, "ekf", 3.0)
    for stream in ("measurement", "run", "reference"):
        assert plant.wait_for_subscribers(stream, 5), stream
    assert estimator.wait_for_subscribers("estimate", 5)
    plant.publisher("run").put(encode(run))
    plant.publisher("reference").put(encode(ref))
    plant.publisher("measurement").put(encode(M0))
    estimator.publisher("estimate").put(encode(est))
    expected = {"measurement": M0, "run": run, "reference": ref, "estimate": est}
    for (role, stream), c in got.items():
        assert c.wait(1), (role, stream)
        assert c.messages == [expected[stream]], (role, stream)
    # fan-out: run and measurement went to two listeners, estimate to two
    assert plant.counters("run").sent == 2
    assert plant.counters("measurement").sent == 2
    assert estimator.counters("estimate").sent == 2
    assert estimator.counters("measurement").probes >= 1


def test_ordered_stream(udp_transports):
    plant = udp_transports("plant", only_to=("estimator",))
    estimator = udp_transports("estimator")
    got = Inbox(Decoder(Measurement))
    estimator.subscribe("measurement", got)
    assert plant.wait_for_subscribers("measurement", 5)
    pub = plant.publisher("measurement")
    n = 500  # well inside the receive buffer: loopback UDP keeps order and loses nothing
    for i in range(n):
        pub.put(encode(Measurement(i, 0.0, 1.0, 48.0, 25.0)))
    assert got.wait(n, 10)
    assert [m.seq for m in got.messages] == list(range(n))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_strangers_are_dropped():
    # the plant sends from a known source port; the estimator accepts only that one
    source = Addr("127.0.0.1", free_udp_port())
    estimator = UdpTransport(
        listen={"measurement": Addr("127.0.0.1", 0)}, peers={"measurement": [source]}
    )
    with estimator:
        got = Inbox(Decoder(Measurement))
        estimator.subscribe("measurement", got)
        target = estimator.bound_address("measurement")
        plant = UdpTransport(listen={"measurement": source}, peers={"measurement": [target]})
        with plant:
            send_raw(encode(Measurement(99, 0.0, 1.0, 48.0, 25.0)), target)  # other port
            send_raw(encode(Measurement(98, 0.0, 1.0, 48.0, 25.0)), target, ("127.0.0.2", 0))
            send_raw(b"", target)  # a stranger's probe is not answered
            assert plant.wait_for_subscribers("measurement", 5)
            plant.publisher("measurement").put(encode(M0))
            assert plant.bound_address("measurement") == source
            assert got.wait(1)
            c = estimator.counters("measurement")
            assert wait_until(lambda: c.strangers == 3), c
            assert got.messages == [M0]
            assert c.received == 1
            assert c.probes >= 1


def test_oversized_and_malformed_datagrams_do_not_kill_the_receiver(udp_transports):
    estimator = udp_transports("estimator")
    got = Inbox(Decoder(Measurement))
    estimator.subscribe("measurement", got)
    target = estimator.bound_address("measurement")
    send_raw(b"\x00" * (MAX_PAYLOAD_BYTES + 1), target)
    send_raw(b"\x00" * 60_000, target)
    send_raw(b"\xc1garbage", target)
    send_raw(b"\x00" * MAX_PAYLOAD_BYTES, target)  # size ok, content not
    send_raw(encode(Estimate(0, 0.0, 0.5, "m", 1.0)), target)  # wrong type on this stream
    send_raw(encode(M0), target)
    assert got.wait(1)
    c = estimator.counters("measurement")
    assert wait_until(lambda: c.oversized == 2 and c.rejected == 3), c
    assert got.messages == [M0]
    assert c.received == 4  # handed to the callback: 3 rejected + 1 good


def test_wait_for_subscribers_probes(udp_transports):
    plant, evaluator = udp_transports("plant"), udp_transports("evaluator")
    assert plant.wait_for_subscribers("reference", 0.1) is False
    result = []
    waiter = threading.Thread(
        target=lambda: result.append(plant.wait_for_subscribers("reference", 10))
    )
    waiter.start()
    got = Inbox()
    evaluator.subscribe("reference", got)
    waiter.join(15)
    assert result == [True]
    assert evaluator.counters("reference").probes >= 1
    assert evaluator.counters("reference").received == 0  # probes are not messages
    assert got.messages == []
    assert plant.wait_for_alive("estimator", 0.0) is True  # no liveliness on UDP


def test_close_stops_receiver_threads(udp_transports):
    before = {t.name for t in threading.enumerate()}
    evaluator = udp_transports("evaluator")
    evaluator.subscribe("reference", lambda p: None)
    evaluator.subscribe("estimate", lambda p: None, latest_only=True)
    started = {t.name for t in threading.enumerate()} - before
    assert started == {"udp-rx", "udp-latest-estimate"}  # one receiver thread for all sockets
    evaluator.close()
    evaluator.close()
    assert not ({t.name for t in threading.enumerate() if t.is_alive()} & started)
    with pytest.raises(RuntimeError, match="closed"):
        evaluator.subscribe("run", lambda p: None)


def test_config_errors_name_the_value(udp_transports):
    estimator, evaluator = udp_transports("estimator"), udp_transports("evaluator")
    with pytest.raises(ValueError, match="no --udp-peer reference=HOST:PORT"):
        estimator.publisher("reference")
    with pytest.raises(ValueError, match="no --udp-listen reference=HOST:PORT"):
        estimator.subscribe("reference", lambda p: None)
    with pytest.raises(ValueError, match="cannot send to 127.0.0.1:0"):
        evaluator.publisher("measurement")
    evaluator.subscribe("reference", lambda p: None)
    with pytest.raises(ValueError, match="already subscribed to reference"):
        evaluator.subscribe("reference", lambda p: None)
    with pytest.raises(ValueError, match="unknown stream 'bogus'"):
        evaluator.subscribe("bogus", lambda p: None)
    taken = evaluator.bound_address("reference")
    other = UdpTransport(listen={"reference": taken}, peers={"reference": [Addr("127.0.0.1", 0)]})
    with other, pytest.raises(ValueError, match="cannot bind UDP reference socket"):
        other.subscribe("reference", lambda p: None)


def test_cli_defaults_and_overrides():
    args = parse_transport_args(["--transport", "udp", "--udp-port-base", "30000"])
    listen, peers = udp_config_from_args(args, "estimator")
    assert listen == {"measurement": Addr("127.0.0.1", 30000), "run": Addr("127.0.0.1", 30001)}
    # the closed loop's receiver first: its round trip does not wait for the evaluator's copy
    assert peers["estimate"] == [Addr("127.0.0.1", 30020), Addr("127.0.0.1", 30011)]
    assert peers["measurement"] == [Addr("127.0.0.1", 0)]
    args = parse_transport_args(
        [
            "--udp-listen", "measurement=0.0.0.0:5000",
            "--udp-peer", "measurement=10.0.0.7:0",
            "--udp-peer", "estimate=10.0.0.8:6000",
            "--udp-peer", "estimate=localhost:6001",
        ]
    )  # fmt: skip
    listen, peers = udp_config_from_args(args, "estimator")
    assert listen["measurement"] == Addr("0.0.0.0", 5000)
    assert listen["run"] == Addr("127.0.0.1", 47101)  # untouched default
    assert peers["measurement"] == [Addr("10.0.0.7", 0)]
    assert peers["estimate"] == [Addr("10.0.0.8", 6000), Addr("127.0.0.1", 6001)]
    assert udp_defaults("bench") == ({}, {})


@pytest.mark.parametrize(
    ("option", "message"),
    [
        ("--udp-listen=measurement", "expected STREAM=HOST:PORT"),
        ("--udp-listen=bogus=127.0.0.1:5", "unknown stream 'bogus'"),
        ("--udp-peer=estimate=127.0.0.1", "expected HOST:PORT"),
        ("--udp-peer=estimate=127.0.0.1:70000", "PORT 0..65535"),
        ("--udp-peer=estimate=no.such.host.invalid:5", "cannot resolve host"),
    ],
)
def test_bad_udp_options(option, message):
    with pytest.raises(ValueError, match=message):
        udp_config_from_args(parse_transport_args([option]), "estimator")


def test_parse_addr():
    assert parse_addr("127.0.0.1:0") == Addr("127.0.0.1", 0)
    assert str(parse_addr("localhost:47100")) == "127.0.0.1:47100"


def test_open_transport_udp_for_roles(udp_base):
    from nodes.transport import open_transport, udp_loopback_args

    def opened(role):
        return open_transport(parse_transport_args([*udp_loopback_args(udp_base)]), role)

    with opened("plant") as plant, opened("evaluator") as evaluator:
        assert (plant.name, evaluator.name) == ("udp", "udp")
        got = Inbox(Decoder(Reference))
        evaluator.subscribe("reference", got)
        assert evaluator.bound_address("reference") == Addr("127.0.0.1", udp_base + 10)
        assert plant.wait_for_subscribers("reference", 5)
        plant.publisher("reference").put(encode(Reference(3, 0.3, 0.5, 1.0)))
        assert got.wait(1)
        assert got.messages == [Reference(3, 0.3, 0.5, 1.0)]


def test_callbacks_run_in_one_thread_and_run_goes_first(udp_transports):
    plant = udp_transports("plant", only_to=("estimator",))
    estimator = udp_transports("estimator")
    release = threading.Event()
    order: list[tuple[str, int, str]] = []

    def on(stream):
        dec = Decoder.for_stream(stream)

        def callback(payload: bytes) -> None:
            order.append((stream, dec.decode(payload).seq, threading.current_thread().name))
            if len(order) == 1:
                release.wait(10)  # hold the receiver while more datagrams queue up

        return callback

    estimator.subscribe("measurement", on("measurement"))
    estimator.subscribe("run", on("run"))
    assert plant.wait_for_subscribers("measurement", 5)
    assert plant.wait_for_subscribers("run", 5)
    plant.publisher("measurement").put(encode(Measurement(0, 0.0, 1.0, 48.0, 25.0)))
    assert wait_until(lambda: len(order) == 1)
    plant.publisher("run").put(encode(RunControl(5, "start", "r", "d", 2, 0.1, 0.5)))
    plant.publisher("measurement").put(encode(Measurement(1, 0.1, 1.0, 48.0, 25.0)))
    # both datagrams wait in their sockets until the receiver is free; then run goes first
    assert wait_until(lambda: estimator.counters("run").sent == 0 and _pending(estimator))
    release.set()
    assert wait_until(lambda: len(order) == 3)
    assert [(s, q) for s, q, _ in order] == [("measurement", 0), ("run", 5), ("measurement", 1)]
    assert {name for _, _, name in order} == {"udp-rx"}


def _pending(transport) -> bool:
    """Both sockets have a datagram queued (FIONREAD), i.e. the race is set up."""
    import fcntl
    import struct as st
    import termios

    def queued(stream):
        buf = fcntl.ioctl(transport._receivers[stream].sock, termios.FIONREAD, b"\0\0\0\0")
        return st.unpack("i", buf)[0] > 0

    return queued("run") and queued("measurement")


def test_rehearsal_schedule():
    from nodes.transport.base import REHEARSAL_LEAD_S, RateLimited, Rehearsal, StreamCounters

    r = Rehearsal("measurement", lambda: None, StreamCounters(), RateLimited(logging.getLogger()))
    r.arrived(10.0)
    assert r.due_s is None  # one sample: no period yet
    r.arrived(10.1)
    assert r.due_s == pytest.approx(10.2 - REHEARSAL_LEAD_S)
    r.arrived(10.208)  # a late sample moves the running period by 1/8 of the difference
    assert r.due_s == pytest.approx(10.208 + 0.101 - REHEARSAL_LEAD_S)
    r.arrived(10.6)  # off by more than half: the period restarts from this interval
    assert r.due_s == pytest.approx(10.6 + 0.392 - REHEARSAL_LEAD_S)
    r.run()
    assert r.due_s is None  # once per sample
    r.arrived(10.601)  # back to back: nothing to rehearse
    assert r.due_s is None
    r.arrived(30.0)  # too slow to predict
    assert r.due_s is None
    assert r.spin_until_s == 0.0  # no spin unless asked for


def test_rehearsal_schedule_with_spin():
    from nodes.transport.base import (
        SPIN_AFTER_S,
        RateLimited,
        Rehearsal,
        StreamCounters,
    )

    r = Rehearsal(
        "measurement", lambda: None, StreamCounters(), RateLimited(logging.getLogger()), spin=True
    )
    r.arrived(10.0)
    r.run()  # nothing due: no spin either
    assert r.spin_until_s == 0.0
    r.arrived(10.1)
    r.run()  # awake from the rehearsal until SPIN_AFTER_S past the expected sample
    assert r.spin_until_s == pytest.approx(10.2 + SPIN_AFTER_S)
    r.arrived(10.2)
    assert r.spin_until_s == 0.0
    r.arrived(10.22)  # 50 Hz: rehearsed, not waited for awake (it would cost > 5 % of a core)
    r.arrived(10.24)
    r.run()
    assert r.spin_until_s == 0.0 and r.due_s is None


def test_spin_waits_awake_and_falls_back_to_sleep_for_a_late_datagram(udp_transports):
    """With `spin`, periodic datagrams are all delivered (and a run message sent while the
    receiver spins too); the time awake is bounded per sample; a late datagram ends a spin
    without it (counted) and is delivered when it comes."""
    from nodes.transport.base import REHEARSAL_LEAD_S, SPIN_AFTER_S

    estimator = udp_transports("estimator")
    arrivals: list[int] = []
    runs: list[bytes] = []
    decoder = Decoder(Measurement)
    estimator.subscribe("run", runs.append)
    estimator.subscribe(
        "measurement",
        lambda p: arrivals.append(decoder.decode(p).seq),
        rehearse=lambda: None,
        spin=True,
    )
    m, r = estimator.bound_address("measurement"), estimator.bound_address("run")
    period_s, n = 0.06, 20
    t0 = time.monotonic()
    for k in range(n):
        time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))
        send_raw(encode(Measurement(k, k * 0.1, 1.0, 48.0, 25.0)), m)
        if k == n // 2:  # just before the next one is due: the receiver is awake by then
            time.sleep(period_s - 0.0008)
            send_raw(encode(RunControl(0, "start", "r", "test_a", 3, 0.1, 0.9)), r)
            t0 += period_s  # the next datagram one period late
    assert wait_until(lambda: len(arrivals) == n and len(runs) == 1)
    assert arrivals == list(range(n))
    c = estimator.counters("measurement")
    # how many samples get a rehearsal depends on the sender's timing (a loaded machine misses
    # some: test_rehearsal_runs_between_periodic_datagrams_and_may_fail); what matters here is
    # that the receiver waited awake, and never longer than its bound per rehearsal
    assert 0 < c.spun_us <= c.rehearsals * (REHEARSAL_LEAD_S + SPIN_AFTER_S + 0.005) * 1e6
    time.sleep(2 * period_s)  # a datagram two periods late: the spin gives up first
    send_raw(encode(Measurement(n, n * 0.1, 1.0, 48.0, 25.0)), m)
    assert wait_until(lambda: len(arrivals) == n + 1)
    assert c.spin_misses >= 1


def test_rehearsal_runs_between_periodic_datagrams_and_may_fail(udp_transports, caplog):
    estimator = udp_transports("estimator")
    arrivals: list[float] = []
    rehearsals: list[float] = []

    def on_measurement(payload: bytes) -> None:
        arrivals.append(time.monotonic())

    def rehearse() -> None:
        rehearsals.append(time.monotonic())
        if len(rehearsals) % 3 == 0:
            raise RuntimeError("a failing rehearsal")

    estimator.subscribe("measurement", on_measurement, rehearse=rehearse)
    target = estimator.bound_address("measurement")
    period_s, n = 0.04, 15
    t0 = time.monotonic()
    for k in range(n):
        time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))
        send_raw(encode(Measurement(k, k * 0.1, 1.0, 48.0, 25.0)), target)
    assert wait_until(lambda: len(arrivals) == n)
    c = estimator.counters("measurement")
    assert c.received == n and c.errors == 0  # the failures cost no datagram
    assert c.rehearsals == len(rehearsals)
    # from the third datagram on (a period is known), one rehearsal is due before each; a
    # loaded machine may miss some, never run one outside the gap before its datagram
    assert len(rehearsals) >= (n - 2) // 2, (rehearsals, arrivals)
    for t in rehearsals:
        after = [a for a in arrivals if a > t]
        before = [a for a in arrivals if a <= t]
        assert after and len(before) >= 2
        assert after[0] - t < period_s / 2
    assert "rehearsal failed" in caplog.text
    # a burst (back to back) is not rehearsed
    count = c.rehearsals
    for k in range(n, n + 30):
        send_raw(encode(Measurement(k, k * 0.1, 1.0, 48.0, 25.0)), target)
    assert wait_until(lambda: len(arrivals) == n + 30)
    time.sleep(0.1)
    assert c.rehearsals <= count + 1  # at most the one due when the burst began


def test_a_rehearsal_keeps_the_run_stream_first(udp_transports):
    """A run message and a measurement that both arrive during a rehearsal are delivered run
    first, as any two datagrams read in one round."""
    estimator = udp_transports("estimator")
    got: list[object] = []
    during, go = threading.Event(), threading.Event()
    calls = [0]
    delivered = [0]  # what had been delivered when the rehearsal began

    def rehearse() -> None:
        calls[0] += 1
        if calls[0] == 2:
            delivered[0] = len(got)
            during.set()
            go.wait(2.0)

    decoder = Decoder(Measurement)
    estimator.subscribe("run", lambda p: got.append("run"))
    estimator.subscribe(
        "measurement", lambda p: got.append(decoder.decode(p).seq), rehearse=rehearse
    )
    m, r = estimator.bound_address("measurement"), estimator.bound_address("run")
    k = 0
    while not during.is_set() and k < 40:  # periodic samples until the second rehearsal runs
        send_raw(encode(Measurement(k, k * 0.1, 1.0, 48.0, 25.0)), m)
        k += 1
        during.wait(0.05)
    assert during.is_set()
    send_raw(encode(RunControl(0, "start", "r", "test_a", 3, 0.1, 0.9)), r)
    send_raw(encode(Measurement(99, 9.9, 1.0, 48.0, 25.0)), m)
    time.sleep(0.05)  # both queued in their sockets while the rehearsal runs
    go.set()
    assert wait_until(lambda: 99 in got)
    # a periodic sample sent as the rehearsal began is queued with them: after the run too
    after = got[delivered[0] :]
    assert after[0] == "run" and after[-1] == 99 and "run" not in after[1:], got
