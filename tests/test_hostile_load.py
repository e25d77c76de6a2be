"""Live hostile load: a clean lockstep run survives >= 10,000 hostile payloads on its streams.

Per transport, an estimator and an evaluator serve in threads of this process (as in
tests/test_rig.py) and a plant sends a lockstep run of `N_SAMPLES` (the estimator sleeps
`STEP_DELAY_S` per step, so the run lasts seconds). Meanwhile a fourth sender publishes hostile
payloads on the measurement, run and estimate streams. Each one has a known effect:

- *rejected* (the stream's decoder raises DecodeError: random bytes, truncated and mutated valid
  messages, valid messages of another type, NaN/inf/out-of-range/wrong-typed fields, bad maps)
  or *oversized* (over 1024 bytes): counted by every listener's transport, nothing else;
- valid messages whose effect is known: an old measurement replayed (the estimator drops it as
  stale; the evaluator rewrites the same values), an estimate for a seq the evaluator already
  has (a duplicate: the first one wins), an estimate beyond the run (out of range), the run's
  start again (a repeat, ignored) and the end of another run (ignored).

Afterwards the HIL estimates equal the offline simulation bit for bit (identical_to_sim, 0
lost), and the counters account for the hostile messages: exactly over UDP (every datagram was
delivered: the kernel's per-socket drop counters are checked), at most as many as were sent and
more than none over Zenoh.
"""

from __future__ import annotations

import json
import logging
import math
import random
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest

from codec.keys import key
from codec.messages import (
    MAX_PAYLOAD_BYTES,
    UINT64_MAX,
    DecodeError,
    Decoder,
    Estimate,
    Measurement,
    Reference,
    RunControl,
    encode,
)
from nodes.estimator import make_estimator, run_offline
from nodes.estimator.peer import EstimatorService
from nodes.estimator.peer import serve as serve_estimator
from nodes.evaluator.peer import Evaluator, ModelResolver
from nodes.evaluator.peer import serve as serve_evaluator
from nodes.plant.peer import publish_run, run_from_csv, wire_name
from nodes.runtime import Pace, StopFlag
from tests.helpers import wait_until

pytestmark = pytest.mark.timeout(120)
log = logging.getLogger(__name__)

MODEL = "layout2"
N_SAMPLES = 400
#: the estimator's sleep per step, s: the lockstep run lasts ~N_SAMPLES * STEP_DELAY_S
STEP_DELAY_S = 0.02
N_HOSTILE = 10_200
#: hostile payloads per second (all streams together)
HOSTILE_RATE = 2_500.0
#: the sender stops when the estimator is this many samples from the end (queues drain)
END_MARGIN = 80
RUN_ID = "clean-run"
STREAMS = ("measurement", "run", "estimate")
#: the peers that listen to each attacked stream
LISTENERS = {
    "measurement": ("estimator", "evaluator"),
    "run": ("estimator", "evaluator"),
    "estimate": ("evaluator", "plant"),
}
STREAM_TYPE = {"measurement": Measurement, "run": RunControl, "estimate": Estimate}


# --- the hostile payloads whose only effect is a counter ---------------------------------------


def _valid_examples(run) -> dict[str, list[bytes]]:
    """Valid encodings of every type (from the run's own values) to truncate, mutate and send
    on the wrong stream."""
    k = 7
    return {
        "measurement": [
            encode(Measurement(k, run.time_s[k], run.current_A[k], run.voltage_V[k], 25.0))
        ],
        "reference": [encode(Reference(k, float(run.time_s[k]), 0.6, 1.0))],
        "estimate": [encode(Estimate(k, float(run.time_s[k]), 0.6, "layout2:0123abcd", 3.0))],
        "run": [
            encode(RunControl(0, "start", "other", "x", 10, 0.1, 0.5)),
            encode(RunControl(1, "end", RUN_ID, wire_name(run.name), run.n, 0.1, 0.5, "cell")),
        ],
    }


