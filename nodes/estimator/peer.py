"""The estimator peer: answers every measurement of a rig with a SOC estimate.

Subscribes to ``soc-hil/<rig>/plant/run`` and ``.../plant/measurement``, publishes
``.../estimator/estimate`` (one estimate per measurement, same ``seq``). State is kept per rig and
reset at each run start, from the run's announced ``initial_soc`` (the BMS's stored SOC) or from
``--initial-soc``. A repeated measurement (same ``seq`` as the last one, e.g. a lockstep resend over
UDP) is answered again from cache without touching the state; an older one is dropped. A malformed
or non-finite measurement is counted, logged (rate-limited) and skipped.

A restarted estimator resumes a run in progress. It keeps each rig's state on disk
(``--state-dir``, default ~/.local/state/soc-hil/estimator; one ``<rig>.json`` written
atomically, by a thread of its own: the file I/O never delays an estimate):
the run id, the last SOC and its sample, stored every second of run time (at most 50 times a
second of wall time). The plant announces a run in progress again every second; when such an
announcement names the run of the stored state, the estimator starts from the stored SOC (what a
BMS has after a reset), not from the run's initial SOC. A run whose plant is gone (its
liveliness token gone for 5 s over Zenoh; silence for 5 s, or 10 sample periods, over
UDP) is ended.

A run is of one level (the ``level`` of its start message: the 48 V pack or one measured cell).
coulomb and ekf are built for the run's level; a NARX artifact runs only at the level it was
trained on, and a run of the other level is refused: logged as an error, counted
(``refused``), and none of its measurements answered.

Examples:
  soc-hil estimator --model layout2
  soc-hil estimator --model models/layout1.json --listen tcp/127.0.0.1:7448
  soc-hil estimator --model ekf --transport udp
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from codec.keys import is_rig_pattern, validate_rig
from codec.messages import (
    SOC_ESTIMATE_RANGE,
    Decoder,
    Estimate,
    Measurement,
    RunControl,
    encode_fields,
)
from nodes.argtypes import fraction, int_at_least, positive_float
from nodes.errors import UserError
from nodes.estimator import Estimator, make_estimator
from nodes.estimator.base import check_initial_soc, measured_step_s, start_soc
from nodes.estimator.fleet import DEFAULT_IDLE_TIMEOUT_S
from nodes.runtime import (
    PLANT_GONE_GRACE_S,
    CpuLatencyQos,
    StopFlag,
    add_low_latency_arg,
    plant_silent_s,
    write_ready_file,
)
from nodes.transport import Transport, add_transport_args, open_transport

log = logging.getLogger(__name__)


@dataclass
class RigState:
    """Everything the estimator keeps for one rig (one pack)."""

    estimator: Estimator
    run_id: str | None = None
    sample_period_s: float = 0.1
    samples: int = 0  #: the run's announced samples (seq is below it)
    last_seq: int | None = None
    last_time_s: float | None = None
    last_reply: bytes | None = None
    last_payload: bytes | None = None  # the last answered measurement (what `rehearse` replays)
    answered: int = 0  # over the rig's life
    run_answered_from: int = 0  # `answered` when the current run started
    resent: int = 0
    stale: int = 0
    #: seq not below the run's announced samples: dropped (it would make the run's own stale)
    out_of_run: int = 0
    #: time_s not after the last measurement's, or more than MAX_STEP_FACTOR periods after it:
    #: answered with the held estimate, not stepped
    time_jumps: int = 0
    before_start: int = 0
    clipped: int = 0
    refused: int = 0
    refused_run_id: str | None = None
    resumed: int = 0
    plant_lost: int = 0
    last_seen_s: float = 0.0  # monotonic time of the rig's last run or measurement message
    stored_time_s: float | None = None  # run time of the stored state
    stored_wall_s: float = 0.0


#: the stored state is refreshed every this much run time [s] ...
STORE_EVERY_S = 1.0
#: ... but not more often than this wall time [s] (lockstep runs go thousands of samples/s)
STORE_MIN_WALL_S = 0.02
STATE_FORMAT = "soc-hil-estimator-state"


class StateStore:
    """Per-rig estimator state on disk: ``DIR/<rig>.json``, replaced atomically.

    `submit` hands a state to a writer thread, which saves the newest one of each rig: the
    file I/O (~0.2-1 ms) stays off the thread that answers measurements. `close` (or `flush`)
    waits until everything submitted is on disk."""

    def __init__(self, directory: Path) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._cond = threading.Condition()
        self._queued: dict[str, dict] = {}
        self._writing = False
        self._closed = False
        self._writer: threading.Thread | None = None

    def path(self, rig: str) -> Path:
        return self.dir / f"{rig}.json"

    def save(self, rig: str, state: dict) -> None:
        """Write `state` now (OSError on failure)."""
        path = self.path(rig)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"format": STATE_FORMAT, **state}))
        os.replace(tmp, path)

    def submit(self, rig: str, state: dict) -> None:
        """Queue `state` for the writer thread (a newer one of the same rig replaces it); after
        `close`, logged and dropped."""
        with self._cond:
            if self._closed:
                log.warning("rig %s: state store closed: state not stored", rig)
                return
            self._queued[rig] = state
            if self._writer is None:
                self._writer = threading.Thread(
                    target=self._write_queued, name="estimator-state", daemon=True
                )
                self._writer.start()
            self._cond.notify_all()

    def _write_queued(self) -> None:
        while True:
            with self._cond:
                while not self._queued and not self._closed:
                    self._cond.wait()
                if not self._queued:
                    return
                queued, self._queued = self._queued, {}
                self._writing = True
            try:
                for rig, state in queued.items():
                    try:
                        self.save(rig, state)
                    except OSError as exc:
                        log.warning("rig %s: storing the state failed: %s", rig, exc)
                    except Exception:  # a bug: logged, and the writer goes on
                        log.exception("rig %s: storing the state failed", rig)
            finally:
                with self._cond:
                    self._writing = False
                    self._cond.notify_all()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything submitted is written; False after `timeout_s`."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._queued and not self._writing, timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, then end the writer thread."""
        self.flush(timeout_s)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._writer is not None:
            self._writer.join(timeout_s)

    def load(self, rig: str) -> dict | None:
        """The stored state of ``rig``, or None (none, or unreadable: logged)."""
        self.flush()  # a state still queued is the newest
        path = self.path(rig)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("stored state %s unreadable (%s): ignored", path, exc)
            return None
        ok = (
            isinstance(d, dict)
            and d.get("format") == STATE_FORMAT
            and isinstance(d.get("run_id"), str)
            and isinstance(d.get("soc"), int | float)
            and math.isfinite(d["soc"])
            and 0.0 <= d["soc"] <= 1.0
        )
        if not ok:
            log.warning("stored state %s is not a valid estimator state: ignored", path)
            return None
        return d


