"""Zenoh transport on real loopback sessions (ports chosen at run time, multicast scouting off)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import pytest
import zenoh

from codec import Decoder, Estimate, Measurement, Reference, RunControl, encode
from nodes.transport import (
    free_tcp_ports,
    open_transport,
    parse_transport_args,
    zenoh_mesh_args,
    zenoh_star_args,
)
from tests.helpers import MESSAGES, Inbox, wait_until

pytestmark = pytest.mark.timeout(60)


@pytest.mark.timeout(90)
def test_lossless_burst_with_block(zenoh_pair):
    a, b = zenoh_pair
    n = 20_000
    got = Inbox(Decoder(Measurement))
    b.subscribe("measurement", got)
    assert a.wait_for_subscribers("measurement", 10)
    pub = a.publisher("measurement")
    for i in range(n):  # as fast as Python can: BLOCK must not drop anything
        pub.put(encode(Measurement(i, i * 0.1, 1.0, 48.0, 25.0)))
    assert got.wait(n, timeout_s=60), f"received {len(got.messages)} of {n}"
    assert [m.seq for m in got.messages] == list(range(n))
    assert b.counters("measurement").received == n


def test_bad_payloads_do_not_kill_the_subscriber(zenoh_pair):
    a, b = zenoh_pair
    got = Inbox(Decoder(Measurement))
    b.subscribe("measurement", got)
    assert a.wait_for_subscribers("measurement", 10)
    pub = a.publisher("measurement")
    pub.put(b"\xc1 not msgpack")
    pub.put(encode(MESSAGES["estimate"]))  # wrong type on this stream
    # oversized, bypassing our publisher; blocking like it, so that a loaded machine does not
    # drop it under congestion
    a.session.put(
        a.key("measurement"), b"\x00" * 2000, congestion_control=zenoh.CongestionControl.BLOCK
    )
    pub.put(encode(MESSAGES["measurement"]))
    assert got.wait(1)
    c = b.counters("measurement")
    assert wait_until(lambda: c.rejected == 2 and c.oversized == 1), c
    assert got.messages == [MESSAGES["measurement"]]


def test_liveliness(zenoh_pair):
    a, b = zenoh_pair
    assert a.wait_for_alive("estimator", 0.2) is False
    events = []
    changed = threading.Event()

    def on_change(role, alive):
        events.append((role, alive))
        changed.set()

    a.watch_alive(on_change)
    b.declare_alive("estimator")
    assert a.wait_for_alive("estimator", 10)
    assert wait_until(lambda: ("estimator", True) in events)
    b.close()
    assert wait_until(lambda: ("estimator", False) in events)


def test_rigs_are_isolated(zenoh_transports):
    a, b = zenoh_transports(2, rig="rig-one")
    (other,) = zenoh_transports(1, rig="rig-two")
    other.session.close()  # replace it by one connected to a
    from nodes.transport.zenoh import ZenohTransport, zenoh_config

    other = ZenohTransport(
        zenoh_config(connect=a.locators(), multicast_scouting=False), rig="rig-two"
    )
    try:
        assert wait_until(lambda: len(other.peers()) >= 1)
        wrong, right = Inbox(), Inbox()
        other.subscribe("measurement", wrong)
        b.subscribe("measurement", right)
        assert a.wait_for_subscribers("measurement", 10)
        a.publisher("measurement").put(encode(MESSAGES["measurement"]))
        assert right.wait(1)
        # a marker on rig-two's key, sent after: once it arrived, the first one would have too
        marker = Measurement(7, 0.0, 1.0, 48.0, 25.0)
        a.session.put("soc-hil/rig-two/plant/measurement", encode(marker))
        assert wrong.wait(1)
        assert wrong.messages == [marker]
        assert right.messages == [MESSAGES["measurement"]]
    finally:
        other.close()


def _relay_three(transports):
    """plant -> estimator -> evaluator through the given three transports."""
    plant, estimator, evaluator = transports
    est_pub = estimator.publisher("estimate")
    decoder = Decoder(Measurement)

    def answer(payload: bytes) -> None:
        m = decoder.decode(payload)
        est_pub.put(encode(Estimate(m.seq, m.time_s, 0.5, "test", 1.0)))

    estimator.subscribe("measurement", answer)
    got_est, got_ref = Inbox(Decoder(Estimate)), Inbox(Decoder(Reference))
    evaluator.subscribe("estimate", got_est)
    evaluator.subscribe("reference", got_ref)
    assert plant.wait_for_subscribers("measurement", 10)
    assert plant.wait_for_subscribers("reference", 10)
    assert estimator.wait_for_subscribers("estimate", 10)
    n = 200
    for i in range(n):
        plant.publisher("reference").put(encode(Reference(i, i * 0.1, 0.5, 1.0)))
        plant.publisher("measurement").put(encode(Measurement(i, i * 0.1, 1.0, 48.0, 25.0)))
    assert got_est.wait(n) and got_ref.wait(n)
    assert [m.seq for m in got_est.messages] == list(range(n))
    assert [m.seq for m in got_ref.messages] == list(range(n))


def test_three_peer_mesh_recipe(rig):
    """The documented recipe: every role listens on its own port and connects to the others."""
    ports = free_tcp_ports(("plant", "estimator", "evaluator"))
    roles = ("evaluator", "estimator", "plant")  # any start order
    opened = {}
    try:
        for role in roles:
            args = parse_transport_args([*zenoh_mesh_args(role, ports), "--rig", rig])
            opened[role] = open_transport(args, role)
        assert wait_until(lambda: all(len(t.peers()) == 2 for t in opened.values()))
        _relay_three([opened["plant"], opened["estimator"], opened["evaluator"]])
    finally:
        for t in opened.values():
            t.close()


def test_router_star_recipe(rig):
    """Alternative: the evaluator runs in router mode, plant and estimator are its clients."""
    port = free_tcp_ports(("hub",))["hub"]
    opened = {}
    try:
        for role in ("evaluator", "plant", "estimator"):
            args = parse_transport_args([*zenoh_star_args(role, "evaluator", port), "--rig", rig])
            opened[role] = open_transport(args, role)
        assert wait_until(lambda: len(opened["evaluator"].peers()) == 2)
        _relay_three([opened["plant"], opened["estimator"], opened["evaluator"]])
    finally:
        for t in opened.values():
            t.close()


def test_unclosed_session_does_not_hang_the_interpreter(rig):
    """A callback subscriber left open must not keep the process alive at exit."""
    code = textwrap.dedent(
        f"""
        from nodes.transport.zenoh import ZenohTransport, zenoh_config
        t = ZenohTransport(zenoh_config(listen=["tcp/127.0.0.1:0"], multicast_scouting=False),
                           rig={rig!r})
        t.subscribe("measurement", lambda p: None)
        t.subscribe("run", lambda p: None, latest_only=True)
        t.declare_alive("plant")
        print("open")
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "open"


