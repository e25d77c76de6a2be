"""A fleet of packs from one process: N rigs at a fixed rate over Zenoh, for an estimator service.

Each rig (``<prefix>-0000``, ``<prefix>-0001``, ...) sends a run start on
``soc-hil/<rig>/plant/run``, one measurement per period on ``.../plant/measurement`` and a run
end at the end; one wildcard subscriber takes every rig's ``.../estimator/estimate``. Rig i sends
at offset i/N of the period, so the fleet's measurements are spread evenly over the period as
those of unsynchronised packs are (one burst of N per tick would measure the burst, not the
service). The run ends are sent once every sample is answered, or --deadline-s after the last
send (an end must not overtake a rig's last measurement).

``--batched``: the same fleet through one gateway (docs/fleet.md): one ``measurement_batch`` per
tick on ``soc-hil/<gateway>/gateway/batch`` with every rig's sample, the run starts in the first
message and the ends in the last; the ``estimate_batch`` answers come back on
``soc-hil/<gateway>/estimator/batch``. The gateway's name must match the estimator's --rig
pattern (default ``<prefix>-gw``).

Traces: N pack models stepped live at 10 Hz are too slow in Python for thousands of packs, so a
pool of --traces traces is simulated first with the plant (nodes.plant.datasets: vehicle, energy
management, pack model, current sensor) over the standard drive cycles, each with its own cycle,
strategy (charge-sustaining, or charge-depleting from a high SOC) and true initial SOC, all drawn
from --seed, at the fleet's rate. Each rig plays one trace of the pool (drawn from --seed) from
a phase drawn from --seed (within the first 300 s), and announces the trace's true SOC at that
phase as its run's initial SOC.

Measured per sample: the latency from its send to its estimate's arrival; answered = arrived
within --deadline-s of its send (the answered fraction is of the samples scheduled); late,
unanswered, duplicates; how late the client sent against its schedule (send lag); the client's
own CPU (process CPU seconds per second of wall time). A fleet does not wait for its service: a
measurement the link cannot take is dropped (Zenoh congestion control DROP: it counts as
unanswered), and a tick the client itself could not send within --deadline-s of its time is
skipped (counted). Progress goes to stderr; the summary to stdout (readable, or --json).

Examples:
  soc-hil fleet --rigs 100 --duration-s 30 --connect tcp/127.0.0.1:7447
  soc-hil fleet --rigs 1000 --rate-hz 10 --duration-s 60 --seed 3 --connect tcp/10.0.0.5:7447 --json
  soc-hil fleet --rigs 10000 --batched --gateway fleet-gw --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import struct
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from codec.keys import ROOT, batch_key, key, liveliness_key, validate_rig
from codec.messages import Measurement, RunControl, encode, wire_layout
from nodes.argtypes import int_at_least, positive_float
from nodes.errors import UserError
from nodes.runtime import StopFlag, percentiles

log = logging.getLogger(__name__)

#: phases of the rigs in their traces are drawn from the first this many seconds of a trace
PHASE_SPAN_S = 300.0
#: traces in the pool by default
DEFAULT_TRACES = 8
#: true initial SOC of a trace is drawn from this range; charge-depleting only from DEPLETE_MIN
SOC0_RANGE = (0.35, 0.90)
DEPLETE_MIN_SOC = 0.6
#: largest fleet (rows of one batch message: docs/fleet.md)
MAX_RIGS = 100_000
#: seconds between two progress lines
PROGRESS_EVERY_S = 2.0


# --- traces and the fleet's plan -------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Trace:
    """One simulated pack run: row k is the sample at (k + 1) / rate_hz after its start."""

    name: str
    cycle: str
    strategy: str  # "cs" | "cd"
    soc0: float  # true SOC before row 0
    current_A: np.ndarray  # sensor reading, positive = discharge
    voltage_V: np.ndarray
    temperature_C: np.ndarray
    soc: np.ndarray  # true SOC after each row

    def describe(self) -> dict:
        return {
            "name": self.name,
            "cycle": self.cycle,
            "strategy": self.strategy,
            "soc0": round(self.soc0, 4),
            "rows": int(self.current_A.size),
        }


def make_traces(seed: int, count: int, rows: int, rate_hz: float) -> list[Trace]:
    """`count` traces of `rows` rows at `rate_hz`: cycles, strategies and initial SOCs from
    `seed` (every standard cycle once before any repeats)."""
    from nodes.plant.cycles import CYCLE_NAMES, load_cycle
    from nodes.plant.datasets import Profile, Segment, simulate_profile

    rng = np.random.default_rng([int(seed), 0xF1EE7])
    dt_s = 1.0 / rate_hz
    order = rng.permutation(len(CYCLE_NAMES))
    out = []
    for j in range(count):
        cycle = CYCLE_NAMES[int(order[j % len(CYCLE_NAMES)])]
        soc0 = round(float(rng.uniform(*SOC0_RANGE)), 4)
        strategy = "cd" if soc0 >= DEPLETE_MIN_SOC and rng.random() < 0.5 else "cs"
        cycle_rows = max(1, int(round(load_cycle(cycle).duration_s / dt_s)))
        repeats = -(-rows // cycle_rows)
        name = f"{cycle}_{strategy}_{soc0:.2f}"
        profile = Profile(
            name,
            soc0,
            (Segment(cycle, strategy, soc0),) * repeats,
            duration_s=rows * dt_s,
        )
        cols = simulate_profile(profile, int(rng.integers(2**31)), dt_s=dt_s)
        out.append(
            Trace(
                name,
                cycle,
                strategy,
                soc0,
                *(cols[c][:rows] for c in ("current_A", "voltage_V", "temperature_C", "soc")),
            )
        )
    return out


def rig_names(n: int, prefix: str) -> list[str]:
    """``prefix-0000`` ... (at least 4 digits, more when n needs them)."""
    width = max(4, len(str(n - 1)))
    return [f"{prefix}-{i:0{width}d}" for i in range(n)]


@dataclass(eq=False)
class Fleet:
    """Who plays what: rig i plays trace ``trace_of[i]`` from row ``phase[i]``."""

    names: list[str]
    traces: list[Trace]
    trace_of: np.ndarray  # (N,) int
    phase: np.ndarray  # (N,) int
    initial_soc: np.ndarray  # (N,) true SOC at the rig's start
    samples: int  # per rig
    rate_hz: float
    run_token: str  # makes the run ids of one invocation unique
    _columns: tuple[np.ndarray, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        self._columns = tuple(
            np.stack([getattr(t, c) for t in self.traces])
            for c in ("current_A", "voltage_V", "temperature_C")
        )

    @property
    def n(self) -> int:
        return len(self.names)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def tick(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current [A], voltage [V] and temperature [°C] of every rig's sample k, shape (N,)."""
        rows = self.phase + k
        return tuple(c[self.trace_of, rows] for c in self._columns)

    def run_id(self, i: int) -> str:
        return f"{self.names[i]}-{self.run_token}"

    def start(self, i: int) -> RunControl:
        return self.control(i, "start")

    def batch_starts(self, slots: Iterable[int] | None = None) -> tuple:
        """The run starts of rigs `slots` (default: every rig) as ``starts`` entries (slot i =
        rig i)."""
        from codec.batch import BatchStart

        return tuple(
            BatchStart(
                slot=i,
                rig=self.names[i],
                run_id=self.run_id(i),
                dataset=self.traces[int(self.trace_of[i])].name,
                samples=self.samples,
                sample_period_s=self.period_s,
                initial_soc=float(self.initial_soc[i]),
            )
            for i in (range(self.n) if slots is None else sorted(slots))
        )

    def batch_payload(self, k: int, restart: Iterable[int] = ()) -> bytes:
        """The ``measurement_batch`` of tick k (docs/fleet.md): every rig's sample k, slot i =
        rig i, message seq k + 1 (0 is the introduction's); every rig's end in the last
        tick's; the run starts of the rigs in `restart` again (rigs the estimator did not
        know: it restarted, or they idled out)."""
        from codec.batch import MeasurementBatch, encode_batch

        n = self.n
        cur, vol, tem = self.tick(k)
        return encode_batch(
            MeasurementBatch(
                seq=k + 1,
                slot=np.arange(n, dtype="<u4"),
                sample=np.full(n, k, "<u8"),
                time_s=np.full(n, (k + 1) * self.period_s),
                current_A=cur,
                voltage_V=vol,
                temperature_C=tem,
                starts=self.batch_starts(restart) if restart else (),
                ends=tuple(range(n)) if k == self.samples - 1 else (),
            )
        )

    def control(self, i: int, event: str) -> RunControl:
        return RunControl(
            seq=0 if event == "start" else 1,
            event=event,
            run_id=self.run_id(i),
            dataset=self.traces[int(self.trace_of[i])].name,
            samples=self.samples,
            sample_period_s=self.period_s,
            initial_soc=float(self.initial_soc[i]),
            level="pack",
        )


