"""The estimator service for a fleet: batched per-rig state (pure), and real estimator processes
serving many rigs over Zenoh, alone and as shards that fail over and hand rigs back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid

import msgpack
import numpy as np
import pytest
import zenoh

from codec import Decoder, Estimate, Measurement, RunControl, encode
from nodes.estimator import make_estimator
from nodes.estimator.fleet import FleetEstimator, Row, ShardRing
from nodes.transport import free_tcp_ports
from tests.helpers import estimator_done_stats, wait_until

pytestmark = pytest.mark.timeout(120)


def run_msg(run_id: str, soc0: float, level: str = "pack") -> RunControl:
    return RunControl(0, "start", run_id, "fleet", 10**6, 0.1, soc0, level)


def inputs(seed: int, n: int) -> np.ndarray:
    """(n, 3) current [A], voltage [V], temperature [°C] of one pack, seeded."""
    rng = np.random.default_rng(seed)
    i = np.clip(np.cumsum(rng.normal(0, 4, n)), -100, 100)
    v = 51.2 - 0.02 * i + rng.normal(0, 0.05, n)
    t = 25 + 0.001 * np.arange(n)
    return np.stack([i, v, t], axis=1)


# --- pure: FleetEstimator --------------------------------------------------------------------


@pytest.mark.parametrize("model", ["layout1", "layout2", "coulomb"])
def test_fleet_steps_each_rig_exactly_as_alone(model):
    """Rigs start at different ticks, step in varying subsets (some twice per tick), and the
    fleet's answers equal one scalar estimator per rig, bit for bit."""
    clock = [0.0]
    fleet = FleetEstimator(model, clock=lambda: clock[0])
    rng = np.random.default_rng(7)
    n_rigs, ticks = 40, 700
    data = {r: inputs(r, ticks * 2) for r in range(n_rigs)}
    start_tick = {r: int(rng.integers(0, 100)) for r in range(n_rigs)}
    alone = {}
    next_i = dict.fromkeys(range(n_rigs), 0)
    got: dict[int, list[float]] = {r: [] for r in range(n_rigs)}
    want: dict[int, list[float]] = {r: [] for r in range(n_rigs)}
    for tick in range(ticks):
        clock[0] = tick * 0.1
        rows = []
        for r in range(n_rigs):
            if tick == start_tick[r]:
                soc0 = 0.3 + 0.01 * r
                fleet.start(f"rig{r}", f"rig{r}", f"rig{r}", run_msg(f"run{r}", soc0))
                alone[r] = make_estimator(model)
                alone[r].reset(soc0)
            if tick < start_tick[r] or rng.random() < 0.2:
                continue
            for _ in range(2 if rng.random() < 0.1 else 1):
                k = next_i[r]
                next_i[r] += 1
                i, v, t = data[r][k]
                if k == 50 and r % 5 == 0:
                    v = float("nan")  # held, as the scalar runtime holds it
                rows.append(Row(f"rig{r}", k, k * 0.1, i, v, t))
                dt = 0.1 if k == 0 else k * 0.1 - (k - 1) * 0.1  # as the service takes it
                want[r].append(alone[r].step(i, v, t, dt))
        for a in fleet.step(rows):
            got[int(a.key[3:])].append(a.soc)
    for r in range(n_rigs):
        assert len(got[r]) == len(want[r]) > 300
        assert np.array_equal(np.array(got[r]).view(np.uint64), np.array(want[r]).view(np.uint64))


def test_fleet_resend_stale_unknown_and_idle():
    clock = [0.0]
    fleet = FleetEstimator("layout2", idle_timeout_s=5.0, clock=lambda: clock[0])
    assert fleet.step([Row("x", 0, 0.0, 1.0, 50.0, 25.0)]) == []  # no run: dropped
    assert fleet.counters.before_start == 1
    fleet.start("x", "x", "x", run_msg("r", 0.5))
    a1 = fleet.step([Row("x", 0, 0.0, 1.0, 50.0, 25.0), Row("x", 1, 0.1, 1.0, 50.0, 25.0)])
    assert [a.seq for a in a1] == [0, 1]
    again = fleet.step([Row("x", 1, 0.1, 9.0, 40.0, 25.0)])  # a resend: from the cache
    assert [(a.seq, a.soc) for a in again] == [(1, a1[1].soc)]
    assert fleet.step([Row("x", 0, 0.0, 1.0, 50.0, 25.0)]) == []  # older: dropped
    assert (fleet.counters.resent, fleet.counters.stale) == (1, 1)
    clock[0] = 4.0
    assert fleet.expire() == []
    clock[0] = 10.0
    assert fleet.expire() == ["x"] and fleet.rigs == {}
    assert len(fleet._steppers["pack"]) == 0