def test_zenoh_config_from_args(tmp_path):
    from nodes.transport import zenoh_config_from_args

    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7"] } }')
    args = parse_transport_args(["--zenoh-config", str(f), "--listen", "tcp/127.0.0.1:9"])
    conf = zenoh_config_from_args(args)
    assert conf.get_json("mode") == '"client"'  # the file's mode is kept
    assert "tcp/127.0.0.1:7" in conf.get_json("connect/endpoints")
    assert "tcp/127.0.0.1:9" in conf.get_json("listen/endpoints")
    args = parse_transport_args(["--no-multicast-scouting", "--connect", "tcp/127.0.0.1:5"])
    conf = zenoh_config_from_args(args)
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    with pytest.raises(FileNotFoundError, match="nope.json5"):
        zenoh_config_from_args(
            parse_transport_args(["--zenoh-config", str(tmp_path / "nope.json5")])
        )
    with pytest.raises(ValueError, match="bad zenoh connect endpoint 'localhost'"):
        zenoh_config_from_args(parse_transport_args(["--connect", "localhost"]))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="bad zenoh config file"):
        zenoh_config_from_args(parse_transport_args(["--zenoh-config", str(bad)]))


def test_bad_rig_option_is_refused(capsys):
    with pytest.raises(SystemExit):
        parse_transport_args(["--rig", "a/b"])
    assert "bad rig name 'a/b'" in capsys.readouterr().err


def test_no_callback_after_close(zenoh_pair):
    a, b = zenoh_pair
    release = threading.Event()
    closed = threading.Event()
    after_close = []

    def slow(payload: bytes) -> None:
        if closed.is_set():
            after_close.append(payload)
        release.wait(10)

    before = set(threading.enumerate())
    b.subscribe("measurement", slow)
    assert a.wait_for_subscribers("measurement", 10)
    for i in range(2000):  # a backlog queues up behind the blocked callback
        a.publisher("measurement").put(encode(Measurement(i, 0.0, 1.0, 48.0, 25.0)))
    assert wait_until(lambda: b.counters("measurement").received == 1)
    workers = [t for t in threading.enumerate() if t not in before]
    assert workers  # Zenoh's thread that runs our callback
    closer = threading.Thread(target=b.close)
    closer.start()  # waits for the running call
    assert wait_until(lambda: not closer.is_alive() or b._deliveries[0].closed)
    closed.set()
    release.set()
    closer.join(10)
    assert not closer.is_alive()
    for t in workers:  # it drains (drops) the backlog and ends
        t.join(10)
        assert not t.is_alive()
    assert after_close == []
    assert b.counters("measurement").received == 1