class EstimatorService:
    """Pure message handling of the estimator peer: bytes in, bytes out (no sockets)."""

    def __init__(
        self,
        model_spec: str,
        initial_soc_override: float | None = None,
        *,
        make: Callable[[str], Estimator] = make_estimator,
        store: StateStore | None = None,
    ) -> None:
        """``make(spec, level)`` builds one rig's estimator (tests inject wrappers); ``store``
        keeps each rig's state on disk for a restart (None: nothing stored)."""
        self._model_spec = model_spec
        self._store = store
        self._make = make
        self._override = (
            None if initial_soc_override is None else check_initial_soc(initial_soc_override)
        )
        self._measurement_decoder = Decoder(Measurement)
        self._run_decoder = Decoder(RunControl)
        self._lock = threading.Lock()
        self.rigs: dict[str, RigState] = {}
        self.runs_ended = 0
        # Built once: a bad --model fails at start-up with a clear message, not at the first sample.
        self.model_id = make(model_spec).model_id

    def _rig(self, rig: str) -> RigState:
        state = self.rigs.get(rig)
        if state is None:
            state = self.rigs[rig] = RigState(self._make(self._model_spec))
        return state

    def _at_level(self, rig: str, state: RigState, msg: RunControl):
        """The rig's estimator, or a new one, of the run's level; None (run refused) if the
        model runs at no such level. The rig's estimator is not changed."""
        est = state.estimator
        if getattr(est, "level", "pack") != msg.level:
            est = self._make(self._model_spec, level=msg.level)
        level = getattr(est, "level", "pack")
        if level == msg.level:
            return est
        if state.refused_run_id != msg.run_id:
            state.refused += 1
            state.refused_run_id = msg.run_id
            log.error(
                "rig %s: run %s refused: its data is %s-level and model %s is %s-level "
                "(start the plant with --scale-to %s, or serve a %s-level model)",
                rig,
                msg.run_id,
                msg.level,
                est.model_id,
                level,
                level,
                msg.level,
            )
        return None

    def on_run(self, rig: str, payload: bytes) -> None:
        msg = self._run_decoder.decode(payload)
        with self._lock:
            state = self._rig(rig)
            if msg.event == "start":
                if msg.run_id == state.run_id:
                    state.last_seen_s = time.monotonic()
                    return  # a repeated announcement
                est = self._at_level(rig, state, msg)
                if est is None:
                    state.run_id = None
                    return
                soc0 = self._override if self._override is not None else start_soc(msg.initial_soc)
                stored = self._store.load(rig) if self._store is not None else None
                resume = (
                    stored is not None
                    and stored["run_id"] == msg.run_id
                    and stored.get("model_id") == est.model_id
                )
                if resume:
                    soc0 = float(stored["soc"])
                est.reset(check_initial_soc(soc0))  # before any change: a failure leaves all
                state.estimator = est
                state.run_id, state.sample_period_s = msg.run_id, msg.sample_period_s
                state.samples = msg.samples
                state.last_seq = state.last_time_s = state.last_reply = None
                state.last_payload = None
                state.stored_time_s = None
                state.run_answered_from = state.answered
                state.last_seen_s = time.monotonic()
                if resume:
                    state.resumed += 1
                    log.warning(
                        "rig %s: run %s resumed from the stored SOC %.4f (sample %s, %.1f s "
                        "of run time)",
                        rig,
                        msg.run_id,
                        soc0,
                        stored.get("seq"),
                        stored.get("time_s", float("nan")),
                    )
                else:
                    log.info(
                        "rig %s: run %s started (%s, initial SOC %.4f)",
                        rig,
                        msg.run_id,
                        msg.dataset,
                        soc0,
                    )
            elif msg.event == "end" and msg.run_id == state.run_id:
                self._store_state(rig, state, force=True)
                state.run_id = None
                self.runs_ended += 1
                log.info(
                    "rig %s: run %s ended after %d estimates",
                    rig,
                    msg.run_id,
                    state.answered - state.run_answered_from,
                )

    def _store_state(self, rig: str, state: RigState, force: bool = False) -> None:
        """Store the rig's last estimate when a second of run time passed (see module doc)."""
        if self._store is None or state.run_id is None or state.last_seq is None:
            return
        t = state.last_time_s
        now = time.monotonic()
        if not force and (
            (state.stored_time_s is not None and t - state.stored_time_s < STORE_EVERY_S)
            or now - state.stored_wall_s < STORE_MIN_WALL_S
        ):
            return
        state.stored_time_s, state.stored_wall_s = t, now
        soc = getattr(state.estimator, "_soc", None)
        if soc is None or not (math.isfinite(soc) and 0.0 <= soc <= 1.0):
            return  # nothing a BMS could start from
        self._store.submit(
            rig,
            {
                "rig": rig,
                "run_id": state.run_id,
                "model_id": state.estimator.model_id,
                "seq": state.last_seq,
                "time_s": t,
                "soc": soc,
                "stored_unix_s": time.time(),
            },
        )

    def plant_lost(self, rig: str, why: str) -> None:
        """End the rig's run: its plant is gone (liveliness, or silence)."""
        with self._lock:
            state = self.rigs.get(rig)
            if state is None or state.run_id is None:
                return
            log.warning("rig %s: run %s ended: %s", rig, state.run_id, why)
            self._store_state(rig, state, force=True)
            state.run_id = None
            state.plant_lost += 1
            self.runs_ended += 1

    def silent_rigs(self, now_s: float) -> list[str]:
        """Rigs whose run's plant has been silent too long (monotonic ``now_s``)."""
        with self._lock:
            return [
                rig
                for rig, st in self.rigs.items()
                if st.run_id is not None
                and now_s - st.last_seen_s > plant_silent_s(st.sample_period_s)
            ]

    def on_measurement(self, rig: str, payload: bytes) -> bytes | None:
        """The encoded estimate answering `payload`, or None when there is nothing to answer."""
        # field values, not a Measurement: the hot path builds no message objects
        seq, time_s, current_A, voltage_V, temperature_C = self._measurement_decoder.decode_fields(
            payload
        )
        with self._lock:
            state = self._rig(rig)
            if state.run_id is None:
                state.before_start += 1
                return None
            state.last_seen_s = time.monotonic()
            if state.last_seq is not None:
                if seq == state.last_seq:
                    state.resent += 1
                    return state.last_reply
                if seq < state.last_seq:
                    state.stale += 1
                    return None
            if seq >= state.samples:
                state.out_of_run += 1
                return None
            dt_s = measured_step_s(time_s, state.last_time_s, state.sample_period_s)
            if dt_s != dt_s:
                state.time_jumps += 1
            t0 = time.perf_counter_ns()
            soc = state.estimator.step(current_A, voltage_V, temperature_C, dt_s)
            compute_us = (time.perf_counter_ns() - t0) / 1000.0
            if not math.isfinite(soc):
                raise ValueError(f"estimator produced a non-finite SOC {soc!r} at seq {seq}")
            lo, hi = SOC_ESTIMATE_RANGE
            if not lo <= soc <= hi:  # a diverged estimate must still reach the evaluator
                state.clipped += 1
                soc = min(max(soc, lo), hi)
            reply = encode_fields(Estimate, seq, time_s, soc, state.estimator.model_id, compute_us)
            state.last_seq, state.last_time_s, state.last_reply = seq, time_s, reply
            state.last_payload = payload
            state.answered += 1
            self._store_state(rig, state)
            return reply

    def rehearse(self, rig: str) -> None:
        """Run `on_measurement`'s decode, step and encode on `rig`'s last measurement, changing
        nothing (the estimator's ``rehearse``), so that the next sample, due shortly, runs on
        warm caches. Nothing happens before the run's first answer, or for an estimator
        without ``rehearse``."""
        state = self.rigs.get(rig)
        if state is None or state.run_id is None or state.last_payload is None:
            return
        rehearse = getattr(state.estimator, "rehearse", None)
        if rehearse is None:
            return
        seq, time_s, current_A, voltage_V, temperature_C = self._measurement_decoder.decode_fields(
            state.last_payload
        )
        with self._lock:
            period = state.sample_period_s
            dt_s = measured_step_s(time_s + period, time_s, period)  # warmed too, as the step
            soc = rehearse(current_A, voltage_V, temperature_C, dt_s)
            lo, hi = SOC_ESTIMATE_RANGE
            if math.isfinite(soc):
                encode_fields(
                    Estimate, seq, time_s, min(max(soc, lo), hi), state.estimator.model_id, 0.0
                )


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        default="layout2",
        help="layout1 | layout2 (shipped) | coulomb | ekf | PATH of an artifact (default: layout2)",
    )
    parser.add_argument(
        "--initial-soc",
        type=fraction,
        default=None,
        metavar="X",
        help="start every run from SOC X (0..1) instead of the run's announced stored SOC",
    )
    parser.add_argument(
        "--runs",
        type=int_at_least(0),
        default=0,
        metavar="N",
        help="exit after N runs have ended (default 0: run until Ctrl-C/SIGTERM)",
    )
    parser.add_argument(
        "--state-dir",
        default=None,
        metavar="DIR",
        help="where each rig's state is stored for a restart (default: "
        "$XDG_STATE_HOME/soc-hil/estimator, else ~/.local/state/soc-hil/estimator)",
    )
    parser.add_argument(
        "--no-state", action="store_true", help="store nothing (a restart starts afresh)"
    )
    parser.add_argument(
        "--no-rehearsal",
        action="store_true",
        help="do not rehearse the step shortly before each sample is due (UDP; the rehearsal "
        "keeps the caches warm at 10 Hz and changes no state: docs/transports.md)",
    )
    parser.add_argument(
        "--no-spin",
        action="store_true",
        help="after the rehearsal, sleep until the sample comes instead of waiting awake for "
        "it (UDP; the wait costs at most 2.5 ms of CPU a sample and saves the wake-up)",
    )
    fleet = parser.add_argument_group(
        "fleet (--rig PATTERN: every matching rig and gateway; see docs/fleet.md)"
    )
    fleet.add_argument(
        "--idle-timeout-s",
        type=positive_float,
        default=DEFAULT_IDLE_TIMEOUT_S,
        metavar="S",
        help="forget a rig after S seconds without a message (default %(default)g)",
    )
    fleet.add_argument(
        "--shard",
        type=shard_arg,
        default=None,
        metavar="K/N",
        help="serve the rigs of shard K of N (1 <= K <= N): rigs are split over the live shards "
        "by rendezvous hashing of their names, and move when a shard leaves or returns",
    )
    fleet.add_argument(
        "--shard-group",
        type=_group,
        default="default",
        metavar="NAME",
        help="the shards that split one fleet (default %(default)s)",
    )
    parser.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)
    add_low_latency_arg(parser)
    add_transport_args(parser)