def test_fleet_drops_a_seq_beyond_the_run_and_holds_on_a_time_jump():
    fleet = FleetEstimator("coulomb")
    msg = RunControl(0, "start", "r", "fleet", 5, 0.1, 0.5, "pack")
    fleet.start("x", "x", "x", msg)
    a0 = fleet.step([Row("x", 0, 0.1, 10.0, 50.0, 25.0)])[0].soc
    assert fleet.step([Row("x", 5, 0.6, 10.0, 50.0, 25.0)]) == []  # seq 5 of a 5-sample run
    [held] = fleet.step([Row("x", 1, 9e8, 10.0, 50.0, 25.0)])  # a jump: held
    [back] = fleet.step([Row("x", 2, 0.3, 10.0, 50.0, 25.0)])  # back in time: held
    [on] = fleet.step([Row("x", 3, 0.4, 10.0, 50.0, 25.0)])  # a normal step again
    assert held.soc == back.soc == a0 and on.soc == pytest.approx(a0 - 1.0 / (25 * 3600))
    assert (fleet.counters.out_of_run, fleet.counters.time_jumps) == (1, 2)
    gw = fleet.gateway("gw")
    gw.start_many(_gw_starts([0, 1]), serve=True)
    first = _gw_tick(gw, fleet, [0, 1], 0)[1]
    n = 2
    rows, soc = gw.step(
        np.array([0, 1]), np.full(n, 1, dtype=np.uint64), np.array([0.1, 9e8]), np.full(n, 5.0),
        np.full(n, 50.0), np.full(n, 25.0), np.ones(n, dtype=bool), fleet.counters,
    )  # fmt: skip
    assert rows.tolist() == [0, 1] and soc[1] == first[1] and soc[0] < first[0]
    assert fleet.counters.time_jumps == 3


def test_ten_thousand_rigs_coming_and_going_stay_bounded():
    clock = [0.0]
    fleet = FleetEstimator("layout2", idle_timeout_s=1.0, clock=lambda: clock[0])
    stepper = fleet._steppers["pack"]
    for wave in range(20):  # 20 waves of 500 rigs: 10,000 rigs, at most 1,000 at once
        clock[0] = wave * 0.6
        for r in range(500):
            key = f"w{wave}-{r}"
            fleet.start(key, key, key, run_msg(key, 0.5))
        rows = [Row(f"w{wave}-{r}", 0, 0.0, 5.0, 50.0, 25.0) for r in range(500)]
        assert len(fleet.step(rows)) == 500
        if wave % 2:
            for r in range(250):
                assert fleet.end(f"w{wave}-{r}")
        fleet.expire()
        assert len(fleet.rigs) <= 1000
    assert fleet.counters.runs_started == 10_000
    assert stepper.capacity <= 2048  # the peak in use (<= 1,000), grown geometrically
    clock[0] = 100.0
    fleet.expire()
    assert fleet.rigs == {} and len(stepper) == 0


def test_refused_level_is_counted_and_not_answered():
    fleet = FleetEstimator("layout2")
    fleet.start("c", "c", "c", run_msg("r", 0.5, level="cell"))
    assert fleet.counters.refused == 1
    assert fleet.step([Row("c", 0, 0.0, 1.0, 3.7, 25.0)]) == []