def plan_fleet(
    n: int,
    *,
    prefix: str = "fleet",
    seed: int = 0,
    rate_hz: float = 10.0,
    duration_s: float = 10.0,
    traces: int = DEFAULT_TRACES,
) -> Fleet:
    """The fleet of `n` rigs: the trace pool and each rig's trace, phase and initial SOC."""
    samples = max(1, int(round(duration_s * rate_hz)))
    span = max(1, int(round(PHASE_SPAN_S * rate_hz)))
    pool = make_traces(seed, traces, samples + span, rate_hz)
    rng = np.random.default_rng([int(seed), 0x5EED])
    trace_of = rng.integers(len(pool), size=n)
    phase = rng.integers(span, size=n)
    soc = np.stack([t.soc for t in pool])
    soc0 = np.array([t.soc0 for t in pool])
    initial = np.where(phase > 0, soc[trace_of, np.maximum(phase - 1, 0)], soc0[trace_of])
    return Fleet(
        rig_names(n, prefix),
        pool,
        trace_of,
        phase,
        initial,
        samples,
        float(rate_hz),
        uuid.uuid4().hex[:8],
    )


# --- wire ------------------------------------------------------------------------------------


def measurement_packer() -> Callable[[int, float, float, float, float], bytes]:
    """``pack(seq, time_s, current_A, voltage_V, temperature_C)``: the canonical measurement
    bytes of `codec.encode` with one struct call (values unchecked: the traces are in range)."""
    template = encode(Measurement(0, 0.0, 0.0, 0.0, 0.0))
    fmt, gaps, pos = ">", [], 0
    for _name, offset, kind in wire_layout(Measurement):
        fmt += f"{offset - pos}s" + ("Q" if kind == "uint64" else "d")
        gaps.append(template[pos:offset])
        pos = offset + 8
    if pos != len(template):
        raise RuntimeError("the measurement layout does not end with a number")
    st = struct.Struct(fmt)
    g0, g1, g2, g3, g4 = gaps

    def pack(seq: int, time_s: float, current_A: float, voltage_V: float, temp_C: float):
        return st.pack(g0, seq, g1, time_s, g2, current_A, g3, voltage_V, g4, temp_C)

    return pack