def serve(
    transport: Transport,
    service: EstimatorService,
    stop: StopFlag,
    runs: int = 0,
    ready_file: str | None = None,
    rehearse: bool = True,
    spin: bool = True,
) -> None:
    """Subscribe and answer until `stop` is set (or `runs` runs have ended); `rehearse`: run
    `EstimatorService.rehearse` shortly before each sample is due; `spin` (with it): then wait
    for the sample awake (the transport's `spin`)."""
    rig = transport.rig
    estimates = transport.publisher("estimate")

    def on_measurement(payload: bytes) -> None:
        reply = service.on_measurement(rig, payload)
        if reply is not None:
            estimates.put(reply)

    def on_run(payload: bytes) -> None:
        service.on_run(rig, payload)
        if runs and service.runs_ended >= runs:
            stop.set()

    plant_gone_s: list[float | None] = [None]  # when its liveliness token went

    def on_alive(role: str, alive: bool) -> None:
        if role == "plant":
            plant_gone_s[0] = None if alive else time.monotonic()

    transport.subscribe("run", on_run)
    # answered on the transport's receiving thread: no hand-off per sample
    transport.subscribe(
        "measurement",
        on_measurement,
        inline=True,
        rehearse=(lambda: service.rehearse(rig)) if rehearse else None,
        spin=spin,
    )
    transport.watch_alive(on_alive)
    transport.declare_alive("estimator")
    write_ready_file(ready_file)
    while not stop.wait(0.5):
        now = time.monotonic()
        gone = plant_gone_s[0]
        if gone is not None:
            # a grace time: a plant that ends normally drops its token right after the end,
            # and a router restart drops every token for a moment. While the token is gone it
            # decides (as the evaluator's): a killed plant also falls silent, at the same time
            if now - gone > PLANT_GONE_GRACE_S:
                plant_gone_s[0] = None
                service.plant_lost(rig, "its plant left (liveliness token gone)")
        else:
            for silent in service.silent_rigs(now):
                service.plant_lost(silent, "its plant fell silent")
        if runs and service.runs_ended >= runs:
            break