def _bad_map(rng: random.Random, stream: str, run) -> bytes:
    """A map of the stream's type with one field (or ``v``/``type``) non-finite, out of range,
    of the wrong type or missing (one that happens to be valid is filtered out later)."""
    obj = msgpack.unpackb(_valid_examples(run)[stream][0])
    name = rng.choice(list(obj))
    bad = rng.choice(
        [math.nan, -math.nan, math.inf, -math.inf, -1e12, 1e300, -1, True, None, "1", b"\x00"]
        + [[1.0], {"x": 1}, "\u00e9" * 3, "a\nb", "x" * 200, "bogus", "reference", 2, ...]
    )
    if bad is ...:
        del obj[name]
    else:
        obj[name] = bad
    return msgpack.packb(obj, use_bin_type=True)


def _mutate(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(len(out))
        op = rng.random()
        if op < 0.5:
            out[i] = rng.randrange(256)
        elif op < 0.75:
            del out[i]
        else:
            out[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 4)))
    return bytes(out)


def make_junk(rng: random.Random, stream: str, run) -> bytes:
    """One hostile payload for `stream` of a random kind (may happen to be valid: see
    `hostile_junk`)."""
    valid = _valid_examples(run)
    kind = rng.choice(
        ["random", "truncated", "mutated", "wrong_type", "bad_map", "oversized", "not_a_map"]
    )
    if kind == "random":
        return rng.randbytes(rng.randint(1, 120))
    if kind == "truncated":
        data = rng.choice(valid[stream])
        return data[: rng.randint(1, len(data) - 1)]
    if kind == "mutated":
        return _mutate(rng, rng.choice(valid[stream]))
    if kind == "wrong_type":
        others = [s for s in valid if s != stream]
        return rng.choice(valid[rng.choice(others)])
    if kind == "bad_map":
        return _bad_map(rng, stream, run)
    if kind == "oversized":
        head = rng.choice(valid[stream] + [b""])
        return head + rng.randbytes(MAX_PAYLOAD_BYTES + 1 - len(head) + rng.randint(0, 300))
    obj = rng.choice([[1, 2, 3], "measurement", 1.5, None, {1: 2}, {"v": [1]}, [{"v": 1}]])
    return msgpack.packb(obj, use_bin_type=True)


@dataclass
class Junk:
    stream: str
    payload: bytes
    effect: str  # "rejected" | "oversized"


def hostile_junk(n: int, run, seed: int = 1) -> list[Junk]:
    """`n` payloads spread over the attacked streams, each rejected by its stream's decoder or
    oversized (a random one that happens to decode is drawn again)."""
    rng = random.Random(seed)
    decoders = {s: Decoder.for_stream(s) for s in STREAMS}
    out: list[Junk] = []
    while len(out) < n:
        stream = rng.choice(STREAMS)
        payload = make_junk(rng, stream, run)
        if len(payload) > MAX_PAYLOAD_BYTES:
            out.append(Junk(stream, payload, "oversized"))
            continue
        try:
            decoders[stream].decode(payload)
        except DecodeError:
            out.append(Junk(stream, payload, "rejected"))
    return out


# --- the rig --------------------------------------------------------------------------------------


class SlowSteps:
    """The estimator, `delay_s` slower per step (so that the lockstep run lasts seconds)."""

    def __init__(self, inner, delay_s: float) -> None:
        self.inner, self.delay_s = inner, delay_s
        self.name, self.model_id = inner.name, inner.model_id

    def reset(self, initial_soc: float) -> None:
        self.inner.reset(initial_soc)

    def step(self, current_A, voltage_V, temperature_C, dt_s):
        time.sleep(self.delay_s)
        return self.inner.step(current_A, voltage_V, temperature_C, dt_s)