# --- the client ------------------------------------------------------------------------------


@dataclass(frozen=True)
class FleetConfig:
    rigs: int
    rate_hz: float = 10.0
    duration_s: float = 10.0
    rig_prefix: str = "fleet"
    seed: int = 0
    deadline_s: float = 2.0
    batched: bool = False
    gateway: str | None = None  # batched: default "<prefix>-gw"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    traces: int = DEFAULT_TRACES
    wait_s: float = 30.0

    @property
    def gateway_name(self) -> str:
        return self.gateway or f"{self.rig_prefix}-gw"


class _Record:
    """Send and arrival times [perf_counter s] of every (rig, sample); NaN = not (yet)."""

    def __init__(self, n: int, samples: int) -> None:
        self.sent = np.full((n, samples), np.nan)
        self.recv = np.full((n, samples), np.nan)
        self.n, self.samples = n, samples
        self.received = 0
        self.duplicates = 0
        self.unexpected = 0  # estimates of an unknown rig or sample, or not estimates
        self.dropped = 0  # batched: rows the estimator reports as not answered
        self.skipped = 0  # samples not sent: the client was more than the deadline behind
        self.introduced = threading.Event()  # batched: the starts message was answered
        self.introduce_s: float | None = None  # batched: its round trip [s]
        self.unanswered_slots: set[int] = set()  # batched: rows the estimator dropped
        self.restarts = 0  # batched: run starts sent again for them
        self.models: dict[str, int] = {}
        self.lock = threading.Lock()

    def one(self, i: int, seq: int, now: float, model: str) -> None:
        if not 0 <= seq < self.samples:
            self.unexpected += 1
            return
        if self.recv[i, seq] == self.recv[i, seq]:  # not NaN: answered before
            self.duplicates += 1
            return
        self.recv[i, seq] = now
        self.received += 1
        self.models[model] = self.models.get(model, 0) + 1

    def rows(self, slot: np.ndarray, sample: np.ndarray, now: float, model: str) -> None:
        ok = (slot < self.n) & (sample < self.samples)
        self.unexpected += int(ok.size - ok.sum())
        sl, sa = slot[ok].astype(np.intp), sample[ok].astype(np.intp)
        with self.lock:
            fresh = np.isnan(self.recv[sl, sa])
            self.duplicates += int(fresh.size - fresh.sum())
            self.recv[sl[fresh], sa[fresh]] = now
            self.received += int(fresh.sum())
            self.models[model] = self.models.get(model, 0) + int(fresh.sum())


def _open_session(cfg: FleetConfig):
    import zenoh

    from nodes.transport.zenoh import zenoh_config

    try:
        conf = zenoh_config(
            mode="peer", connect=cfg.connect, listen=cfg.listen, multicast_scouting=False
        )
        conf.insert_json5("scouting/gossip/enabled", "false")
        return zenoh.open(conf)
    except Exception as exc:  # a bad endpoint, a port in use
        raise UserError(f"cannot open the zenoh session: {exc}") from None