def shard_arg(text: str) -> tuple[int, int]:
    """``K/N`` -> (K, N), 1 <= K <= N."""
    k, sep, n = text.partition("/")
    if sep and k.isdigit() and n.isdigit() and 1 <= int(k) <= int(n):
        return int(k), int(n)
    raise argparse.ArgumentTypeError(f"bad --shard {text!r}: expected K/N with 1 <= K <= N")


def _group(text: str) -> str:
    try:
        return validate_rig(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"bad --shard-group {text!r}: use 1-64 characters from A-Z a-z 0-9 _ . -"
        ) from None


def run_fleet(args: argparse.Namespace) -> int:
    """``--rig PATTERN`` or ``--shard``: one process for many rigs (nodes.estimator.fleet_peer)."""
    from nodes.estimator.fleet import FleetEstimator, ShardRing
    from nodes.estimator.fleet_peer import FleetPeer

    if args.transport != "zenoh":
        raise UserError("a fleet (--rig PATTERN or --shard) is served over --transport zenoh")
    if args.state_dir is not None:
        raise UserError(
            "--state-dir is for one rig; a fleet keeps no state on disk (shards take over a "
            "rig from its last published estimate)"
        )
    ring = ShardRing(args.shard[0]) if args.shard else None
    holder: list[FleetPeer] = []
    try:
        fleet = FleetEstimator(
            args.model,
            args.initial_soc,
            idle_timeout_s=args.idle_timeout_s,
            owns=lambda route: holder[0].owns(route),
        )
    except (ValueError, FileNotFoundError) as exc:
        raise UserError(f"bad --model {args.model!r}: {exc}") from None
    stop = StopFlag().install()
    with (
        CpuLatencyQos(args.low_latency),
        open_transport(args, role="estimator", fleet=True) as transport,
    ):
        peer = FleetPeer(transport, fleet, ring=ring, group=args.shard_group)
        holder.append(peer)
        log.info(
            "estimator %s serving rigs %r over zenoh%s",
            fleet.model_id,
            args.rig,
            f" as shard {args.shard[0]}/{args.shard[1]}" if args.shard else "",
        )
        peer.serve(stop, args.runs, args.ready_file)
        log.info(
            "estimator done: %s transport %s",
            json.dumps(peer.stats()),
            json.dumps(transport.stats()),
        )
    return 0