class KeepingEvaluator(Evaluator):
    """An evaluator that keeps its finished runs (their arrays and counters) for the test."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.kept = []

    def finish(self, st) -> None:
        self.kept.append(st)
        super().finish(st)


@dataclass
class Rig:
    est_t: object
    eval_t: object
    plant_t: object
    send: object  # send(stream, payload): to every listener of the stream
    tmp: object
    service: EstimatorService = field(init=False)
    evaluator: KeepingEvaluator = field(init=False)

    def __post_init__(self) -> None:
        self.service = EstimatorService(
            MODEL, make=lambda spec, **kw: SlowSteps(make_estimator(spec, **kw), STEP_DELAY_S)
        )
        self.evaluator = KeepingEvaluator(
            self.tmp, ModelResolver([MODEL]), self.eval_t.name, record=False
        )
        self.stop_est, self.stop_eval = StopFlag(), StopFlag()
        est_ready, eval_ready = self.tmp / "est.ready", self.tmp / "eval.ready"
        self.threads = [
            threading.Thread(
                target=serve_estimator,
                args=(self.est_t, self.service, self.stop_est, 0, str(est_ready)),
                daemon=True,
            ),
            threading.Thread(
                target=serve_evaluator,
                args=(self.eval_t, self.evaluator, self.stop_eval, 1, str(eval_ready)),
                daemon=True,
            ),
        ]
        for t in self.threads:
            t.start()
        assert wait_until(lambda: est_ready.exists() and eval_ready.exists(), 10)

    def last_seq(self) -> int:
        state = self.service.rigs.get(self.est_t.rig)
        if state is None or state.run_id != RUN_ID or state.last_seq is None:
            return -1
        return state.last_seq

    def stop(self) -> None:
        self.stop_est.set()
        self.stop_eval.set()
        for t in self.threads:
            t.join(30)


def counters(rig: Rig) -> dict[str, dict[str, object]]:
    """role -> stream -> StreamCounters of the attacked streams."""
    ts = {"estimator": rig.est_t, "evaluator": rig.eval_t, "plant": rig.plant_t}
    return {role: {s: t.counters(s) for s in STREAMS} for role, t in ts.items()}


class HostileSender:
    """Sends the junk and, among it, valid messages of known effect built from the live state
    of the run (what it has answered and recorded so far)."""

    def __init__(self, rig: Rig, run) -> None:
        self.rig, self.run = rig, run
        self.sent: Counter = Counter()  # (stream, effect) -> payloads
        self.rng = random.Random(2)
        self.kinds = ["stale", "duplicate", "beyond", "start_again", "other_end"]

    def _measurement(self, k: int) -> bytes:
        r = self.run
        return encode(
            Measurement(k, r.time_s[k], r.current_A[k], r.voltage_V[k], r.temperature_C[k])
        )

    def valid_message(self, i: int) -> tuple[str, bytes, str] | None:
        """(stream, payload, effect) of the i-th valid hostile message, None when the run is
        not far enough for it yet."""
        kind = self.kinds[i % len(self.kinds)]
        last = self.rig.last_seq()
        cur = self.rig.evaluator.collector.current
        if kind == "stale" and last >= 2:  # older than the last answered: dropped as stale
            return "measurement", self._measurement(self.rng.randrange(last - 1)), "stale"
        if kind == "duplicate" and cur is not None and last >= 2:
            have = np.flatnonzero(np.isfinite(cur["est_arrival_s"][: last - 1]))
            if have.size:
                k = int(self.rng.choice(have))
                est = Estimate(k, float(self.run.time_s[k]), 1.5, "layout2:forged00", 1.0)
                return "estimate", encode(est), "duplicate"
        if kind == "beyond":
            seq = self.rng.choice([self.run.n, self.run.n + 1, UINT64_MAX])
            return "estimate", encode(Estimate(seq, 0.0, 0.5, "x", 1.0)), "beyond"
        if kind == "start_again":  # the run's own start, repeated: ignored
            msg = RunControl(0, "start", RUN_ID, "evil", 5, 0.5, 0.1, "cell")
            return "run", encode(msg), "ignored"
        if kind == "other_end":  # the end of a run that is not this one: ignored
            msg = RunControl(1, "end", "not-" + RUN_ID, "x", 1, 0.1, 0.5)
            return "run", encode(msg), "ignored"
        return None

    def run_load(self, junk: list[Junk]) -> None:
        """Send every junk payload, and a valid one after every 20, at `HOSTILE_RATE`, while
        the run is in progress; fails if the run gets too close to its end first."""
        assert wait_until(lambda: self.rig.last_seq() >= 5, 15), "the clean run did not start"
        t0 = time.perf_counter()
        n_valid = 0
        for i, j in enumerate(junk):
            assert self.rig.last_seq() < self.run.n - END_MARGIN, (
                f"the run ended before the load: {i} of {len(junk)} sent"
            )
            delay = t0 + i / HOSTILE_RATE - time.perf_counter()
            if delay > 0.001:
                time.sleep(delay)
            self.rig.send(j.stream, j.payload)
            self.sent[j.stream, j.effect] += 1
            if i % 20 == 19:
                valid = self.valid_message(n_valid)
                n_valid += 1
                if valid is not None:
                    stream, payload, effect = valid
                    self.rig.send(stream, payload)
                    self.sent[stream, effect] += 1


# --- transports ---------------------------------------------------------------------------------


def udp_socket_drops(ports: set[int]) -> int:
    """Datagrams the kernel dropped on the UDP sockets bound to `ports` (full receive buffer)."""
    drops = 0
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            cols = line.split()
            if int(cols[1].split(":")[1], 16) in ports:
                drops += int(cols[-1])
    return drops


@pytest.fixture
def zenoh_rig(zenoh_transports, tmp_path):
    import zenoh

    est_t, eval_t, plant_t, hostile = zenoh_transports(4)
    pubs = {
        s: hostile.session.declare_publisher(
            key(hostile.rig, s), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for s in STREAMS
    }
    rig = Rig(est_t, eval_t, plant_t, lambda stream, payload: pubs[stream].put(payload), tmp_path)
    yield rig
    rig.stop()
    for p in pubs.values():
        p.undeclare()


@pytest.fixture
def udp_rig(udp_transports, udp_base, tmp_path):
    from nodes.transport.cli import UDP_PORT_OFFSETS

    est_t, eval_t, plant_t = (udp_transports(r) for r in ("estimator", "evaluator", "plant"))
    targets = {
        s: [("127.0.0.1", udp_base + UDP_PORT_OFFSETS[role, s]) for role in LISTENERS[s]]
        for s in STREAMS
    }
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))

    def send(stream: str, payload: bytes) -> None:
        for target in targets[stream]:
            sock.sendto(payload, target)

    rig = Rig(est_t, eval_t, plant_t, send, tmp_path)
    rig.ports = {port for addrs in targets.values() for _, port in addrs}
    yield rig
    rig.stop()
    sock.close()


# --- the test -----------------------------------------------------------------------------------


def run_under_load(rig: Rig, dataset_dir) -> tuple[dict, HostileSender, dict]:
    """The clean run with the hostile load alongside; (plant stats, sender, summary rows)."""
    run = run_from_csv(dataset_dir / "test_a.csv", limit=N_SAMPLES)
    junk = hostile_junk(N_HOSTILE, run)
    sender = HostileSender(rig, run)
    stats: dict = {}

    def plant() -> None:
        stats.update(
            publish_run(
                rig.plant_t,
                run,
                pace=Pace.parse("lockstep"),
                run_id=RUN_ID,
                wait_s=10,
                progress=False,
            )
        )

    plant_thread = threading.Thread(target=plant, daemon=True)
    plant_thread.start()
    try:
        sender.run_load(junk)
    finally:
        plant_thread.join(60)
    rig.threads[1].join(30)  # the evaluator ends after its one run
    assert not rig.threads[1].is_alive(), "the evaluator did not finish the run"
    summary = json.loads((rig.evaluator.out_dir / "summary.json").read_text())
    rows = {r["mode"]: r for r in summary["runs"]}
    return stats, sender, rows | {"run": run}


def check_clean_result(rig: Rig, stats: dict, sender: HostileSender, rows: dict) -> None:
    run = rows["run"]
    assert sum(sender.sent.values()) >= 10_000
    assert stats["answered"] == run.n and stats["lost"] == 0, stats
    hil = rows["hil"]
    assert hil["received"] == run.n and hil["lost"] == 0
    assert hil["identical_to_sim"] is True and hil["max_abs_diff_to_sim"] == 0.0
    (st,) = rig.evaluator.kept
    expected = run_offline(
        make_estimator(MODEL),
        run.current_A,
        run.voltage_V,
        run.temperature_C,
        run.time_s,
        float(run.soc[0]),
    )
    assert np.array_equal(st["est_soc"], expected)  # bit for bit, every sample
    assert np.array_equal(st["current_A"], run.current_A)  # replays left the inputs alone


def observed(rig: Rig) -> dict:
    """(where, counter) -> value, for the counters the hostile load may change."""
    obs = {}
    for role, streams in counters(rig).items():
        for stream, sc in streams.items():
            for what in ("rejected", "oversized", "errors"):
                obs[f"{role}:{stream}", what] = getattr(sc, what)
    state = rig.service.rigs[rig.est_t.rig]
    (st,) = rig.evaluator.kept
    # a plant resend reaches the estimator as a repeat of its last sample (answered again from
    # cache: one more duplicate at the evaluator) or, when the first answer was only slow, as
    # an older one (stale); an old measurement replayed by the load is always stale
    obs["estimator", "stale+resent"] = state.stale + state.resent
    obs["evaluator", "duplicates-resent"] = st.duplicates - state.resent
    obs["evaluator", "beyond"] = st.out_of_range + rig.evaluator.collector.orphans
    return obs


def expected_counts(sender: HostileSender, plant_resent: int) -> dict:
    """(where, counter) -> what `observed` should show if every message arrived: the hostile
    junk counted by each listener of its stream, and the effects of the valid hostile ones."""
    out: Counter = Counter()
    for (stream, effect), n in sender.sent.items():
        if effect in ("rejected", "oversized"):
            for role in LISTENERS[stream]:
                out[f"{role}:{stream}", effect] += n
    out["estimator", "stale+resent"] = sender.sent["measurement", "stale"] + plant_resent
    out["evaluator", "duplicates-resent"] = sender.sent["estimate", "duplicate"]
    out["evaluator", "beyond"] = sender.sent["estimate", "beyond"]
    return dict(out)


def test_hostile_load_over_udp_is_counted_exactly_and_changes_nothing(udp_rig, dataset_dir):
    rig = udp_rig
    stats, sender, rows = run_under_load(rig, dataset_dir)
    check_clean_result(rig, stats, sender, rows)
    assert udp_socket_drops(rig.ports) == 0, "the kernel dropped datagrams: counts not exact"
    want = expected_counts(sender, stats["resent"])
    assert all(v > 0 for k, v in want.items() if k != ("estimator", "stale+resent")), want
    assert wait_until(lambda: all(observed(rig)[k] == v for k, v in want.items()), 10)
    obs = observed(rig)
    log.info("udp: plant %s; sent %s; counted %s", stats, dict(sender.sent), obs)
    assert {k: obs[k] for k in want} == want
    assert all(v == 0 for (_, what), v in obs.items() if what == "errors"), obs


def test_hostile_load_over_zenoh_is_counted_and_changes_nothing(zenoh_rig, dataset_dir):
    rig = zenoh_rig
    stats, sender, rows = run_under_load(rig, dataset_dir)
    check_clean_result(rig, stats, sender, rows)
    want = expected_counts(sender, stats["resent"])
    # lossless publishers: normally every one arrives; the contract is only "at most, some"
    wait_until(lambda: all(observed(rig)[k] >= v for k, v in want.items()), 5)
    obs = observed(rig)
    log.info(
        "zenoh: plant %s; sent %s; counted %s; expected %s", stats, dict(sender.sent), obs, want
    )
    for k, v in want.items():
        assert 0 < obs[k] <= v, (k, obs[k], v)
    assert all(v == 0 for (_, what), v in obs.items() if what == "errors"), obs


def test_junk_is_rejected_by_every_decoder_of_its_stream(dataset_dir):
    """The generator's classification holds: what is sent as junk is junk for each listener."""
    run = run_from_csv(dataset_dir / "test_a.csv", limit=20)
    junk = hostile_junk(3_000, run, seed=3)
    kinds = Counter((j.stream, j.effect) for j in junk)
    assert all(kinds[s, e] > 100 for s in STREAMS for e in ("rejected", "oversized")), kinds
    for j in junk:
        if j.effect == "rejected":
            with pytest.raises(DecodeError):
                Decoder(STREAM_TYPE[j.stream]).decode(j.payload)
        else:
            assert len(j.payload) > MAX_PAYLOAD_BYTES