def test_shard_ring_moves_only_the_leavers_routes_and_back():
    routes = [f"fleet-{i:04d}" for i in range(2000)]
    rings = {k: ShardRing(k, {1, 2, 3}) for k in (1, 2, 3)}
    owner = {r: rings[1].owner(r) for r in routes}
    assert all(rings[k].owner(r) == owner[r] for k in rings for r in routes[:100])
    counts = np.bincount([owner[r] for r in routes], minlength=4)[1:]
    assert counts.min() > 500  # about a third each
    rings[1].set_live({1, 3})  # shard 2 left
    after = {r: rings[1].owner(r) for r in routes}
    assert all(after[r] == owner[r] for r in routes if owner[r] != 2)
    assert {after[r] for r in routes if owner[r] == 2} == {1, 3}
    rings[1].set_live({1, 2, 3})
    assert {r: rings[1].owner(r) for r in routes} == owner


def test_reassign_takes_over_from_the_last_followed_estimate():
    owned = {"a": False}
    fleet = FleetEstimator("layout2", owns=lambda route: owned[route])
    fleet.start("a", "a", "a", run_msg("r", 0.5))
    assert fleet.rigs["a"].slot is None
    assert fleet.step([Row("a", 0, 0.0, 1.0, 50.0, 25.0)]) == []
    assert fleet.counters.not_served == 1
    fleet.follow("a", 41, 4.1, 0.4321)
    owned["a"] = True
    assert fleet.reassign() == {"taken": ["a"], "released": []}
    assert fleet.step([Row("a", 41, 4.1, 1.0, 50.0, 25.0)])[0].soc == 0.4321  # already answered
    ans = fleet.step([Row("a", 42, 4.2, 1.0, 50.0, 25.0)])
    alone = make_estimator("layout2")
    alone.reset(0.4321)
    assert ans[0].soc == alone.step(1.0, 50.0, 25.0, 4.2 - 4.1)


def _gw_tick(gw, fleet, slots, k, current_A=5.0):
    """One tick of gateway rows for `slots` (sample k, time 0.1 k): (answered slots, socs)."""
    slots = np.asarray(slots, dtype=np.int64)
    n = len(slots)
    rows, soc = gw.step(
        slots, np.full(n, k, dtype=np.uint64), np.full(n, 0.1 * k), np.full(n, current_A),
        np.full(n, 50.0), np.full(n, 25.0), np.ones(n, dtype=bool), fleet.counters,
    )  # fmt: skip
    return slots[rows].tolist(), soc


def _gw_starts(slots, run_id="r"):
    from codec.batch import BatchStart

    return [BatchStart(s, f"rig{s}", run_id, "fleet", 10**6, 0.1, 0.5) for s in slots]


def test_a_gateway_rows_before_any_start_are_dropped_not_a_crash():
    fleet = FleetEstimator("layout2")
    gw = fleet.gateway("gw")
    assert _gw_tick(gw, fleet, [0, 3, 70], 0)[0] == []  # nothing known yet: all dropped
    assert fleet.counters.before_start == 3
    gw.start_many(_gw_starts([3]), serve=True)
    assert _gw_tick(gw, fleet, [0, 3, 70], 1)[0] == [3]


def test_a_gateway_rig_left_out_of_its_batches_expires_alone():
    clock = [0.0]
    fleet = FleetEstimator("layout2", idle_timeout_s=2.0, clock=lambda: clock[0])
    gw = fleet.gateway("gw")
    gw.start_many(_gw_starts([0, 1, 2]), serve=True)
    for k in range(40):  # rig 2 falls silent after 1 s; the gateway keeps ticking
        clock[0] = 0.1 * k
        gw = fleet.gateway("gw")
        slots = [0, 1, 2] if k < 10 else [0, 1]
        gw.touch(slots)
        assert _gw_tick(gw, fleet, slots, k)[0] == slots
        fleet.expire()
    assert fleet.counters.expired == 1 and gw.active[:3].tolist() == [True, True, False]
    assert len(fleet._steppers["pack"]) == 2  # its stepper slot was freed
    clock[0] = 10.0  # the whole gateway silent: everything goes
    fleet.expire()
    assert fleet.gateways == {} and fleet.counters.expired == 3
    assert len(fleet._steppers["pack"]) == 0


