"""Serving many rigs from one estimator: per-rig runs, batched stepping, rigs moving between
shards. Pure logic (no sockets): the fleet peer (`nodes.estimator.peer`) feeds it messages.

A rig is known by a *key*: its name for the per-rig streams, ``<gateway>#<slot>`` for a row of a
gateway's batch stream (``#`` is not a rig-name character, so the two never collide). Its *route*
is what shards split on: the rig name, or the gateway's (a gateway's rigs stay together).

- A run start creates the rig's record; the rig gets a slot in the batch stepper of its run's
  level when this process serves it (``owns(route)``), else the record only follows the
  estimates another shard publishes (``follow``), so that it can take the rig over from the last
  one. A run end, or ``idle_timeout_s`` without a message, frees the record and its slot.
- `step` answers a tick's measurements: resends (the same ``seq`` as the rig's last) from the
  cache, older ones dropped, the rest stepped together, per level per round, in one
  `BatchStepper.step` call (rounds of at most `ROW_STEP_MAX` rows: `step_row` for each), a rig
  with two samples in one tick in two rounds, in order.
  The results are bit-identical to stepping each rig alone (`nodes.estimator.batch`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from codec.messages import SOC_ESTIMATE_RANGE, RunControl
from nodes.estimator.base import check_initial_soc, hold_jumps, measured_step_s

log = logging.getLogger(__name__)

#: a rig without any message for this long [s] is forgotten (its plant is gone)
DEFAULT_IDLE_TIMEOUT_S = 10.0
#: a round of at most this many rows of one level is stepped row by row (`step_row`, bit for
#: bit the batch): one numpy batch step costs ~0.3 ms however few its rows, a row ~20 us
ROW_STEP_MAX = 8


@dataclass(slots=True)
class FleetRig:
    """What the fleet keeps per rig (one pack): a few numbers, plus a stepper slot if served."""

    name: str  #: the rig's name (logs)
    route: str  #: what shards split on: the rig name, or its gateway's
    run_id: str
    level: str
    sample_period_s: float
    initial_soc: float
    slot: int | None = None  #: in the stepper of its level; None = served elsewhere (or refused)
    samples: int | None = None  #: the run's announced samples (None: taken over, not heard yet)
    last_seq: int | None = None
    last_time_s: float | None = None
    last_soc: float | None = None
    last_seen_s: float = 0.0


@dataclass
class FleetCounters:
    answered: int = 0
    resent: int = 0  #: answered again from the cache (the same seq as the last)
    stale: int = 0  #: older than the rig's last sample: dropped
    out_of_run: int = 0  #: seq not below the run's announced samples: dropped
    #: time_s not after the rig's last, or over MAX_STEP_FACTOR periods later: estimate held
    time_jumps: int = 0
    before_start: int = 0  #: no run known for the rig: dropped
    invalid_rows: int = 0  #: batch rows with a value out of the per-rig rules or a repeated slot
    not_served: int = 0  #: the rig is served by another shard: left to it
    refused: int = 0  #: runs of a level the model does not run at
    clipped: int = 0
    runs_started: int = 0
    runs_ended: int = 0
    expired: int = 0  #: rigs forgotten after the idle timeout
    taken: int = 0  #: rigs taken over from another shard
    released: int = 0  #: rigs handed to another shard
    batches: int = 0  #: rounds stepped (one stepper call, or its rows one by one)
    batch_rows: int = 0  #: rows stepped in them

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass(frozen=True, slots=True)
class Answer:
    """One estimate to publish: the rig's key, the measurement's seq and time, the SOC."""

    key: str
    seq: int
    time_s: float
    soc: float


@dataclass
class Row:
    """One measurement of a tick (the fleet peer builds these from either stream form)."""

    key: str
    seq: int
    time_s: float
    current_A: float
    voltage_V: float
    temperature_C: float


class FleetEstimator:
    """Runs and estimator state of every rig one process serves (module docstring)."""

    def __init__(
        self,
        model_spec: str,
        initial_soc_override: float | None = None,
        *,
        idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S,
        make_batch: Callable | None = None,
        owns: Callable[[str], bool] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if make_batch is None:
            from nodes.estimator.batch import make_batch
        self._make_batch = make_batch
        self._spec = model_spec
        self._override = (
            None if initial_soc_override is None else check_initial_soc(initial_soc_override)
        )
        self.idle_timeout_s = float(idle_timeout_s)
        self._owns = owns or (lambda route: True)
        self._clock = clock
        first = make_batch(model_spec)
        self.model_id: str = first.model_id
        self._steppers = {first.level: first}
        self._refused_levels: set[str] = set()
        self.rigs: dict[str, FleetRig] = {}
        self.gateways: dict[str, GatewayRuns] = {}
        self.counters = FleetCounters()

    def gateway(self, name: str) -> GatewayRuns:
        """The runs of gateway `name` (created at its first message)."""
        gw = self.gateways.get(name)
        if gw is None:
            gw = self.gateways[name] = GatewayRuns(name, self.stepper)
        gw.last_seen_s = self._clock()
        return gw

    # --- steppers per level ------------------------------------------------------------------
    def stepper(self, level: str):
        """The stepper of `level`, or None if the model does not run at it."""
        st = self._steppers.get(level)
        if st is None and level not in self._refused_levels:
            st = self._make_batch(self._spec, level=level)
            if st.level == level:
                self._steppers[level] = st
            else:
                self._refused_levels.add(level)
                st = None
        return st

    def _free_slot(self, rig: FleetRig) -> None:
        if rig.slot is not None:
            self._steppers[rig.level].free(rig.slot)
            rig.slot = None

    def _serve(self, rig: FleetRig, soc: float) -> bool:
        """Give `rig` a slot started from `soc`; False if its level is refused."""
        st = self.stepper(rig.level)
        if st is None:
            return False
        rig.slot = st.add(check_initial_soc(min(max(soc, 0.0), 1.0)))
        return True

    # --- runs --------------------------------------------------------------------------------
    def start(self, key: str, name: str, route: str, msg: RunControl) -> None:
        """A run start (or a repeated announcement of the run in progress) for rig `key`."""
        now = self._clock()
        rig = self.rigs.get(key)
        if rig is not None and rig.run_id == msg.run_id:
            rig.last_seen_s = now
            rig.samples = msg.samples  # known now if the rig was taken over
            return
        if rig is not None:
            self._free_slot(rig)
        soc0 = self._override if self._override is not None else msg.initial_soc
        rig = self.rigs[key] = FleetRig(
            name=name,
            route=route,
            run_id=msg.run_id,
            level=msg.level,
            sample_period_s=msg.sample_period_s,
            initial_soc=soc0,
            last_seen_s=now,
            samples=msg.samples,
        )
        self.counters.runs_started += 1
        if self._owns(route) and not self._serve(rig, soc0):
            self.counters.refused += 1
            log.error(
                "rig %s: run %s refused: its data is %s-level and model %s is not",
                name,
                msg.run_id,
                msg.level,
                self.model_id,
            )

    def end(self, key: str, run_id: str | None = None) -> bool:
        """The rig's run ended (`run_id` None: whatever run it has). True if one was known."""
        rig = self.rigs.get(key)
        if rig is None or (run_id is not None and rig.run_id != run_id):
            return False
        self._free_slot(rig)
        del self.rigs[key]
        self.counters.runs_ended += 1
        return True

    def expire(self) -> list[str]:
        """Forget the rigs idle for longer than the idle timeout (a gateway's rig: no row of
        it, or a gateway silent that long); returns the per-rig keys."""
        limit = self._clock() - self.idle_timeout_s
        gone = [k for k, r in self.rigs.items() if r.last_seen_s < limit]
        for k in gone:
            self._free_slot(self.rigs.pop(k))
        for name, gw in list(self.gateways.items()):
            if gw.last_seen_s < limit:
                self.counters.expired += self.gateways.pop(name).free_all()
            else:
                self.counters.expired += gw.expire(limit)
        self.counters.expired += len(gone)
        return gone

    def adopt_gateway(self, name: str, record: dict) -> int:
        """A gateway's handoff record (`GatewayRuns.export` of another shard), merged into what
        this process knows of it; returns the
        slots taken from it. ValueError if malformed."""
        return self.gateway(name).adopt(record)

    # --- serving -----------------------------------------------------------------------------
    def step(self, rows: Iterable[Row]) -> list[Answer]:
        """Answers to a tick's measurements, in the order of `rows` within each round."""
        now = self._clock()
        c = self.counters
        answers: list[Answer] = []
        rounds: list[list[tuple[Row, FleetRig]]] = []
        seen: dict[str, int] = {}
        for row in rows:
            rig = self.rigs.get(row.key)
            if rig is None:
                c.before_start += 1
                continue
            rig.last_seen_s = now
            if rig.slot is None:
                if self._owns(rig.route):
                    c.before_start += 1  # a refused run
                else:
                    c.not_served += 1
                continue
            k = seen.get(row.key, 0)
            seen[row.key] = k + 1
            if k == len(rounds):
                rounds.append([])
            rounds[k].append((row, rig))
        for batch in rounds:
            by_level: dict[str, list[tuple[Row, FleetRig]]] = {}
            for row, rig in batch:
                if rig.last_seq is not None:
                    if row.seq == rig.last_seq:
                        c.resent += 1
                        answers.append(Answer(row.key, row.seq, row.time_s, rig.last_soc))
                        continue
                    if row.seq < rig.last_seq:
                        c.stale += 1
                        continue
                if rig.samples is not None and row.seq >= rig.samples:
                    c.out_of_run += 1
                    continue
                by_level.setdefault(rig.level, []).append((row, rig))
            for level, items in by_level.items():
                n = len(items)
                stepper = self._steppers[level]
                c.batches += 1
                c.batch_rows += n
                # current, voltage, temperature, and the step since the rig's last sample
                inputs = [
                    (
                        row.current_A,
                        row.voltage_V,
                        row.temperature_C,
                        measured_step_s(row.time_s, rig.last_time_s, rig.sample_period_s),
                    )
                    for row, rig in items
                ]
                c.time_jumps += sum(x[3] != x[3] for x in inputs)
                if n <= ROW_STEP_MAX:  # numpy's cost per call outweighs a few rows' work
                    socs = [
                        stepper.step_row(rig.slot, *x)
                        for (_, rig), x in zip(items, inputs, strict=True)
                    ]
                else:
                    slots = np.fromiter((rig.slot for _, rig in items), dtype=np.intp, count=n)
                    cols = np.array(inputs, dtype=np.float64).reshape(n, 4)
                    socs = stepper.step(
                        slots, cols[:, 0], cols[:, 1], cols[:, 2], cols[:, 3]
                    ).tolist()
                self._answer(items, socs, answers)
        c.answered += len(answers)
        return answers

    def _answer(self, items: list[tuple[Row, FleetRig]], socs: list[float], answers) -> None:
        """Append the answers of stepped `items` (their estimates `socs`) to `answers`."""
        lo, hi = SOC_ESTIMATE_RANGE
        c = self.counters
        for (row, rig), soc in zip(items, socs, strict=True):
            if not math.isfinite(soc):
                log.error("rig %s: non-finite SOC at seq %d: not answered", rig.name, row.seq)
                continue
            if not lo <= soc <= hi:  # a diverged estimate must still be scored
                c.clipped += 1
                soc = min(max(soc, lo), hi)
            rig.last_seq, rig.last_time_s, rig.last_soc = row.seq, row.time_s, soc
            answers.append(Answer(row.key, row.seq, row.time_s, soc))

    # --- shards ------------------------------------------------------------------------------
    def follow(self, key: str, seq: int, time_s: float, soc: float) -> None:
        """An estimate another shard published for rig `key` (kept to take the rig over)."""
        rig = self.rigs.get(key)
        if rig is None or rig.slot is not None:
            return
        rig.last_seen_s = self._clock()
        if rig.last_seq is None or seq > rig.last_seq:
            rig.last_seq, rig.last_time_s, rig.last_soc = seq, time_s, soc

    def export(self, key: str) -> list | None:
        """A rig's run and last estimate, for a handoff to another shard (see `adopt`)."""
        r = self.rigs.get(key)
        if r is None or r.last_seq is None:
            return None
        return [
            r.last_seq,
            r.last_time_s,
            r.last_soc,
            r.run_id,
            r.level,
            r.sample_period_s,
            r.initial_soc,
            r.name,
            r.route,
        ]

    def adopt(self, key: str, record: list) -> tuple[int, float, float]:
        """The record of a handoff: creates the rig if this process never saw its run start;
        returns (seq, time_s, soc) of its last estimate. ValueError if malformed."""
        seq, time_s, soc, run_id, level, period_s, soc0, name, route = record
        seq, time_s, soc = int(seq), float(time_s), float(soc)
        if key not in self.rigs:
            rig = self.rigs[key] = FleetRig(
                name=str(name),
                route=str(route),
                run_id=str(run_id),
                level=str(level),
                sample_period_s=float(period_s),
                initial_soc=float(soc0),
                last_seen_s=self._clock(),
            )
            rig.last_seq, rig.last_time_s, rig.last_soc = seq, time_s, soc
        return seq, time_s, soc

    def reassign(self, handed: dict[str, tuple[int, float, float]] | None = None) -> dict:
        """Apply a change of ownership: rigs this process now owns get a slot, started from the
        last estimate known for them (a handoff's in `handed`, else the followed one, else the
        run's initial SOC); rigs it no longer owns give theirs up. Returns
        ``{"taken": [keys], "released": [keys]}``."""
        taken, released = [], []
        for key, rig in self.rigs.items():
            mine = self._owns(rig.route)
            if mine and rig.slot is None:
                if handed and key in handed:
                    rig.last_seq, rig.last_time_s, rig.last_soc = handed[key]
                soc = rig.last_soc if rig.last_soc is not None else rig.initial_soc
                if self._serve(rig, soc):
                    taken.append(key)
            elif not mine and rig.slot is not None:
                self._free_slot(rig)
                released.append(key)
        for name, gw in self.gateways.items():
            if self._owns(name):
                if gw.take_all():
                    taken.append(name)
            elif gw.release_all():
                released.append(name)
        self.counters.taken += len(taken)
        self.counters.released += len(released)
        return {"taken": taken, "released": released}