def _wait_ready(
    session, alive_key: str, publisher, wait_s: float, what: str, stop: StopFlag
) -> None:
    """Wait for the estimator's liveliness token and a subscriber of `publisher`;
    KeyboardInterrupt when `stop` is set meanwhile (Ctrl-C/SIGTERM)."""
    alive = threading.Event()

    def on_token(sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            alive.set()

    sub = session.liveliness().declare_subscriber(alive_key, on_token, history=True)
    deadline = time.monotonic() + wait_s
    try:
        while not alive.wait(0.05):
            if stop.is_set():
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                raise UserError(
                    f"no estimator alive on {alive_key} within {wait_s:g} s (start the "
                    f"estimator with a --rig matching {what}, check --connect)"
                )
    finally:
        sub.undeclare()
    deadline = time.monotonic() + wait_s
    while not publisher.matching_status.matching:
        if stop.is_set():
            raise KeyboardInterrupt
        if time.monotonic() > deadline:
            raise UserError(f"nobody subscribed to {what} within {wait_s:g} s")
        time.sleep(0.01)


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


class _Progress:
    def __init__(self, out, cfg: FleetConfig, rec: _Record) -> None:
        self.out, self.cfg, self.rec = out, cfg, rec
        self.next_s = time.monotonic() + PROGRESS_EVERY_S

    def __call__(self, t_s: float, sent: int, force: bool = False) -> None:
        if self.out is None:
            return
        now = time.monotonic()
        if not force and now < self.next_s:
            return
        self.next_s = now + PROGRESS_EVERY_S
        frac = 100.0 * self.rec.received / sent if sent else 0.0
        print(
            f"fleet: {t_s:.1f}/{self.cfg.duration_s:g} s, {self.cfg.rigs} rigs, sent {sent}, "
            f"answered {self.rec.received} ({frac:.2f} %)",
            file=self.out,
            flush=True,
        )


def run_fleet(
    cfg: FleetConfig,
    *,
    fleet: Fleet | None = None,
    progress=sys.stderr,
    stop: StopFlag | None = None,
    on_phase: Callable[[str], None] | None = None,
) -> dict:
    """Play the fleet against the estimator service reached by `cfg.connect`/`cfg.listen`;
    returns the summary (see `summarize`). `on_phase("start")` is called just before the first
    run start is sent and `on_phase("end")` after the last answer (or the deadline), before the
    run ends: the window a caller measures a server's CPU over."""
    import zenoh

    stop = stop or StopFlag()
    if progress is not None:
        print(f"fleet: simulating {cfg.traces} traces ...", file=progress, flush=True)
    fleet = fleet or plan_fleet(
        cfg.rigs,
        prefix=cfg.rig_prefix,
        seed=cfg.seed,
        rate_hz=cfg.rate_hz,
        duration_s=cfg.duration_s,
        traces=cfg.traces,
    )
    rec = _Record(fleet.n, fleet.samples)
    index = {name: i for i, name in enumerate(fleet.names)}
    session = _open_session(cfg)
    entities: list = []
    try:
        if cfg.batched:
            gw = cfg.gateway_name

            from codec.batch import decode_estimate_batch

            def on_batch(sample) -> None:
                now = time.perf_counter()
                try:
                    msg = decode_estimate_batch(sample.payload.to_bytes())
                except ValueError:  # DecodeError: not an estimate batch
                    rec.unexpected += 1
                    return
                if msg.seq == 0:  # the answer to the starts (no rows)
                    rec.introduced.set()
                    return
                rec.dropped += msg.dropped
                rec.unexpected += msg.n_invalid
                rec.rows(msg.slot[msg.valid], msg.sample[msg.valid], now, msg.model)
                if msg.dropped:  # e.g. an estimator restarted: announce those rigs again
                    missing = np.ones(fleet.n, dtype=bool)
                    slot = msg.slot[msg.slot < fleet.n]
                    missing[slot.astype(np.intp)] = False
                    with rec.lock:
                        rec.unanswered_slots.update(np.flatnonzero(missing).tolist())

            entities.append(
                session.declare_subscriber(
                    batch_key(gw, "estimate_batch"),
                    zenoh.handlers.Callback(on_batch, indirect=False),
                )
            )
            pub = session.declare_publisher(
                batch_key(gw, "measurement_batch"), congestion_control=zenoh.CongestionControl.BLOCK
            )
            entities.append(pub)
            _wait_ready(
                session,
                liveliness_key(gw, "estimator"),
                pub,
                cfg.wait_s,
                batch_key(gw, "measurement_batch"),
                stop,
            )
        else:
            head = len(ROOT) + 1
            tail = len("/estimator/estimate")

            def on_estimate(sample) -> None:
                now = time.perf_counter()
                i = index.get(str(sample.key_expr)[head:-tail])
                try:
                    m = msgpack.unpackb(sample.payload.to_bytes())
                    seq, model = m["seq"], m["model"]
                    ok = i is not None and m["type"] == "estimate" and type(seq) is int
                except Exception:  # not a msgpack map of an estimate
                    ok = False
                if ok:
                    rec.one(i, seq, now, model)
                else:
                    rec.unexpected += 1

            entities.append(
                session.declare_subscriber(
                    f"{ROOT}/{cfg.rig_prefix}-$*/estimator/estimate",
                    zenoh.handlers.Callback(on_estimate, indirect=False),
                )
            )
            t_decl = time.perf_counter()
            # DROP: a pack samples on whatever the link does; what it cannot take is lost (and
            # counted unanswered), and an overloaded service cannot slow the fleet down. Not
            # express: Zenoh batches what is queued (with express, DROP lost ~5 % of 1,000
            # messages/s here, and every message cost a wake-up of its own)
            pubs = [
                session.declare_publisher(
                    key(name, "measurement"),
                    congestion_control=zenoh.CongestionControl.DROP,
                    express=False,
                )
                for name in fleet.names
            ]
            entities.extend(pubs)
            log.info("declared %d publishers in %.2f s", len(pubs), time.perf_counter() - t_decl)
            _wait_ready(
                session,
                liveliness_key(fleet.names[0], "estimator"),
                pubs[0],
                cfg.wait_s,
                key(fleet.names[0], "measurement"),
                stop,
            )
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        if on_phase is not None:
            on_phase("start")
        show = _Progress(progress, cfg, rec)
        if cfg.batched:
            t0 = _send_batched(fleet, pub, rec, stop, show, cfg.deadline_s)
        else:
            t0 = _send_per_rig(fleet, session, pubs, rec, stop, show, cfg.deadline_s)
        sent = int(np.isfinite(rec.sent).sum())
        last_send = float(np.nanmax(rec.sent)) if sent else time.perf_counter()
        while rec.received < sent and time.perf_counter() < last_send + cfg.deadline_s:
            if stop.wait(0.005):
                break
        t_end = time.perf_counter()
        if on_phase is not None:
            on_phase("end")
        cpu1 = _cpu_s()
        show(fleet.samples / fleet.rate_hz, sent, force=True)
        if not cfg.batched:  # the run ends (batched: in the last message)
            for i in range(fleet.n):
                session.put(key(fleet.names[i], "run"), encode(fleet.control(i, "end")))
    finally:
        for e in reversed(entities):
            try:
                e.undeclare()
            except Exception:  # the session is going anyway
                log.debug("undeclare failed", exc_info=True)
        session.close()
    return summarize(
        cfg,
        fleet,
        rec,
        t0=t0,
        wall_s=t_end - wall0,
        client_cpu_s=cpu1 - cpu0,
        stopped=stop.is_set(),
    )


def _send_per_rig(
    fleet: Fleet, session, pubs, rec: _Record, stop: StopFlag, show, late_s: float
) -> float:
    """Run starts, then each rig's samples at its offset i/N of each period; returns t0 (the
    due time of tick 0 [perf_counter s]). A tick due more than `late_s` ago is skipped. Every
    second, a rig whose sample of a second ago went unanswered gets its run start again, as a
    plant re-announces its run: an estimator that restarted, or a shard that missed the start,
    serves it from then on."""
    starts = [encode(fleet.start(i)) for i in range(fleet.n)]
    for i in range(fleet.n):
        session.put(key(fleet.names[i], "run"), starts[i])
    every = max(1, round(1.0 / fleet.period_s))  # ticks in a second
    pack = measurement_packer()
    n, period = fleet.n, fleet.period_s
    slot_s = period / n
    t0 = time.perf_counter() + period  # one period after the starts
    sent_total = 0
    sent = rec.sent
    clock = time.perf_counter
    for k in range(fleet.samples):
        if stop.is_set():
            break
        tick = t0 + k * period
        if clock() - tick > late_s:  # the client cannot keep up: skip, do not pile up
            rec.skipped += n
            continue
        if k >= every and k % every == 0:
            j = k - every
            with rec.lock:
                again = np.flatnonzero(np.isfinite(sent[:, j]) & np.isnan(rec.recv[:, j]))
            for i in again.tolist():
                session.put(key(fleet.names[i], "run"), starts[i])
            rec.restarts += len(again)
        cur, vol, tem = (c.tolist() for c in fleet.tick(k))
        t_s = (k + 1) * period
        i = 0
        while i < n:
            now = clock()
            due = min(n, int((now - tick) / slot_s) + 1)
            if due <= i:
                time.sleep(max(0.0, tick + i * slot_s - now))
                continue
            for j in range(i, due):
                payload = pack(k, t_s, cur[j], vol[j], tem[j])
                sent[j, k] = clock()
                pubs[j].put(payload)
            sent_total += due - i
            i = due
        show(t_s, sent_total)
    return t0


def _send_batched(fleet: Fleet, pub, rec: _Record, stop: StopFlag, show, late_s: float) -> float:
    """The rigs introduced (message 0: every rig's start, no rows; its answer awaited, as a
    gateway brings its packs up before their data), then one measurement_batch per tick (ends
    in the last); returns t0. A tick due more than `late_s` ago is skipped (never the first or
    the last)."""
    from codec.batch import MeasurementBatch, encode_batch

    n, period = fleet.n, fleet.period_s
    empty_f, empty_u = np.zeros(0), np.zeros(0, "<u8")
    intro = MeasurementBatch(
        seq=0,
        slot=np.zeros(0, "<u4"),
        sample=empty_u,
        time_s=empty_f,
        current_A=empty_f,
        voltage_V=empty_f,
        temperature_C=empty_f,
        starts=fleet.batch_starts(),
    )
    t_intro = time.perf_counter()
    pub.put(encode_batch(intro))
    if not rec.introduced.wait(60.0):
        raise UserError(f"the estimator did not answer the start of {n} rigs within 60 s")
    rec.introduce_s = time.perf_counter() - t_intro
    t0 = time.perf_counter() + period
    for k in range(fleet.samples):
        if stop.is_set():
            break
        if 0 < k < fleet.samples - 1 and time.perf_counter() - (t0 + k * period) > late_s:
            rec.skipped += n
            continue
        with rec.lock:
            restart, rec.unanswered_slots = rec.unanswered_slots, set()
        rec.restarts += len(restart)
        payload = fleet.batch_payload(k, restart)
        delay = t0 + k * period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        rec.sent[:, k] = time.perf_counter()
        pub.put(payload)
        show((k + 1) * period, n * (k + 1))
    return t0


def _ms(p: dict) -> dict:
    return {k: None if v is None else round(v * 1e3, 4) for k, v in p.items()}


def summarize(
    cfg: FleetConfig,
    fleet: Fleet,
    rec: _Record,
    *,
    t0: float,
    wall_s: float,
    client_cpu_s: float,
    stopped: bool,
) -> dict:
    """The JSON summary of one fleet run (latencies in ms, CPU in s)."""
    sent_mask = np.isfinite(rec.sent)
    sent = int(sent_mask.sum())
    latency_s = rec.recv - rec.sent
    received = np.isfinite(latency_s)
    answered = received & (latency_s <= cfg.deadline_s)
    n_answered = int(answered.sum())
    spread = 0.0 if cfg.batched else fleet.period_s / fleet.n
    offsets = np.arange(fleet.n) * spread
    due = t0 + np.arange(fleet.samples)[None, :] * fleet.period_s + offsets[:, None]
    lag_s = np.where(sent_mask, rec.sent - due, np.nan)
    rigs_complete = int((answered | ~sent_mask).all(axis=1).sum()) if sent else 0
    settle = min(fleet.samples - 1, max(1, int(round(fleet.rate_hz))))  # ticks in 1 s
    return {
        "rigs": fleet.n,
        "rate_hz": fleet.rate_hz,
        "duration_s": cfg.duration_s,
        "samples_per_rig": fleet.samples,
        "mode": "batched" if cfg.batched else "per-rig",
        "gateway": cfg.gateway_name if cfg.batched else None,
        "rig_prefix": cfg.rig_prefix,
        "seed": cfg.seed,
        "deadline_s": cfg.deadline_s,
        "scheduled": sent + rec.skipped,
        "sent": sent,
        "skipped": rec.skipped,
        "introduce_s": None if rec.introduce_s is None else round(rec.introduce_s, 4),
        "answered": n_answered,
        "answered_fraction": n_answered / (sent + rec.skipped) if sent else None,
        "late": int(received.sum()) - n_answered,
        "unanswered": int((sent_mask & ~received).sum()),
        "duplicates": rec.duplicates,
        "unexpected": rec.unexpected,
        "dropped_by_estimator": rec.dropped if cfg.batched else None,
        "starts_resent": rec.restarts,
        "rigs_all_answered": rigs_complete,
        "latency_ms": _ms(percentiles(latency_s[received])),
        # the run starts (the rigs' state created) and any backlog they leave are over
        "latency_ms_after_1s": _ms(percentiles(latency_s[:, settle:][received[:, settle:]])),
        "latency_ms_first_tick_max": _ms(percentiles(latency_s[:, 0][received[:, 0]]))["max"],
        "send_lag_ms": _ms(percentiles(lag_s[sent_mask])),
        "wall_s": round(wall_s, 3),
        "client_cpu_s": round(client_cpu_s, 3),
        "client_cpu_per_s": round(client_cpu_s / wall_s, 4) if wall_s > 0 else None,
        "models": rec.models,
        "stopped": stopped,
        "traces": [t.describe() for t in fleet.traces],
        "initial_soc": {
            "min": round(float(fleet.initial_soc.min()), 4),
            "max": round(float(fleet.initial_soc.max()), 4),
        },
    }


def readable(s: dict) -> str:
    """The summary as a few lines of text."""
    lat, lag = s["latency_ms"], s["send_lag_ms"]
    via = f"gateway {s['gateway']}" if s["mode"] == "batched" else "per-rig keys"
    frac = s["answered_fraction"]

    def f(x) -> str:
        return "-" if x is None else f"{x:.3f}"

    return "\n".join(
        [
            f"fleet: {s['rigs']} rigs x {s['rate_hz']:g} Hz for {s['duration_s']:g} s over {via} "
            f"(prefix {s['rig_prefix']}, seed {s['seed']}): {s['sent']} samples sent, "
            f"{s['skipped']} skipped",
            f"  answered within {s['deadline_s']:g} s: {s['answered']} "
            f"({'-' if frac is None else f'{100 * frac:.3f}'} %), late {s['late']}, "
            f"unanswered {s['unanswered']}, duplicates {s['duplicates']}, "
            f"unexpected {s['unexpected']}; rigs with every sample answered "
            f"{s['rigs_all_answered']} of {s['rigs']}",
            f"  latency ms: p50 {f(lat['p50'])}  p99 {f(lat['p99'])}  max {f(lat['max'])} "
            f"(after the first second: p99 {f(s['latency_ms_after_1s']['p99'])}); "
            f"send lag ms: p99 {f(lag['p99'])} max {f(lag['max'])}",
            f"  client CPU {s['client_cpu_s']:.2f} s over {s['wall_s']:.1f} s "
            f"({s['client_cpu_per_s']:.3f} s/s); models {s['models']}",
        ]
    )


# --- command line ----------------------------------------------------------------------------


def _chunk(what: str):
    def parse(text: str) -> str:
        try:
            return validate_rig(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).replace("rig name", what)) from None

    parse.__name__ = what
    return parse