def test_a_gateway_handed_to_another_shard_resumes_from_its_last_estimates():
    a, b = FleetEstimator("layout2"), FleetEstimator("layout2")
    ga = a.gateway("gw")
    ga.start_many(_gw_starts([0, 5, 9]), serve=True)
    for k in range(20):
        done, soc_a = _gw_tick(ga, a, [0, 5, 9], k, current_A=3.0 + k)
    record = msgpack.unpackb(msgpack.packb(ga.export()))  # as it travels
    ga.release_all()
    # b never saw the starts (a shard that just (re)joined): the record brings the runs
    assert b.adopt_gateway("gw", record) == 3
    gb = b.gateways["gw"]
    assert gb.take_all() == 3
    assert _gw_tick(gb, b, [0, 5, 9], 19)[1].tolist() == soc_a.tolist()  # a resend: cached
    done, soc_b = _gw_tick(gb, b, [0, 5, 9], 20, current_A=1.0)
    for slot, soc in zip(done, soc_b.tolist(), strict=True):
        alone = make_estimator("layout2")
        alone.reset(float(soc_a[[0, 5, 9].index(slot)]))
        assert soc == alone.step(1.0, 50.0, 25.0, 0.1 * 20 - 0.1 * 19)
    # a slot holding another (later) run here keeps it; a malformed record changes nothing
    gb.start_many(_gw_starts([5], run_id="later"), serve=True)
    assert b.adopt_gateway("gw", record) == 2 and gb.run_id[5] == "later"
    bad = dict(record, slot=record["slot"][:1])
    with pytest.raises(ValueError, match="different lengths"):
        b.adopt_gateway("gw", bad)


# --- real processes over Zenoh ---------------------------------------------------------------


def _conf(listen=(), connect=()) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
        # reconnect to a restarted shard within 0.2 s (zenoh's default: 1 s, doubling to 4 s)
        c.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 200}')
    return c


class FleetClient:
    """A stock-zenoh fleet of rigs: run starts, measurements per tick, estimates collected."""

    def __init__(self, endpoints: list[str], prefix: str, n: int) -> None:
        self.session = zenoh.open(_conf(connect=endpoints))
        self.prefix, self.n = prefix, n
        self.rigs = [f"{prefix}-{i:03d}" for i in range(n)]
        self.data = {r: inputs(i, 2000) for i, r in enumerate(self.rigs)}
        self.lock = threading.Lock()
        self.got: dict[str, list[tuple[int, float, str]]] = {r: [] for r in self.rigs}
        dec = Decoder(Estimate)

        def on_est(sample):
            rig = str(sample.key_expr).split("/")[1]
            e = dec.decode(sample.payload.to_bytes())
            with self.lock:
                self.got[rig].append((e.seq, e.soc, e.model))

        self.sub = self.session.declare_subscriber(
            f"soc-hil/{prefix}-$*/estimator/estimate", on_est
        )
        block = zenoh.CongestionControl.BLOCK  # lossless (zenoh's default drops)
        self.pubs = {
            r: (
                self.session.declare_publisher(f"soc-hil/{r}/plant/run", congestion_control=block),
                self.session.declare_publisher(
                    f"soc-hil/{r}/plant/measurement", congestion_control=block
                ),
            )
            for r in self.rigs
        }
        self.tick = 0

    def start(self) -> None:
        for i, r in enumerate(self.rigs):
            self.pubs[r][0].put(encode(run_msg(f"run-{r}", 0.4 + 0.001 * i)))

    def send_tick(self) -> None:
        k = self.tick
        for r in self.rigs:
            i, v, t = self.data[r][k]
            self.pubs[r][1].put(encode(Measurement(k, k * 0.1, float(i), float(v), float(t))))
        self.tick += 1

    def answered(self, seq: int) -> int:
        with self.lock:
            return sum(any(s == seq for s, _, _ in self.got[r]) for r in self.rigs)

    def close(self) -> None:
        self.session.close()


def _estimator(args: list[str], ready: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "nodes.cli", "-v", "estimator", "--no-state", *args]
    return subprocess.Popen(
        [*cmd, "--ready-file", ready], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env
    )


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out.decode(errors="replace")