def test_run_is_handled_before_the_samples_that_follow_it(zenoh_pair):
    a, b = zenoh_pair
    handled: set[int] = set()
    early: list[int] = []
    got = Inbox(Decoder(Measurement))
    run_dec = Decoder(RunControl)

    def on_run(payload: bytes) -> None:
        deadline = time.perf_counter() + 0.0005  # a handler with some work to do
        while time.perf_counter() < deadline:
            pass
        handled.add(run_dec.decode(payload).seq)

    def on_measurement(payload: bytes) -> None:
        got(payload)
        if got.messages[-1].seq not in handled:
            early.append(got.messages[-1].seq)

    b.subscribe("run", on_run)
    b.subscribe("measurement", on_measurement)
    assert a.wait_for_subscribers("run", 10) and a.wait_for_subscribers("measurement", 10)
    n = 200
    for i in range(n):
        a.publisher("run").put(encode(RunControl(i, "start", f"r{i}", "d", 1, 0.1, 0.5)))
        a.publisher("measurement").put(encode(Measurement(i, 0.0, 1.0, 48.0, 25.0)))
    assert got.wait(n)
    assert early == []
    assert [m.seq for m in got.messages] == list(range(n))


def test_mesh_and_star_options():
    from nodes.transport import zenoh_mesh_endpoints

    ports = {"plant": 7001, "estimator": 7002, "evaluator": 7003}
    listen, connect = zenoh_mesh_endpoints("estimator", ports)
    assert listen == ["tcp/127.0.0.1:7002"]
    assert connect == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7003"]
    args = parse_transport_args(zenoh_mesh_args("plant", ports))
    assert (args.mode, args.listen, args.no_multicast_scouting) == (
        "peer",
        ["tcp/127.0.0.1:7001"],
        True,
    )
    assert parse_transport_args(zenoh_star_args("evaluator", "evaluator", 7000)).mode == "router"
    assert parse_transport_args(zenoh_star_args("plant", "evaluator", 7000)).connect == [
        "tcp/127.0.0.1:7000"
    ]
    with pytest.raises(ValueError, match="role 'bench' has no port"):
        zenoh_mesh_endpoints("bench", ports)
    free = free_tcp_ports(("a", "b", "c"))
    assert len(set(free.values())) == 3


@pytest.mark.parametrize("stream", ["run", "measurement"])
def test_close_from_a_callback_then_exit(rig, stream):
    """A peer that closes its transport from a callback and exits at once must exit cleanly."""
    code = textwrap.dedent(
        f"""
        import threading, time
        from nodes.transport.zenoh import ZenohTransport, zenoh_config
        def conf(**kw):
            return zenoh_config(multicast_scouting=False, **kw)
        a = ZenohTransport(conf(listen=["tcp/127.0.0.1:0"], adminspace=True), rig={rig!r})
        b = ZenohTransport(conf(connect=a.locators()), rig={rig!r})
        done = threading.Event()
        def on_payload(payload):
            t0 = time.perf_counter()
            b.close()
            print("closed in", round(time.perf_counter() - t0, 1))
            done.set()
        b.subscribe({stream!r}, on_payload)
        assert a.wait_for_subscribers({stream!r}, 10)
        a.publisher({stream!r}).put(b"x")
        assert done.wait(10)
        a.close()
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "closed in 0.0"


def test_rehearsal_runs_on_its_own_thread_between_periodic_samples(zenoh_pair):
    """Zenoh's network thread cannot be woken ahead of a sample, so a rehearsal runs on a
    thread of its own: before the samples of a periodic stream (none in a burst), never
    outside the gap before a sample, and the transport closes with it waiting."""
    a, b = zenoh_pair
    arrivals: list[float] = []
    rehearsals: list[tuple[float, str]] = []

    def rehearse() -> None:
        rehearsals.append((time.monotonic(), threading.current_thread().name))

    b.subscribe(
        "measurement", lambda p: arrivals.append(time.monotonic()), inline=True, rehearse=rehearse
    )
    assert a.wait_for_subscribers("measurement", 10)
    pub = a.publisher("measurement")
    period_s, n = 0.04, 15
    t0 = time.monotonic()
    for k in range(n):
        time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))
        pub.put(encode(Measurement(k, k * 0.1, 1.0, 48.0, 25.0)))
    assert wait_until(lambda: len(arrivals) == n)
    time.sleep(0.01)
    c = b.counters("measurement")
    assert c.rehearsals == len(rehearsals) >= (n - 2) // 2, (rehearsals, arrivals)
    for t, thread in rehearsals:
        assert thread == "zenoh-rehearsal-measurement"
        after = [x for x in arrivals if x > t]
        assert len([x for x in arrivals if x <= t]) >= 2
        assert not after or after[0] - t < period_s / 2
    count = c.rehearsals
    for k in range(n, n + 200):  # a burst: nothing to rehearse
        pub.put(encode(Measurement(k, k * 0.1, 1.0, 48.0, 25.0)))
    assert wait_until(lambda: len(arrivals) == n + 200)
    time.sleep(0.1)
    assert c.rehearsals <= count + 1