@dataclass
class ShardRing:
    """Rendezvous (highest random weight) hashing of routes over the live shards: each route
    goes to the live shard with the highest ``blake2b(shard, route)``; when a shard leaves, only
    its routes move, and they come back when it returns."""

    me: int
    live: set[int] = field(default_factory=set)
    _cache: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.live.add(self.me)

    def set_live(self, live: Iterable[int]) -> None:
        """The shards alive now (this one always is)."""
        self.live = {*live, self.me}
        self._cache.clear()

    @staticmethod
    def weight(shard: int, route: str) -> int:
        h = hashlib.blake2b(f"{shard}/{route}".encode(), digest_size=8).digest()
        return int.from_bytes(h, "big")

    def owner(self, route: str) -> int:
        k = self._cache.get(route)
        if k is None:
            if len(self._cache) > 100_000:  # routes come and go: bounded
                self._cache.clear()
            k = self._cache[route] = max(self.live, key=lambda s: (self.weight(s, route), s))
        return k

    def owns(self, route: str) -> bool:
        return self.owner(route) == self.me


#: a gateway's slot numbers index arrays: they must be below this
MAX_GATEWAY_SLOTS = 1 << 20


class GatewayRuns:
    """The rigs of one gateway's batch stream, kept as arrays indexed by the gateway's slot, so
    that a tick of thousands of rigs is classified and stepped without a Python loop per row.

    Same rules as `FleetEstimator.step`: resends answered from the cache, older samples dropped,
    the rest stepped together (one call per level present)."""

    _LEVELS = ("pack", "cell")

    def __init__(self, name: str, stepper_of: Callable[[str], object | None]) -> None:
        self.name = name
        self._stepper_of = stepper_of
        n = 0
        self.active = np.zeros(n, dtype=bool)
        self.served = np.zeros(n, dtype=bool)  # has a stepper slot (this shard serves it)
        self.step_slot = np.zeros(n, dtype=np.intp)
        self.level = np.zeros(n, dtype=np.int8)
        self.has_last = np.zeros(n, dtype=bool)
        self.last_seq = np.zeros(n, dtype=np.uint64)
        self.last_time_s = np.zeros(n)
        self.last_soc = np.zeros(n)
        self.period_s = np.zeros(n)
        self.initial_soc = np.zeros(n)
        self.seen_s = np.zeros(n)  # when the slot's last row (or start) came [s, the clock's]
        self.run_id: dict[int, str] = {}
        self.rig_name: dict[int, str] = {}
        self.last_seen_s = 0.0
        self._grow(1)  # never empty: a row's slot can be looked up before any start

    def _grow(self, size: int) -> None:
        old = len(self.active)
        if size <= old:
            return
        new = max(size, 2 * old, 64)
        for name in (
            "active",
            "served",
            "step_slot",
            "level",
            "has_last",
            "last_seq",
            "last_time_s",
            "last_soc",
            "period_s",
            "initial_soc",
            "seen_s",
        ):
            a = getattr(self, name)
            b = np.zeros(new, dtype=a.dtype)
            b[:old] = a
            setattr(self, name, b)

    def __len__(self) -> int:
        return int(self.active.sum())

    def start_many(self, starts, serve: bool) -> tuple[int, int]:
        """`start` for a message's ``starts`` entries (`codec.batch.BatchStart`), their stepper
        slots allocated at once; returns (started, refused)."""
        new: dict[int, tuple] = {}
        refused = 0
        for st in starts:
            slot = int(st.slot)
            if not 0 <= slot < MAX_GATEWAY_SLOTS or st.level not in self._LEVELS:
                refused += 1
            elif not (slot < len(self.active) and self.active[slot]
                      and self.run_id.get(slot) == st.run_id):  # fmt: skip
                new[slot] = (st.rig, st.run_id, st.level, st.sample_period_s, st.initial_soc)
        if not new:
            return 0, refused
        slots = np.fromiter(new, dtype=np.intp, count=len(new))
        self._grow(int(slots.max()) + 1)
        for slot in slots[self.active[slots]].tolist():
            self.free(slot)
        fields = list(new.values())
        levels = np.array([self._LEVELS.index(f[2]) for f in fields], dtype=np.int8)
        socs = np.array([f[4] for f in fields])
        self.active[slots] = True
        self.level[slots] = levels
        self.period_s[slots] = [f[3] for f in fields]
        self.initial_soc[slots] = socs
        self.has_last[slots] = False
        self.seen_s[slots] = self.last_seen_s
        for slot, f in zip(slots.tolist(), fields, strict=True):
            self.rig_name[slot], self.run_id[slot] = f[0], f[1]
        if serve:
            for code, level in enumerate(self._LEVELS):
                mine = levels == code
                if not mine.any():
                    continue
                st = self._stepper_of(level)
                if st is None:  # a level the model does not run at: refused
                    refused += int(mine.sum())
                    for slot in slots[mine].tolist():
                        self.free(slot)
                    continue
                self.step_slot[slots[mine]] = st.add_many(np.clip(socs[mine], 0.0, 1.0))
                self.served[slots[mine]] = True
        return len(new) - (refused if serve else 0), refused

    def serve(self, slot: int, soc: float) -> bool:
        st = self._stepper_of(self._LEVELS[self.level[slot]])
        if st is None:
            return False
        self.step_slot[slot] = st.add(check_initial_soc(min(max(soc, 0.0), 1.0)))
        self.served[slot] = True
        return True

    def unserve(self, slot: int) -> None:
        if self.served[slot]:
            self._stepper_of(self._LEVELS[self.level[slot]]).free(int(self.step_slot[slot]))
            self.served[slot] = False

    def free(self, slot: int) -> None:
        if 0 <= slot < len(self.active) and self.active[slot]:
            self.unserve(slot)
            self.active[slot] = False
            self.run_id.pop(slot, None)
            self.rig_name.pop(slot, None)

    def free_all(self) -> int:
        slots = np.flatnonzero(self.active)
        for s in slots.tolist():
            self.free(s)
        return len(slots)

    def touch(self, slot) -> None:
        """The rows of a message came (at `last_seen_s`): their rigs are not idle."""
        slot = np.asarray(slot, dtype=np.int64)
        slot = slot[slot < len(self.active)]
        self.seen_s[slot[self.active[slot]]] = self.last_seen_s

    def expire(self, limit_s: float) -> int:
        """Free the slots without a row (or start) since `limit_s`; returns how many."""
        idle = np.flatnonzero(self.active & (self.seen_s < limit_s))
        for s in idle.tolist():
            self.free(s)
        return len(idle)

    def export(self) -> dict:
        """The active slots' runs and last estimates as msgpack-ready columns (lists)."""
        slots = np.flatnonzero(self.active)
        return {
            "slot": slots.tolist(),
            "rig": [self.rig_name[s] for s in slots.tolist()],
            "run_id": [self.run_id[s] for s in slots.tolist()],
            "level": [self._LEVELS[c] for c in self.level[slots].tolist()],
            "sample_period_s": self.period_s[slots].tolist(),
            "initial_soc": self.initial_soc[slots].tolist(),
            "has_last": self.has_last[slots].tolist(),
            "sample": self.last_seq[slots].tolist(),
            "time_s": self.last_time_s[slots].tolist(),
            "soc": self.last_soc[slots].tolist(),
        }

    def adopt(self, record: dict) -> int:
        """Merge an `export` of another shard: slots unknown here (or of the same run) take its
        run and, if newer, its last estimate; a slot holding another run here keeps it (a later
        start). Returns the slots taken. ValueError if malformed (nothing changed then)."""
        keys = ("slot", "rig", "run_id", "level", "sample_period_s", "initial_soc", "has_last",
                "sample", "time_s", "soc")  # fmt: skip
        if not isinstance(record, dict) or not all(isinstance(record.get(k), list) for k in keys):
            raise ValueError("bad gateway handoff record")
        cols = [record[k] for k in keys]
        if len({len(c) for c in cols}) != 1:
            raise ValueError("bad gateway handoff record: columns of different lengths")
        rows = []
        for slot, rig, run_id, level, period, soc0, has, sample, t, soc in zip(*cols, strict=True):
            if not (isinstance(slot, int) and 0 <= slot < MAX_GATEWAY_SLOTS
                    and level in self._LEVELS and isinstance(rig, str)
                    and isinstance(run_id, str)):  # fmt: skip
                raise ValueError(f"bad gateway handoff entry for slot {slot!r}")
            rows.append((slot, rig, run_id, level, float(period), float(soc0), bool(has),
                         int(sample), float(t), float(soc)))  # fmt: skip
        if rows:
            self._grow(max(r[0] for r in rows) + 1)
        taken = 0
        for slot, rig, run_id, level, period, soc0, has, sample, t, soc in rows:
            if self.active[slot] and self.run_id.get(slot) != run_id:
                continue
            if not self.active[slot]:
                self.active[slot] = True
                self.served[slot] = False
                self.level[slot] = self._LEVELS.index(level)
                self.period_s[slot], self.initial_soc[slot] = period, soc0
                self.has_last[slot] = False
                self.run_id[slot], self.rig_name[slot] = run_id, rig
            self.seen_s[slot] = self.last_seen_s
            if (
                has
                and not self.served[slot]
                and (not self.has_last[slot] or sample > int(self.last_seq[slot]))
            ):
                self.has_last[slot] = True
                self.last_seq[slot], self.last_time_s[slot], self.last_soc[slot] = sample, t, soc
            taken += 1
        return taken

    def step(
        self, slot, sample, time_s, current_A, voltage_V, temperature_C, valid, counters
    ) -> tuple[np.ndarray, np.ndarray]:
        """Row indices answered (in request order) and their SOC, for one measurement batch
        (columns of shape (n,); `valid` the decoder's per-row mask)."""
        slot = np.asarray(slot, dtype=np.int64)
        n = len(slot)
        inside = slot < len(self.active)
        s = np.where(inside, slot, 0)
        known = inside & self.active[s] & self.served[s] & valid
        has = known & self.has_last[s]
        sample = np.asarray(sample, dtype=np.uint64)
        resend = has & (sample == self.last_seq[s])
        stale = has & (sample < self.last_seq[s])
        fresh = known & ~resend & ~stale
        valid = np.asarray(valid, dtype=bool)
        counters.invalid_rows += int(n - np.count_nonzero(valid))
        counters.before_start += int(np.count_nonzero(valid) - known.sum())
        counters.resent += int(resend.sum())
        counters.stale += int(stale.sum())
        soc = np.where(resend, self.last_soc[s], np.nan)
        lo, hi = SOC_ESTIMATE_RANGE
        for code, level in enumerate(self._LEVELS):
            rows = np.flatnonzero(fresh & (self.level[s] == code))
            if not len(rows):
                continue
            g = s[rows]
            dt = np.where(self.has_last[g], time_s[rows] - self.last_time_s[g], self.period_s[g])
            dt = hold_jumps(dt, self.period_s[g])
            counters.time_jumps += int(np.isnan(dt).sum())
            out = self._stepper_of(level).step(
                self.step_slot[g], current_A[rows], voltage_V[rows], temperature_C[rows], dt
            )
            counters.batches += 1
            counters.batch_rows += len(rows)
            out_of_range = ~((out >= lo) & (out <= hi))
            counters.clipped += int((out_of_range & np.isfinite(out)).sum())
            out = np.clip(out, lo, hi)  # NaN stays NaN: dropped below
            ok = np.isfinite(out)
            g, rows, out = g[ok], rows[ok], out[ok]
            self.has_last[g] = True
            self.last_seq[g] = sample[rows]
            self.last_time_s[g] = time_s[rows]
            self.last_soc[g] = out
            soc[rows] = out
        answered = np.flatnonzero(~np.isnan(soc))
        counters.answered += len(answered)
        return answered, soc[answered]

    def follow(self, slot, sample, time_s, soc) -> None:
        """Estimates another shard published for this gateway (to take it over from them)."""
        slot = np.asarray(slot, dtype=np.int64)
        ok = slot < len(self.active)
        slot = slot[ok]
        ok = self.active[slot] & ~self.served[slot]
        g = slot[ok]
        self.has_last[g] = True
        self.last_seq[g] = np.asarray(sample)[ok]
        self.last_time_s[g] = np.asarray(time_s)[ok]
        self.last_soc[g] = np.asarray(soc)[ok]

    def take_all(self) -> int:
        """Serve every active slot, from its last followed estimate (or its initial SOC)."""
        slots = np.flatnonzero(self.active & ~self.served)
        for s in slots.tolist():
            self.serve(s, self.last_soc[s] if self.has_last[s] else self.initial_soc[s])
        return len(slots)

    def release_all(self) -> int:
        slots = np.flatnonzero(self.served)
        for s in slots.tolist():
            self.unserve(s)
        return len(slots)