def _ready(path: str, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    assert wait_until(lambda: os.path.exists(path) or proc.poll() is not None, timeout_s)
    assert proc.poll() is None, _stop(proc)


def test_one_estimator_serves_every_matching_rig_once_exactly_as_alone(tmp_path):
    port = free_tcp_ports(["est"])["est"]
    ep = f"tcp/127.0.0.1:{port}"
    prefix = f"fl{uuid.uuid4().hex[:6]}"
    ready = str(tmp_path / "est.ready")
    est = _estimator(["--rig", f"{prefix}-*", "--listen", ep, "--model", "layout2"], ready)
    client = None
    try:
        _ready(ready, est)
        client = FleetClient([ep], prefix, 20)
        other = client.session.declare_publisher("soc-hil/otherrig/plant/measurement")
        time.sleep(0.3)  # the estimator's subscription to reach the client's routing
        client.start()
        for _ in range(60):
            client.send_tick()
            other.put(encode(Measurement(0, 0.0, 1.0, 50.0, 25.0)))  # not matching: ignored
            time.sleep(0.01)
        assert wait_until(lambda: client.answered(59) == 20, 10)
        time.sleep(0.3)
        for i, r in enumerate(client.rigs):
            seqs = [s for s, _, _ in client.got[r]]
            assert seqs == list(range(60)), r  # each measurement answered once, in order
            alone = make_estimator("layout2")
            alone.reset(0.4 + 0.001 * i)
            want = [alone.step(*client.data[r][k], 0.1) for k in range(60)]
            assert [soc for _, soc, _ in client.got[r]] == want
    finally:
        if client:
            client.close()
        out = _stop(est)
    assert "estimator done" in out, out
    stats = estimator_done_stats(out)
    # a measurement that found the service idle was answered on the receiving thread, the
    # others (a tick's 20 arrive at once) queued and were stepped in batches
    assert 0 < stats["inline_steps"] < 1200 and stats["answered"] == 1200, stats


def test_a_fleet_estimator_shrugs_off_bad_payloads(tmp_path):
    """Garbage on the per-rig, batch and handoff keys is counted and skipped; the rigs after it
    are answered as usual."""
    port = free_tcp_ports(["est"])["est"]
    ep = f"tcp/127.0.0.1:{port}"
    prefix = f"bad{uuid.uuid4().hex[:6]}"
    ready = str(tmp_path / "est.ready")
    est = _estimator(
        ["--rig", f"{prefix}-*", "--shard", "1/1", "--shard-group", prefix, "--listen", ep], ready
    )
    client = None
    try:
        _ready(ready, est)
        client = FleetClient([ep], prefix, 3)
        s = client.session
        time.sleep(1.5)  # past the join grace
        junk = [b"", b"\xc1", b"\x93\x01\x02", b"\x80" * 64, b"\xff" * 2000]
        for payload in junk:
            s.put(f"soc-hil/{prefix}-000/plant/measurement", payload)
            s.put(f"soc-hil/{prefix}-000/plant/run", payload)
            s.put(f"soc-hil/{prefix}-gw/gateway/batch", payload)
            s.put(f"soc-hil/@shards/{prefix}/handoff", payload)
        client.start()
        for _ in range(20):
            client.send_tick()
            time.sleep(0.02)
        assert wait_until(lambda: client.answered(19) == 3, 10)
    finally:
        if client:
            client.close()
        out = _stop(est)
    transport = json.loads(out.split(" transport ", 1)[1].splitlines()[0])
    assert transport["measurement"]["rejected"] == len(junk) - 1  # the 2,000 bytes: oversized
    assert transport["measurement"]["oversized"] == 1
    assert transport["measurement_batch"]["rejected"] == len(junk)
    assert transport["handoff"]["rejected"] == len(junk)
    assert transport["run"]["rejected"] + transport["run"]["oversized"] == len(junk)


def _shard(k: int, prefix: str, ep_listen: str, connect: list[str], ready: str):
    args = ["--rig", f"{prefix}-*", "--shard", f"{k}/2", "--shard-group", prefix, "--listen"]
    args += [ep_listen, *sum((["--connect", c] for c in connect), [])]
    return _estimator(args, ready)


def test_two_shards_answer_every_measurement_once_and_fail_over(tmp_path):
    p1, p2 = free_tcp_ports(["s1", "s2"]).values()
    e1, e2 = f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"
    prefix = f"sh{uuid.uuid4().hex[:6]}"
    r1, r2 = str(tmp_path / "s1.ready"), str(tmp_path / "s2.ready")
    s1 = _shard(1, prefix, e1, [], r1)
    s2 = _shard(2, prefix, e2, [e1], r2)
    client = None
    try:
        _ready(r1, s1)
        _ready(r2, s2)
        time.sleep(1.5)  # both past their join grace
        client = FleetClient([e1, e2], prefix, 200)
        time.sleep(0.5)
        client.start()
        time.sleep(0.3)
        for _ in range(30):
            client.send_tick()
            time.sleep(0.1)
        assert wait_until(lambda: client.answered(29) == 200, 10)
        with client.lock:
            for r in client.rigs:
                assert [s for s, _, _ in client.got[r]] == list(range(30)), r
        # shard 2 killed mid-run: within 2 s every rig is answered again
        s2.send_signal(signal.SIGKILL)
        s2.wait(10)
        t_kill = time.monotonic()
        sent_s = {}  # tick -> seconds after the kill it was sent
        while time.monotonic() - t_kill < 3.5:
            sent_s[client.tick] = time.monotonic() - t_kill
            client.send_tick()
            time.sleep(0.1)
        assert wait_until(lambda: client.answered(client.tick - 1) == 200, 10)
        # the takeover time: every tick sent from then on is answered for every rig (how long
        # an answer then takes on this busy box is the latency, measured by the benchmarks)
        ticks = sorted(sent_s)
        full = [client.answered(k) == 200 for k in ticks]
        first = next(i for i in range(len(ticks)) if all(full[i:]))
        recovered_at = sent_s[ticks[first]]
        assert recovered_at <= 2.0, (recovered_at, full)
        with client.lock:
            dup = [
                r
                for r in client.rigs
                if len({s for s, _, _ in client.got[r]}) != len(client.got[r])
            ]
        assert dup == []  # nothing answered twice
        # shard 2 returns: its rigs move back, and none is answered twice
        s2 = _shard(2, prefix, e2, [e1], r2 + "b")
        _ready(r2 + "b", s2)
        for _ in range(40):
            client.send_tick()
            time.sleep(0.1)
        last = client.tick - 1
        back = wait_until(lambda: client.answered(last) == 200, 10)
        if not back:
            missing = [r for r in client.rigs if all(s != last for s, _, _ in client.got[r])]
            pytest.fail(
                f"{len(missing)} rigs unanswered after the return: {missing[:5]}\n"
                f"{_stop(s1)}\n---\n{_stop(s2)}"
            )
        with client.lock:
            dup = [
                r
                for r in client.rigs
                if len({s for s, _, _ in client.got[r]}) != len(client.got[r])
            ]
        assert dup == []
        # now shard 1 is killed: the returned shard 2, which came up after every run start,
        # knows shard 1's rigs from its handoff (`known`) and takes them over
        s1.send_signal(signal.SIGKILL)
        s1.wait(10)
        for _ in range(30):
            client.send_tick()
            time.sleep(0.1)
        last = client.tick - 1
        if not wait_until(lambda: client.answered(last) == 200, 10):
            missing = [r for r in client.rigs if all(s != last for s, _, _ in client.got[r])]
            pytest.fail(f"{len(missing)} rigs unanswered after shard 1 died\n{_stop(s2)}")
        with client.lock:
            assert all(len({s for s, _, _ in g}) == len(g) for g in client.got.values())
    finally:
        if client:
            client.close()
        out1 = _stop(s1)
        out2 = _stop(s2)
    stats = estimator_done_stats(out2)
    assert stats["taken"] > 150 and stats["answered"] > 0, out2  # its own rigs, then shard 1's
    assert "handed over" in out1, out1


class GatewayClient:
    """A stock-zenoh gateway: one measurement batch per tick for `n` rigs, answers collected."""

    def __init__(self, endpoints: list[str], name: str, n: int) -> None:
        from codec.batch import decode_estimate_batch

        self.session = zenoh.open(_conf(connect=endpoints))
        self.name, self.n, self.tick = name, n, 0
        self.lock = threading.Lock()
        self.got: list[tuple[int, int]] = []  # (slot, sample) of every answered row

        def on_batch(sample):
            e = decode_estimate_batch(sample.payload.to_bytes())
            with self.lock:
                self.got += zip(e.slot.tolist(), e.sample.tolist(), strict=True)

        self.sub = self.session.declare_subscriber(f"soc-hil/{name}/estimator/batch", on_batch)
        self.pub = self.session.declare_publisher(
            f"soc-hil/{name}/gateway/batch", congestion_control=zenoh.CongestionControl.BLOCK
        )

    def send_tick(self) -> None:
        from codec.batch import MeasurementBatch, encode_batch

        k, n = self.tick, self.n
        starts = tuple(_gw_starts(range(n), run_id=f"{self.name}-run")) if k == 0 else ()
        self.pub.put(encode_batch(MeasurementBatch(
            seq=k, slot=np.arange(n, dtype=np.uint32), sample=np.full(n, k, dtype=np.uint64),
            time_s=np.full(n, 0.1 * k), current_A=np.linspace(-5.0, 20.0, n),
            voltage_V=np.full(n, 50.0), temperature_C=np.full(n, 25.0), starts=starts,
        )))  # fmt: skip
        self.tick += 1

    def answered(self, sample: int) -> int:
        with self.lock:
            return sum(1 for _, k in self.got if k == sample)

    def close(self) -> None:
        self.session.close()


def test_a_gateway_fails_over_and_moves_back_to_its_returning_shard(tmp_path):
    """A gateway served by shard 2: shard 2 killed with -9, shard 1 takes it on at once; shard 2
    back (a new process that never saw the gateway's run starts): the gateway is handed back
    and served by it, no row answered twice."""
    p1, p2 = free_tcp_ports(["s1", "s2"]).values()
    e1, e2 = f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"
    prefix = f"gw{uuid.uuid4().hex[:6]}"
    ring = ShardRing(1, {1, 2})
    name = next(f"{prefix}-{i}" for i in range(100) if ring.owner(f"{prefix}-{i}") == 2)
    r1, r2 = str(tmp_path / "s1.ready"), str(tmp_path / "s2.ready")
    s1 = _shard(1, prefix, e1, [], r1)
    s2 = _shard(2, prefix, e2, [e1], r2)
    client = None
    n = 20

    def ticks(count: int) -> None:
        for _ in range(count):
            client.send_tick()
            time.sleep(0.1)

    try:
        _ready(r1, s1)
        _ready(r2, s2)
        time.sleep(1.5)  # both past their join grace
        client = GatewayClient([e1, e2], name, n)
        time.sleep(0.5)
        ticks(10)
        assert wait_until(lambda: client.answered(9) == n, 10)
        s2.send_signal(signal.SIGKILL)
        s2.wait(10)
        ticks(30)
        assert wait_until(lambda: client.answered(client.tick - 1) == n, 10)
        s2 = _shard(2, prefix, e2, [e1], r2 + "b")
        _ready(r2 + "b", s2)
        ticks(40)
        last = client.tick - 1
        assert wait_until(lambda: client.answered(last) == n, 10), _stop(s2)
        # the last 2 s: every row answered (the move is over)
        per_tick = [client.answered(k) for k in range(client.tick)]
        assert all(c == n for c in per_tick[-20:])
        with client.lock:
            assert len(set(client.got)) == len(client.got)  # nothing answered twice
    finally:
        if client:
            client.close()
        out1 = _stop(s1)
        out2 = _stop(s2)
    stats = estimator_done_stats(out2)
    assert stats["taken"] >= 1 and stats["answered"] >= 20 * n, out2  # the returned shard
    assert stats["handoffs_received"] == n, out2
    assert "handed over" in out1, out1


_CLIENT = r"""
import json, sys, threading, time, zenoh
from codec import Decoder, Estimate, Measurement, RunControl, encode
router, prefix, n, ticks = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("connect/endpoints", json.dumps([router]))
s = zenoh.open(c)
BLOCK = zenoh.CongestionControl.BLOCK  # lossless: the default for put is to drop when congested
got, lock, dec = {}, threading.Lock(), Decoder(Estimate)
def on_est(sample):
    e = dec.decode(sample.payload.to_bytes())
    with lock:
        got.setdefault(str(sample.key_expr).split("/")[1], []).append(e.seq)
sub = s.declare_subscriber(f"soc-hil/{prefix}-$*/estimator/estimate", on_est)
rigs = [f"{prefix}-{i:03d}" for i in range(n)]
time.sleep(1.0)
for r in rigs:
    run = RunControl(0, "start", "run-" + r, "x", 10**6, 0.1, 0.5)
    s.put(f"soc-hil/{r}/plant/run", encode(run), congestion_control=BLOCK)
for k in range(ticks):
    for r in rigs:
        s.put(f"soc-hil/{r}/plant/measurement", encode(Measurement(k, k * 0.1, 10.0, 50.0, 25.0)),
              congestion_control=BLOCK)
    time.sleep(0.1)
time.sleep(2.0)
with lock:
    print(json.dumps(got), flush=True)
s.close()
"""

_PLAIN_ROUTER = r"""
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
with zenoh.open(c):
    print("up", flush=True)
    time.sleep(3600)
"""


@pytest.mark.timeout(150)
def test_two_shards_on_two_hosts_behind_a_router(tmp_path):
    """Network namespaces: a Zenoh router, two shard hosts and a client host; every measurement
    of 50 rigs answered once, by both shards between them."""
    from tests.netns import network_hosts

    prefix = f"nx{uuid.uuid4().hex[:6]}"
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": repo, "PYTHONUNBUFFERED": "1"}
    with network_hosts(["router", "shard1", "shard2", "client"]) as net:
        router = f"tcp/{net.ip['router']}:7447"
        r = net.run("router", [sys.executable, "-c", _PLAIN_ROUTER, router],
                    stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
        assert r.stdout.readline().strip() == "up"
        shards = []
        for k in (1, 2):
            ready = tmp_path / f"s{k}.ready"
            cmd = [sys.executable, "-m", "nodes.cli", "-v", "estimator", "--no-state", "--rig",
                   f"{prefix}-*", "--shard", f"{k}/2", "--mode", "client", "--connect", router,
                   "--no-multicast-scouting", "--ready-file", str(ready)]  # fmt: skip
            shards.append((net.run(f"shard{k}", cmd, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, env=env), ready))  # fmt: skip
        for proc, ready in shards:
            _ready(str(ready), proc)
        time.sleep(1.5)  # past the join grace
        client = net.run("client", [sys.executable, "-c", _CLIENT, router, prefix, "50", "30"],
                         stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
        out, _ = client.communicate(timeout=60)
        got = json.loads(out.strip().splitlines()[-1])
        logs = [_stop(p) for p, _ in shards]
    assert sorted(got) == [f"{prefix}-{i:03d}" for i in range(50)]
    bad = {r: seqs for r, seqs in got.items() if seqs != list(range(30))}
    assert not bad, f"{json.dumps(bad)}\n" + "\n".join(logs)
    answered = [estimator_done_stats(log)["answered"] for log in logs]
    assert sum(answered) == 50 * 30 and min(answered) > 0, answered


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["plant", "--cycle", "udds", "--rig", "*"], "bad --rig '*': a rig pattern is served"),
        (["evaluator", "--rig", "x*"], "bad --rig 'x*': a rig pattern is served only by"),
        (["estimator", "--rig", "f-*", "--transport", "udp"], "served over --transport zenoh"),
        (["estimator", "--rig", "f-*", "--state-dir", "s"], "--state-dir is for one rig"),
        (["estimator", "--shard", "3/2"], "bad --shard '3/2': expected K/N"),
        (["estimator", "--rig", "a/b*"], "bad rig pattern 'a/b*'"),
        (["estimator", "--rig", "f-*", "--idle-timeout-s", "0"], "--idle-timeout-s"),
    ],
)
def test_fleet_arguments_are_checked_with_one_line(argv, message, capsys, tmp_path):
    from nodes.cli import main

    assert main([*argv, *(["--out", str(tmp_path)] if argv[0] == "evaluator" else [])]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert message in err.splitlines()[-1]  # one line (after argparse's usage, for its own)
