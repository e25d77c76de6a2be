"""The estimator peer for a fleet: ``soc-hil estimator --rig PATTERN`` (and ``--shard K/N``).

A thin loop around `nodes.estimator.fleet` (see docs/fleet.md):

- per-rig streams of every rig matching the pattern: run messages and measurements are decoded
  on Zenoh's receiving thread. A measurement that finds the service idle and comes more than
  `INLINE_GAP_S` after the previous one is stepped and answered right there (one row:
  `step_row`); the others (a step running, a dense stream, the fleet's state held) queue, and
  a stepping thread takes everything queued at once as one batch (under load, batches grow by
  themselves). Either way one estimate per measurement is published on that rig's key;
- batch streams of every matching gateway: one measurement batch -> one estimate batch, stepped
  as arrays;
- shards: each holds the liveliness token ``soc-hil/@shards/<group>/<K>``; rigs (and gateways)
  go to the live shard of highest rendezvous weight. Every shard follows all estimates, so when
  a shard's token goes the others take its rigs at once, each from its last published estimate.
  A shard that (re)joins serves nothing for `JOIN_GRACE_S`: the shards that held its rigs stop
  answering them when they see its token and hand each one over with its last estimate
  (``soc-hil/@shards/<group>/handoff``), so no measurement is answered twice.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import msgpack
import numpy as np

from codec.batch import (
    MAX_BATCH_BYTES,
    EstimateBatch,
    decode_estimate_batch,
    decode_measurement_batch,
    encode_batch,
)
from codec.keys import ROOT
from codec.messages import Decoder, Estimate, Measurement, RunControl, encode_fields
from nodes.estimator.fleet import FleetEstimator, Row, ShardRing
from nodes.runtime import StopFlag, write_ready_file

log = logging.getLogger(__name__)

#: a (re)joining shard serves nothing for this long [s]: the rigs' holders see its token first
JOIN_GRACE_S = 1.0
#: a handoff to a shard that joined is published again this much later [s] (within its grace)
HANDOFF_REPEAT_S = 0.4
#: how often idle rigs are looked for [s]
EXPIRE_EVERY_S = 1.0
#: a measurement this soon after the previous one queues for the stepping thread [s], else
#: (and when nothing is queued or running) it is answered on the receiving thread: dense
#: streams are stepped in batches and keep Zenoh's thread free to receive
INLINE_GAP_S = 0.0005


def shard_prefix(group: str) -> str:
    return f"{ROOT}/@shards/{group}"


class FleetPeer:
    """Wires a `FleetEstimator` to a fleet `ZenohTransport` (module docstring)."""

    def __init__(
        self,
        transport,
        fleet: FleetEstimator,
        *,
        ring: ShardRing | None = None,
        group: str = "default",
    ) -> None:
        self.t = transport
        self.fleet = fleet
        self.ring = ring
        self.group = group
        self._lock = threading.Lock()  # the fleet's state
        self._cond = threading.Condition()
        self._pending: list[Row] = []  # measurements that came while a step was running
        self._busy = False  # a step is running (on a receiving thread or the stepper)
        self.inline_steps = 0  # measurements answered on the receiving thread
        self._last_arrival_s = 0.0  # when the last measurement came (monotonic)
        self._run_decoder = Decoder(RunControl)
        self._meas_decoder = Decoder(Measurement)
        self._est_decoder = Decoder(Estimate)
        self._model = fleet.model_id
        self._live: set[int] = set()
        self._ring_dirty = threading.Event()
        self._joined_s: float | None = None
        self._handed: dict[str, tuple[int, float, float]] = {}
        self._handed_gateways: set[str] = set()  # gateways handed to this shard (in its grace)
        self._handoff_n = 0  # handoffs this shard published
        self._handoffs_seen: collections.deque = collections.deque(maxlen=64)  # (from, n)
        self.handoffs_sent = 0
        self.handoffs_received = 0

    # --- shards ------------------------------------------------------------------------------
    def _in_grace(self) -> bool:
        return self._joined_s is None or time.monotonic() - self._joined_s < JOIN_GRACE_S

    def owns(self, route: str) -> bool:
        """Whether this process serves `route` now (always, without shards)."""
        if self.ring is None:
            return True
        if not self.ring.owns(route):
            return False
        return not self._in_grace() or route in self._handed or route in self._handed_gateways

    def _on_token(self, key: str, alive: bool) -> None:
        tail = key.rsplit("/", 1)[1]
        if not tail.isdigit():
            return
        k = int(tail)
        with self._lock:
            (self._live.add if alive else self._live.discard)(k)
        log.info("shard %d %s", k, "joined" if alive else "left")
        self._ring_dirty.set()

    def _on_handoff(self, payload: bytes) -> None:
        obj = msgpack.unpackb(payload, raw=False)
        if not isinstance(obj, dict) or obj.get("type") != "handoff" or obj.get("v") != 1:
            raise ValueError("not a handoff message")
        tag = (obj.get("from"), obj.get("n"))
        if tag[1] is not None:
            if tag in self._handoffs_seen:
                return  # a repeat of one already applied
            self._handoffs_seen.append(tag)
        rigs = obj.get("rigs")
        gateways = obj.get("gateways", {})
        known = obj.get("known", {})
        if not isinstance(rigs, dict):
            raise ValueError("bad handoff `rigs`")
        if not isinstance(known, dict):
            raise ValueError("bad handoff `known`")
        if not isinstance(gateways, dict) or not all(isinstance(g, str) for g in gateways):
            raise ValueError("bad handoff `gateways`")
        with self._lock:
            mine = {}
            for key, record in rigs.items():
                if not isinstance(key, str) or not isinstance(record, list) or len(record) != 9:
                    raise ValueError("bad handoff entry")
                if self.ring.owns(str(record[8])):
                    try:
                        mine[key] = self.fleet.adopt(key, record)
                    except (TypeError, ValueError) as exc:
                        raise ValueError(f"bad handoff entry for {key!r}: {exc}") from None
            # the runs of rigs another shard keeps: a shard that came up after their starts
            # knows them, follows their estimates and can take them over if that shard goes
            for key, record in known.items():
                if not isinstance(key, str) or not isinstance(record, list) or len(record) != 9:
                    raise ValueError("bad handoff `known` entry")
                # unserved here until the ring gives them to this shard (this shard's ring
                # may not hold the sender yet: its join grace keeps them unserved meanwhile)
                if key not in self.fleet.rigs:
                    try:
                        self.fleet.adopt(key, record)
                    except (TypeError, ValueError) as exc:
                        raise ValueError(f"bad handoff `known` entry {key!r}: {exc}") from None
            self._handed.update(mine)
            self.handoffs_received += len(mine)
            taken = 0
            for name, record in gateways.items():
                if self.ring.owns(name):
                    taken += self.fleet.adopt_gateway(name, record)
                    self._handed_gateways.add(name)
            self.handoffs_received += taken
        if mine or taken:
            self._ring_dirty.set()

    def _apply_ring(self) -> None:
        with self._lock:
            joined = not set(self._live) <= set(self.ring.live)
            self.ring.set_live(self._live)
            released = [
                k
                for k, r in self.fleet.rigs.items()
                if r.slot is not None and not self.owns(r.route)
            ]
            states = {k: self.fleet.export(k) for k in released}
            # a shard that joined may have missed the run starts of the rigs kept here
            kept = [k for k, r in self.fleet.rigs.items() if r.slot is not None] if joined else []
            known = {k: self.fleet.export(k) for k in kept if k not in states}
            gw_states = {
                name: gw.export()
                for name, gw in self.fleet.gateways.items()
                if gw.served.any() and not self.owns(name)
            }
            moved = self.fleet.reassign(self._handed)
            if not self._in_grace():
                self._handed.clear()
                self._handed_gateways.clear()
        handoff = {k: v for k, v in states.items() if v is not None}
        known = {k: v for k, v in known.items() if v is not None}
        if handoff or gw_states or known:
            self._handoff_n += 1
            msg = {"v": 1, "type": "handoff", "from": self.ring.me, "rigs": handoff}
            msg["n"] = self._handoff_n  # with `from`, tells a repeated handoff apart
            if gw_states:
                msg["gateways"] = gw_states
            if known:
                msg["known"] = known
            payload = msgpack.packb(msg)
            self._handoff_pub.put(payload)
            if joined:  # again within the joiner's grace, should the first put beat its
                # subscription to this peer (adopting a handoff twice changes nothing)
                timer = threading.Timer(HANDOFF_REPEAT_S, self._put_handoff, (payload,))
                timer.daemon = True
                timer.start()
            self.handoffs_sent += len(handoff) + sum(len(g["slot"]) for g in gw_states.values())
        if moved["taken"] or moved["released"]:
            log.warning(
                "shard %d: took %d rigs, handed over %d (live shards %s)",
                self.ring.me,
                len(moved["taken"]),
                len(moved["released"]),
                sorted(self.ring.live),
            )

    def _put_handoff(self, payload: bytes) -> None:
        try:
            self._handoff_pub.put(payload)
        except Exception:  # the session closing meanwhile: the joiner has its first copy
            log.debug("repeating the handoff failed", exc_info=True)

    # --- streams -----------------------------------------------------------------------------
    def _on_run(self, rig: str, payload: bytes) -> None:
        msg = self._run_decoder.decode(payload)
        with self._lock:
            if msg.event == "start":
                self.fleet.start(rig, rig, rig, msg)
                return
            ended = self.fleet.end(rig, msg.run_id)
        if ended:
            self.t.release_rig(rig)

    def _on_measurement(self, rig: str, payload: bytes) -> None:
        row = Row(rig, *self._meas_decoder.decode_fields(payload))
        now = time.monotonic()
        sparse = now - self._last_arrival_s > INLINE_GAP_S
        self._last_arrival_s = now
        with self._cond:
            # behind what is queued (a rig's order holds), or in a stream too dense to step
            # on the receiving thread without holding up the next
            # ... or the fleet's state is held (a gateway's batch, a shard change): Zenoh's
            # thread never waits for it
            if self._busy or self._pending or not sparse or not self._lock.acquire(False):
                self._pending.append(row)
                self._cond.notify()
                return
            self._busy = True
        try:
            self.inline_steps += self._step([row], locked=True)
        finally:
            with self._cond:
                self._busy = False
                if self._pending:
                    self._cond.notify()

    def _on_estimate(self, rig: str, payload: bytes) -> None:
        e = self._est_decoder.decode(payload)
        with self._lock:
            self.fleet.follow(rig, e.seq, e.time_s, e.soc)

    def _on_batch(self, gateway: str, payload: bytes) -> None:
        b = decode_measurement_batch(payload)
        t0 = time.perf_counter_ns()
        c = self.fleet.counters
        with self._lock:
            gw = self.fleet.gateway(gateway)
            serve = self.owns(gateway)
            started, refused = gw.start_many(b.starts, serve)
            gw.touch(b.slot)
            c.runs_started += started
            c.refused += refused
            if not serve:
                c.not_served += len(b.slot)
                for slot in b.ends:
                    gw.free(int(slot))
                return
            rows, soc = gw.step(
                b.slot,
                b.sample,
                b.time_s,
                b.current_A,
                b.voltage_V,
                b.temperature_C,
                b.valid,
                c,
            )
            for slot in b.ends:
                gw.free(int(slot))
                c.runs_ended += 1
        compute_us = (time.perf_counter_ns() - t0) / 1000.0
        reply = EstimateBatch(
            seq=b.seq,
            model=self._model,
            compute_us=compute_us,
            slot=np.asarray(b.slot)[rows],
            sample=np.asarray(b.sample)[rows],
            time_s=np.asarray(b.time_s)[rows],
            soc=soc,
            dropped=len(b.slot) - len(rows),
        )
        self.t.rig_publisher(gateway, "estimate_batch", max_bytes=MAX_BATCH_BYTES).put(
            encode_batch(reply)
        )

    def _on_estimate_batch(self, gateway: str, payload: bytes) -> None:
        e = decode_estimate_batch(payload)
        with self._lock:
            gw = self.fleet.gateways.get(gateway)
            if gw is not None and not self.owns(gateway):
                ok = e.valid
                gw.follow(e.slot[ok], e.sample[ok], e.time_s[ok], e.soc[ok])

    def _stepper(self, stop: StopFlag) -> None:
        """Steps everything queued while a step ran as one batch, and publishes one estimate
        per measurement, in order."""
        while not stop.is_set():
            with self._cond:
                if self._busy or not self._pending:
                    self._cond.wait(0.2)
                    continue
                rows, self._pending = self._pending, []
                self._busy = True
            try:
                self._step(rows)
            except Exception:  # a bug: logged, and the stepper goes on with the next rows
                log.exception("stepping %d measurements failed", len(rows))
            finally:
                with self._cond:
                    self._busy = False

    def _step(self, rows: list[Row], locked: bool = False) -> int:
        """Step `rows` and publish their answers (how many is returned); `locked`: the caller
        holds the fleet's lock (released here)."""
        t0 = time.perf_counter_ns()
        if not locked:
            self._lock.acquire()
        try:
            answers = self.fleet.step(rows)
        finally:
            self._lock.release()
        per_row_us = (time.perf_counter_ns() - t0) / 1000.0 / len(rows)
        model = self._model
        for a in answers:
            try:
                self.t.rig_publisher(a.key, "estimate").put(
                    encode_fields(Estimate, a.seq, a.time_s, a.soc, model, per_row_us)
                )
            except Exception:  # session closing, or a bug: never kill the stepper
                log.exception("rig %s: publishing the estimate failed", a.key)
        return len(answers)

    # --- the loop ----------------------------------------------------------------------------
    def serve(self, stop: StopFlag, runs: int = 0, ready_file: str | None = None) -> None:
        t = self.t
        if self.ring is not None:
            prefix = shard_prefix(self.group)
            self._handoff_pub = t.session.declare_publisher(f"{prefix}/handoff")
            t.subscribe_rigs("estimate", self._on_estimate, inline=True)
            t.subscribe_rigs(
                "estimate_batch", self._on_estimate_batch, inline=False, max_bytes=MAX_BATCH_BYTES
            )
            t.subscribe_key(
                f"{prefix}/handoff", "handoff", self._on_handoff, max_bytes=MAX_BATCH_BYTES
            )
            t.watch_tokens(f"{prefix}/*", self._on_token)
        t.subscribe_rigs("run", self._on_run, inline=True)
        t.subscribe_rigs("measurement", self._on_measurement, inline=True)
        t.subscribe_rigs(
            "measurement_batch", self._on_batch, inline=False, max_bytes=MAX_BATCH_BYTES
        )
        worker = threading.Thread(target=self._stepper, args=(stop,), name="fleet-stepper")
        worker.start()
        if self.ring is not None:
            t.declare_token(f"{shard_prefix(self.group)}/{self.ring.me}")
            self._joined_s = time.monotonic()
        t.declare_alive("estimator")
        write_ready_file(ready_file)
        next_expire = time.monotonic() + EXPIRE_EVERY_S
        grace_over = self.ring is None
        try:
            while not stop.wait(0.05):
                now = time.monotonic()
                if not grace_over and not self._in_grace():
                    grace_over = True
                    self._ring_dirty.set()
                if self.ring is not None and self._ring_dirty.is_set():
                    self._ring_dirty.clear()
                    self._apply_ring()
                if now >= next_expire:
                    next_expire = now + EXPIRE_EVERY_S
                    with self._lock:
                        gone = self.fleet.expire()
                    for key in gone:
                        if "#" not in key:
                            t.release_rig(key)
                    if gone:
                        log.info("%d idle rigs forgotten", len(gone))
                if runs and self.fleet.counters.runs_ended >= runs:
                    break
        finally:
            stop.set()
            with self._cond:
                self._cond.notify_all()
            worker.join(5.0)

    def stats(self) -> dict:
        return {
            **self.fleet.counters.as_dict(),
            "rigs": len(self.fleet.rigs),
            "gateway_rigs": sum(len(g) for g in self.fleet.gateways.values()),
            "handoffs_sent": self.handoffs_sent,
            "handoffs_received": self.handoffs_received,
            "inline_steps": self.inline_steps,
        }