def run(args: argparse.Namespace) -> int:
    from nodes import paths

    if is_rig_pattern(args.rig) or args.shard is not None:
        return run_fleet(args)
    try:
        store = (
            None
            if args.no_state
            else StateStore(Path(args.state_dir) if args.state_dir else paths.estimator_state_dir())
        )
    except OSError as exc:
        raise UserError(f"bad --state-dir {args.state_dir!r}: {exc}") from None
    try:
        service = EstimatorService(args.model, args.initial_soc, store=store)
    except (ValueError, FileNotFoundError) as exc:  # unknown name, bad or missing artifact
        raise UserError(f"bad --model {args.model!r}: {exc}") from None
    stop = StopFlag().install()
    try:
        _serve_one(args, service, stop)
    finally:
        if store is not None:  # the transport is closed: nothing submits any more
            store.close()
    return 0


def _serve_one(args: argparse.Namespace, service: EstimatorService, stop: StopFlag) -> None:
    with CpuLatencyQos(args.low_latency), open_transport(args, role="estimator") as transport:
        log.info("estimator %s on rig %s over %s", service.model_id, transport.rig, transport.name)
        serve(
            transport,
            service,
            stop,
            args.runs,
            args.ready_file,
            rehearse=not args.no_rehearsal,
            spin=not args.no_spin,
        )
        stats = {
            rig: {
                "answered": s.answered,
                "resent": s.resent,
                "stale": s.stale,
                "out_of_run": s.out_of_run,
                "time_jumps": s.time_jumps,
                "before_start": s.before_start,
                "clipped": s.clipped,
                "refused_runs": s.refused,
                "resumed": s.resumed,
                "plant_lost": s.plant_lost,
            }
            for rig, s in service.rigs.items()
        }
        log.info(
            "estimator done: %s transport %s", json.dumps(stats), json.dumps(transport.stats())
        )