def _prefix(text: str) -> str:
    _chunk("rig prefix")(text)
    try:
        validate_rig(f"{text}-{MAX_RIGS}")
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad rig prefix {text!r}: too long") from None
    return text


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--rigs", type=int_at_least(1), required=True, metavar="N", help="packs in the fleet"
    )
    parser.add_argument(
        "--rate-hz",
        type=positive_float,
        default=10.0,
        metavar="HZ",
        help="samples per second of each rig (default 10)",
    )
    parser.add_argument(
        "--duration-s",
        type=positive_float,
        default=10.0,
        metavar="S",
        help="run length of every rig [s] (default 10)",
    )
    parser.add_argument(
        "--rig-prefix",
        type=_prefix,
        default="fleet",
        metavar="P",
        help="rigs are P-0000, P-0001, ... (default fleet; serve them with --rig 'P-*')",
    )
    parser.add_argument(
        "--seed", type=int_at_least(0), default=0, help="traces, phases, initial SOCs (default 0)"
    )
    parser.add_argument(
        "--deadline-s",
        type=positive_float,
        default=2.0,
        metavar="S",
        help="an estimate counts as answered within S of its measurement's send (default 2)",
    )
    parser.add_argument(
        "--traces",
        type=int_at_least(1),
        default=DEFAULT_TRACES,
        metavar="K",
        help=f"traces in the simulated pool (default {DEFAULT_TRACES})",
    )
    parser.add_argument(
        "--batched",
        action="store_true",
        help="send through one gateway: one measurement_batch per tick (docs/fleet.md)",
    )
    parser.add_argument(
        "--gateway",
        type=_chunk("gateway name"),
        default=None,
        metavar="NAME",
        help="--batched: the gateway's name (default P-gw: it must match the estimator's --rig)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint of the estimator (or router), e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable); multicast scouting is always off",
    )
    parser.add_argument(
        "--wait-s",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="how long to wait for the estimator (default 30)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def config_from_args(args: argparse.Namespace) -> FleetConfig:
    if args.gateway is not None and not args.batched:
        raise UserError("--gateway is an option of --batched")
    if not args.connect and not args.listen:
        raise UserError("give --connect ENDPOINT (the estimator's) or --listen ENDPOINT")
    if args.rigs > MAX_RIGS:
        raise UserError(f"bad --rigs {args.rigs}: at most {MAX_RIGS}")
    samples = int(round(args.duration_s * args.rate_hz))
    if samples < 1:
        raise UserError(
            f"bad --duration-s {args.duration_s:g}: less than one sample at {args.rate_hz:g} Hz"
        )
    return FleetConfig(
        rigs=args.rigs,
        rate_hz=args.rate_hz,
        duration_s=args.duration_s,
        rig_prefix=args.rig_prefix,
        seed=args.seed,
        deadline_s=args.deadline_s,
        batched=args.batched,
        gateway=args.gateway,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        traces=args.traces,
        wait_s=args.wait_s,
    )


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    try:
        summary = run_fleet(cfg, stop=StopFlag().install())
    except KeyboardInterrupt:
        print("soc-hil fleet: stopped before the fleet started", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(summary))
        print(readable(summary), file=sys.stderr)
    else:
        print(readable(summary))
    if summary.get("stopped"):
        print(
            "soc-hil fleet: stopped by Ctrl-C/SIGTERM: its figures are of what ran", file=sys.stderr
        )
        return 130
    return 0


# --- `soc-hil bench fleet` -------------------------------------------------------------------

#: the minimal peer of the same protocol (a source checkout's bench/)
MINIMAL_PEER = Path(__file__).resolve().parents[1] / "bench" / "minimal_peer.py"
BENCH_RIGS = (100, 300, 1000, 3000)
BENCH_DURATION_S = 20.0
BENCH_BATCHED_RIGS = 10_000
BENCH_BATCHED_DURATION_S = 20.0
#: target of the batched run: p99 latency [ms], every sample answered
BATCHED_P99_TARGET_MS = 50.0


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of `pid` (threads included) from /proc/PID/stat."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_idle(pid: int, timeout_s: float, busy_per_s: float = 0.05) -> bool:
    """Wait until `pid` uses less than `busy_per_s` CPU s/s over 0.5 s (a backlog done)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        a = proc_cpu_s(pid)
        time.sleep(0.5)
        b = proc_cpu_s(pid)
        if a is None or b is None or (b - a) / 0.5 < busy_per_s:
            return True
    return False


class _Server:
    """One peer process under test (the estimator or the minimal peer), listening on a port."""

    def __init__(self, name: str, start: Callable[[str], object], logs: Path) -> None:
        from nodes.transport import free_tcp_ports

        self.name, self._start, self.logs = name, start, logs
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_ports([name])[name]}"
        self.peer = None
        self.error: str | None = None

    def up(self) -> bool:
        if self.peer is not None and self.peer.proc.poll() is None:
            return True
        if self.error is not None:
            return False
        self.peer = self._start(self.endpoint)
        try:
            self.peer.wait_ready()
        except UserError as exc:
            self.error = str(exc)
            log.error("bench fleet: %s did not start: %s", self.name, exc)
            self.peer.stop()
            return False
        return True

    def restart(self) -> None:
        self.down()
        self.up()

    def down(self) -> None:
        if self.peer is not None:
            self.peer.stop()
            self.peer = None


def bench_one(server: _Server, cfg: FleetConfig, fleet: Fleet | None = None) -> dict:
    """One fleet run against `server`: the fleet's summary plus the server's CPU per rig."""
    if not server.up():
        return {"error": server.error}
    pid = server.peer.proc.pid
    cpu: dict[str, float | None] = {}

    def on_phase(phase: str) -> None:
        cpu[phase] = proc_cpu_s(pid)
        cpu[phase + "_wall"] = time.perf_counter()

    cfg = FleetConfig(**{**asdict(cfg), "connect": (server.endpoint,)})
    try:
        s = run_fleet(cfg, fleet=fleet, progress=sys.stderr, on_phase=on_phase)
    except UserError as exc:
        return {"error": str(exc)}
    wall = cpu["end_wall"] - cpu["start_wall"]
    if cpu.get("start") is not None and cpu.get("end") is not None and wall > 0:
        per_s = (cpu["end"] - cpu["start"]) / wall
        s["server_cpu_per_s"] = round(per_s, 4)
        s["server_cpu_per_s_per_rig"] = per_s / cfg.rigs
    if not wait_idle(pid, 60.0):  # a backlog would slow the next run down: start afresh
        log.warning("bench fleet: %s still busy after the run: restarting it", server.name)
        server.restart()
    return s


def _row(s: dict) -> dict:
    keys = (
        "rigs",
        "scheduled",
        "sent",
        "skipped",
        "answered_fraction",
        "late",
        "unanswered",
        "duplicates",
        "latency_ms",
        "latency_ms_after_1s",
        "latency_ms_first_tick_max",
        "send_lag_ms",
        "server_cpu_per_s",
        "server_cpu_per_s_per_rig",
        "client_cpu_per_s",
        "error",
    )
    return {k: s[k] for k in keys if k in s}


def bench_line(r: dict) -> str:
    """One line of a `bench_fleet` row."""
    if r.get("error"):
        return f"{r.get('rigs')} rigs: {r['error'].splitlines()[0]}"
    lat = r.get("latency_ms") or {}
    per_rig = r.get("server_cpu_per_s_per_rig")
    frac = r.get("answered_fraction")
    return (
        f"{r['rigs']} rigs: answered {'-' if frac is None else f'{100 * frac:.3f}'} %, "
        f"latency ms p50 {lat.get('p50')} p99 {lat.get('p99')} max {lat.get('max')} "
        f"(p99 after 1 s {(r.get('latency_ms_after_1s') or {}).get('p99')}), "
        f"server CPU {r.get('server_cpu_per_s')} s/s "
        f"({'-' if per_rig is None else f'{per_rig * 1e3:.3f}'} ms/s per rig), "
        f"client CPU {r.get('client_cpu_per_s')} s/s"
    )


def _all_answered(s: dict) -> bool:
    return s.get("answered_fraction") == 1.0 and s.get("duplicates") == 0


def bench_fleet(
    *,
    model: str = "layout2",
    rigs_list: tuple[int, ...] = BENCH_RIGS,
    duration_s: float = BENCH_DURATION_S,
    batched_rigs: int = BENCH_BATCHED_RIGS,
    batched_duration_s: float = BENCH_BATCHED_DURATION_S,
    seed: int = 0,
    deadline_s: float = 2.0,
    low_latency: list[str] = (),
) -> dict:
    """The fleet benchmark (see `soc-hil bench --help`): returns the JSON result."""
    import tempfile

    from nodes.launcher import Peer

    if not MINIMAL_PEER.is_file():
        raise UserError(f"{MINIMAL_PEER} not found: bench fleet runs from a source checkout")
    with tempfile.TemporaryDirectory(prefix="soc-hil-bench-fleet-") as tmp:
        logs = Path(tmp)
        zenoh_args = ["--transport", "zenoh", "--mode", "peer", "--no-multicast-scouting"]
        servers = {
            "estimator": _Server(
                "estimator",
                lambda ep: Peer(
                    "estimator",
                    [
                        "--rig",
                        "fleet-*",
                        "--no-state",
                        "--model",
                        model,
                        *low_latency,
                        *zenoh_args,
                        "--listen",
                        ep,
                    ],
                    log_dir=logs,
                ),
                logs,
            ),
            "minimal": _Server(
                "minimal",
                lambda ep: Peer(
                    "minimal",
                    ["--rig", "fleet-*", "--listen", ep],
                    log_dir=logs,
                    program=[sys.executable, str(MINIMAL_PEER)],
                ),
                logs,
            ),
        }
        runs: dict[str, list[dict]] = {name: [] for name in servers}
        batched: dict = {}
        try:
            for n in rigs_list:
                cfg = FleetConfig(rigs=n, duration_s=duration_s, seed=seed, deadline_s=deadline_s)
                print(f"bench fleet: {n} rigs: simulating traces ...", file=sys.stderr)
                fleet = plan_fleet(n, seed=seed, rate_hz=cfg.rate_hz, duration_s=duration_s)
                for name, server in servers.items():  # both peers, back to back, same fleet
                    print(f"bench fleet: {n} rigs against the {name} ...", file=sys.stderr)
                    s = bench_one(server, cfg, fleet)
                    s["rigs"] = n
                    runs[name].append(s)
            if batched_rigs:
                print(f"bench fleet: {batched_rigs} rigs batched ...", file=sys.stderr)
                cfg = FleetConfig(
                    rigs=batched_rigs,
                    duration_s=batched_duration_s,
                    seed=seed,
                    deadline_s=deadline_s,
                    batched=True,
                )
                batched = bench_one(servers["estimator"], cfg)
                batched["rigs"] = batched_rigs
        finally:
            for server in servers.values():
                server.down()
    out: dict = {"model": model, "duration_s": duration_s, "rate_hz": 10.0, "seed": seed}
    for name, rows in runs.items():
        ok = [r["rigs"] for r in rows if _all_answered(r)]
        out[name] = {
            "runs": [_row(r) for r in rows],
            "largest_all_answered": max(ok) if ok else None,
        }
    if batched_rigs:
        p99 = (batched.get("latency_ms") or {}).get("p99")
        p99_later = (batched.get("latency_ms_after_1s") or {}).get("p99")
        out["batched"] = {
            **_row(batched),
            "duration_s": batched_duration_s,
            "dropped_by_estimator": batched.get("dropped_by_estimator"),
            "target": {"all_answered": True, "latency_p99_ms": BATCHED_P99_TARGET_MS},
            "met": _all_answered(batched) and p99 is not None and p99 <= BATCHED_P99_TARGET_MS,
            "met_after_1s": _all_answered(batched)
            and p99_later is not None
            and p99_later <= BATCHED_P99_TARGET_MS,
        }
    return out
