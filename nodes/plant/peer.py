"""The plant peer: steps the pack (or replays a dataset) and publishes what the BMS measures.

Per sample k it publishes the reference (true SOC, true current; for the evaluator only) and then
the measurement (sensor current, terminal voltage, cell temperature; for the estimator), both with
``seq = k``. A run is framed by ``run`` messages: ``start`` (dataset, samples, sample period,
the BMS's stored SOC at power-up) and ``end``.

Pacing (--pace): ``realtime`` sends each sample at its time stamp (the paper's HIL: 10 Hz; a
measured file's own irregular steps), ``Nx`` N times faster, ``lockstep`` sends sample k+1 only
after the estimate of k arrived (the fastest lossless run). A measurement whose estimate does
not come within the resend timeout is sent again, up to --retries times, then counted as lost.
The resend timeout adapts to the measured round trip as TCP's does (RFC 6298: smoothed round
trip + 4 x its variation, at least twice the round trip, doubled at each resend of the same
sample), between a floor (20 ms over UDP, 250 ms over Zenoh, whose links do not lose) and
--lockstep-timeout-s, which is also the timeout before the first round trip is known.

While a run is in progress the plant announces its start again every second, and at once when an
estimator appears (Zenoh liveliness): a restarted estimator or evaluator joins the run in
progress without its original start message.

Examples:
  soc-hil plant --data data/test_a.csv --pace lockstep
  soc-hil plant --cycle us06 --strategy cd --pace realtime
  soc-hil plant --data data/test_b.csv --transport udp --pace 10x
  soc-hil plant --data 551_US06_processed.csv --current-offset-A 0.03 --pace lockstep

A measured file runs at its own level (one cell): the run's start message says so, and an
estimator of the other level refuses the run. --scale-to moves it by the I/Q rule first.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from codec.messages import Decoder, Estimate, Measurement, Reference, RunControl, encode
from nodes.argtypes import existing_file, fraction, int_at_least, pace, positive_float
from nodes.datainput import add_data_args, read_data
from nodes.dataset import Dataset, load_csv, require_reference
from nodes.errors import UserError
from nodes.runtime import (
    CpuLatencyQos,
    Pace,
    Pacer,
    StopFlag,
    add_low_latency_arg,
    check_output_file,
    percentiles,
    write_ready_file,
)
from nodes.transport import Transport, add_transport_args, open_transport
from nodes.transport.base import RateLimited

log = logging.getLogger(__name__)

#: a lockstep run whose first this many samples are all lost (after every resend) is not being
#: served (the estimator refuses it, or serves other rigs): the plant stops instead of trying
#: every sample for ~17 s
UNANSWERED_RUN_SAMPLES = 2
_limited = RateLimited(log)


def wire_name(text: str) -> str:
    """`text` as a wire string: printable ASCII (others become '_'), at most MAX_STR_LEN."""
    from codec.messages import MAX_STR_LEN

    return "".join(c if c.isascii() and c.isprintable() else "_" for c in text)[:MAX_STR_LEN]


def run_from_csv(path: str | Path, limit: int | None = None) -> Dataset:
    """A data file as a run at its own level (a dataset CSV, or a measured file of one cell);
    `limit` keeps its first samples."""
    return require_reference(load_csv(path), "soc-hil plant").head(limit)


class Stopped(Exception):
    """Ctrl-C/SIGTERM before the run began: nothing was sent."""


@dataclass
class PlantStats:
    samples: int = 0
    sent: int = 0
    resent: int = 0
    lost: int = 0
    answered: int = 0
    #: estimates whose seq the plant has not sent yet (forged, or another run's): ignored, so
    #: that the real answer, when it comes, still counts and lockstep goes on
    unsent: int = 0
    wall_s: float = 0.0

    def as_dict(self, rtt_us: np.ndarray) -> dict:
        return {
            "samples": self.samples,
            "sent": self.sent,
            "resent": self.resent,
            "lost": self.lost,
            "answered": self.answered,
            "unsent": self.unsent,
            "wall_s": self.wall_s,
            "samples_per_s": self.sent / self.wall_s if self.wall_s > 0 else None,
            "rtt_us": percentiles(rtt_us),
        }


#: floor of the adaptive lockstep resend timeout per transport [s]: UDP loses datagrams; a
#: Zenoh link does not (a resend there only covers a restarted peer or router)
MIN_RESEND_S = {"udp": 0.02, "zenoh": 0.25}
#: how often a run in progress is announced again [s]
ANNOUNCE_EVERY_S = 1.0


class ResendTimer:
    """TCP's retransmission timer (RFC 6298) for lockstep: round trips in, timeouts out [s].

    ``timeout(attempt)`` = clamp(SRTT + 4·RTTVAR, floor, ``max_s``) · 2**attempt (capped at
    ``max_s``); ``max_s`` before the first round trip. Feed only round trips of samples sent
    once (Karn's rule: an answer to a resent sample is ambiguous). A round trip longer than
    the timeout (a busy host) causes a resend that was not needed: answered from the
    estimator's cache, it reaches the evaluator as a duplicate estimate.
    """

    def __init__(self, min_s: float, max_s: float) -> None:
        self.min_s = float(min(min_s, max_s))
        self.max_s = float(max_s)
        self.srtt_s: float | None = None
        self.rttvar_s = 0.0

    def update(self, rtt_s: float) -> None:
        if self.srtt_s is None:
            self.srtt_s, self.rttvar_s = rtt_s, rtt_s / 2.0
        else:
            self.rttvar_s = 0.75 * self.rttvar_s + 0.25 * abs(self.srtt_s - rtt_s)
            self.srtt_s = 0.875 * self.srtt_s + 0.125 * rtt_s

    def timeout(self, attempt: int = 0) -> float:
        if self.srtt_s is None:
            base = self.max_s
        else:
            # 2·SRTT too: a slow but steady estimator has a small variation, and SRTT + 4·RTTVAR
            # alone would then sit just above its round trip
            rto = max(self.srtt_s + 4.0 * self.rttvar_s, 2.0 * self.srtt_s)
            base = min(max(rto, self.min_s), self.max_s)
        return min(base * 2.0 ** min(attempt, 30), self.max_s)


class RunSender:
    """Sends one run sample by sample and watches the estimates that answer it.

    In lockstep the estimate callback itself sends the next sample (no thread hand-off on the
    hot path); the calling thread only watches for a missing answer and resends. Paced runs are
    sent from the calling thread on a deadline schedule.
    """

    def __init__(
        self, transport: Transport, run: Dataset, timer: ResendTimer | None = None
    ) -> None:
        self.run = run
        self.transport_rig = transport.rig
        self.timer = timer or ResendTimer(MIN_RESEND_S.get(transport.name, 0.25), 1.0)
        self._resent_k = -1  # the last sample sent more than once (Karn's rule)
        self._pub = {s: transport.publisher(s) for s in ("reference", "measurement")}
        self._decoder = Decoder(Estimate)
        self._lock = threading.Lock()
        self._progress = threading.Condition(self._lock)
        rows = zip(
            run.time_s.tolist(),
            run.current_A.tolist(),
            run.voltage_V.tolist(),
            run.temperature_C.tolist(),
            run.soc.tolist(),
            run.current_true_A.tolist(),
            strict=True,
        )
        # every frame encoded before the run: off the round trip, and a sample the protocol
        # cannot carry stops the plant before its start, not half-way in an estimate callback
        self._frames: list[tuple[bytes, bytes]] = []
        for k, (t, i_meas, v, temp, soc, i_true) in enumerate(rows):
            try:
                self._frames.append(
                    (
                        encode(Reference(seq=k, time_s=t, soc=soc, current_true_A=i_true)),
                        encode(
                            Measurement(
                                seq=k, time_s=t, current_A=i_meas, voltage_V=v, temperature_C=temp
                            )
                        ),
                    )
                )
            except ValueError as exc:
                raise UserError(
                    f"{run.name}: sample {k} (time {t:g} s) cannot be sent: {exc}"
                ) from None
        self.sent_s = np.full(run.n, np.nan)
        self.arrival_s = np.full(run.n, np.nan)
        self.sent = 0  # samples [0, sent) have been sent
        self.lockstep = False
        self.stats = PlantStats(samples=run.n)
        self._last_measurement = b""
        self._last_reference = b""

    def _send(self, k: int) -> None:
        self._last_reference, self._last_measurement = self._frames[k]
        self._pub["reference"].put(self._last_reference)
        self.sent_s[k] = time.perf_counter()
        self._pub["measurement"].put(self._last_measurement)
        self.sent = k + 1
        self.stats.sent += 1

    def on_estimate(self, payload: bytes) -> None:
        msg = self._decoder.decode(payload)
        now = time.perf_counter()
        with self._lock:
            k = msg.seq
            if k >= self.sent:
                self.stats.unsent += 1
                _limited.warning(
                    "unsent", "an estimate for sample %d, not sent yet (%d sent): ignored", k,
                    self.sent,
                )  # fmt: skip
                return
            if not math.isnan(self.arrival_s[k]):
                return
            self.arrival_s[k] = now
            if self.lockstep and k != self._resent_k:
                self.timer.update(now - self.sent_s[k])
            if self.lockstep and k == self.sent - 1 and self.sent < self.run.n:
                self._send(self.sent)
            elif not self.lockstep or k == self.run.n - 1:
                # lockstep wakes the watcher only at the end: a wake-up per sample would cost
                # more than the sample itself
                self._progress.notify_all()

    def answered(self, k: int) -> bool:
        return not math.isnan(self.arrival_s[k])

    def send_lockstep(self, stop: StopFlag, retries: int, bar, give_up_s: float = math.inf) -> None:
        """Send every sample, each after the previous one's estimate. A sample whose estimate
        has not come within the resend timeout (:class:`ResendTimer`) is sent again, up to
        `retries` times, then counted as lost. No estimate at all for `give_up_s` (the
        estimator gone for good) is a ``UserError``: the run stops there."""
        with self._lock:
            self.lockstep = True
            self._send(0)
            watched, since, attempts = 0, time.perf_counter(), 0
            answer_s = since  # when the last estimate came (or the run began)
            while not stop.is_set():
                last = self.sent - 1
                if self.sent == self.run.n and self.answered(last):
                    break
                now = time.perf_counter()
                if last != watched or self.answered(last):
                    if self.answered(watched):  # moved on by an answer, not by a sample lost
                        answer_s = now
                    watched, since, attempts = last, self.sent_s[last], 0
                elif now - answer_s > give_up_s:
                    raise UserError(
                        f"no estimate for {give_up_s:g} s (--wait-s) after sample "
                        f"{self.sent} of {self.run.n}: the estimator on rig "
                        f"{self.transport_rig!r} is gone; the run stops here"
                    )
                elif now - since >= self.timer.timeout(attempts):
                    attempts, since = attempts + 1, now
                    if attempts <= retries:
                        self.stats.resent += 1
                        self._resent_k = last
                        # the reference too: a router restart may have lost both (the
                        # evaluator keeps the first of each)
                        self._pub["reference"].put(self._last_reference)
                        self._pub["measurement"].put(self._last_measurement)
                    else:  # give up on this sample: count it lost and go on
                        self.stats.lost += 1
                        log.warning("no estimate for sample %d after %d sends", last, retries + 1)
                        if (
                            self.stats.lost >= UNANSWERED_RUN_SAMPLES
                            and not np.isfinite(self.arrival_s[: self.sent]).any()
                        ):  # not an outage: this run is not being served at all
                            raise UserError(
                                f"no estimate for any of the run's first {self.stats.lost} "
                                f"samples after {retries + 1} sends each: the estimator on "
                                f"rig {self.transport_rig!r} refuses the run (a model of the "
                                "other level? see its log) or does not serve this rig; stopped"
                            )
                        if self.sent == self.run.n:
                            break
                        self._send(self.sent)
                        continue
                bar.update(self.sent - bar.n)
                # sleep until the watched sample's deadline, but no longer than a fresh sample's
                # timeout: one sent meanwhile has its deadline within that (the callback does
                # not wake us: that would cost a wake-up per sample)
                base = self.timer.timeout()
                deadline = since + self.timer.timeout(attempts)
                self._progress.wait(min(max(deadline - time.perf_counter(), 0.001), base, 0.25))
            self.lockstep = False

    def send_paced(self, pace: Pace, stop: StopFlag, bar) -> None:
        pacer = Pacer(self.run.time_s, pace)
        for k in range(self.run.n):
            if stop.is_set():
                break
            pacer.wait_until(k, stop)
            with self._lock:
                self._send(k)
            bar.update(1)

    def wait_last(self, timeout_s: float) -> None:
        if self.sent:
            with self._lock:
                self._progress.wait_for(lambda: self.answered(self.sent - 1), timeout_s)


class Announcer:
    """Calls ``announce()`` every ``period_s`` from its own thread, and at once on ``poke()``,
    until ``stop()`` (which waits for a call in progress)."""

    def __init__(self, announce, period_s: float) -> None:
        self._announce = announce
        self._period_s = period_s
        self._wake = threading.Event()
        self._stopped = False
        self._thread = threading.Thread(target=self._loop, name="announce", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def poke(self) -> None:
        self._wake.set()

    def _loop(self) -> None:
        while True:
            self._wake.wait(self._period_s)
            self._wake.clear()
            if self._stopped:
                return
            try:
                self._announce()
            except Exception:  # a closed transport at shutdown: stop announcing
                log.debug("announcing the run failed", exc_info=True)
                return

    def stop(self) -> None:
        self._stopped = True
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(5.0)


def publish_run(
    transport: Transport,
    run: Dataset,
    *,
    pace: Pace,
    initial_soc: float | None = None,
    run_id: str | None = None,
    lockstep_timeout_s: float = 1.0,
    retries: int = 20,
    wait_s: float = 30.0,
    stop: StopFlag | None = None,
    progress: bool = True,
    expect_evaluator: bool = True,
) -> dict:
    """Send `run` through `transport`; returns the plant's statistics (round trips in µs)."""
    stop = stop or StopFlag()
    soc0 = float(run.soc[0]) if initial_soc is None else float(initial_soc)
    run_id = run_id or uuid.uuid4().hex[:12]
    run_pub = transport.publisher("run")
    sender = RunSender(
        transport,
        run,
        ResendTimer(MIN_RESEND_S.get(transport.name, 0.25), lockstep_timeout_s),
    )
    # on Zenoh's network thread: in lockstep the callback sends the next sample, and a hop to
    # a callback thread per sample cost ~3 % of the lockstep rate (docs/benchmarks.md)
    transport.subscribe("estimate", sender.on_estimate, inline=True)
    transport.declare_alive("plant")
    # A UDP probe waits for an answer from every configured listener of a stream, the
    # evaluator's included; without an evaluator, from one listener of the measurements (the
    # estimator: a peer with a wrong key answers no probe)
    streams = ("measurement", "reference", "run") if expect_evaluator else ("measurement",)

    def waited(check: Callable[[float], bool]) -> bool:
        """`check(timeout_s)` in slices up to `wait_s`, so that Ctrl-C/SIGTERM ends the wait."""
        deadline = time.monotonic() + wait_s
        while True:
            left = deadline - time.monotonic()
            if check(max(0.0, min(0.2, left))):
                return True
            if stop is not None and stop.is_set():
                raise Stopped("stopped before the run started (still waiting for its peers)")
            if left <= 0.2:
                return False

    for stream in streams:
        if not waited(lambda t, s=stream: transport.wait_for_subscribers(s, t, expect_evaluator)):
            raise UserError(
                f"nobody subscribed to {stream!r} on rig {transport.rig!r} within "
                f"{wait_s:g} s (start the estimator/evaluator; check --connect, or over UDP "
                f"the ports and --udp-key-file)"
            )
    # A peer declares its liveliness token after all its subscriptions: seeing it means the
    # peer is fully up (no-op over UDP, where the probes above did that).
    for role in ("estimator", "evaluator") if expect_evaluator else ("estimator",):
        if not waited(lambda t, r=role: transport.wait_for_alive(r, t)):
            raise UserError(f"no {role} alive on rig {transport.rig!r} within {wait_s:g} s")

    def control(event: str, seq: int, samples: int = run.n) -> None:
        msg = RunControl(
            seq=seq,
            event=event,
            run_id=run_id,
            dataset=wire_name(run.name),
            samples=samples,
            sample_period_s=run.sample_period_s,
            initial_soc=soc0,
            level=run.level,
        )
        # Control messages are rare and a lost one stalls a UDP run: send each three times
        # (receivers ignore repeats of the same run_id/event).
        for _ in range(3 if transport.name == "udp" else 1):
            run_pub.put(encode(msg))

    announcer = Announcer(lambda: control("start", 0), ANNOUNCE_EVERY_S)
    # a peer that (re)appears hears the run at once (no-op over UDP: the period covers it)
    transport.watch_alive(lambda role, alive: alive and role == "estimator" and announcer.poke())
    control("start", 0)
    announcer.start()
    t_start = time.perf_counter()
    bar = tqdm(
        total=run.n,
        desc=f"{run.name} ({pace})",
        unit="sample",
        disable=None if progress else True,
        leave=False,
        mininterval=0.25,
    )
    try:
        if pace.lockstep:
            sender.send_lockstep(stop, retries, bar, give_up_s=wait_s)
        else:
            sender.send_paced(pace, stop, bar)
        if stop.is_set():
            log.warning("stopped after %d of %d samples", sender.sent, run.n)
    finally:
        bar.close()
        sender.stats.wall_s = time.perf_counter() - t_start
        # let the last answer arrive before announcing the end
        sender.wait_last(max(lockstep_timeout_s, 4 * run.sample_period_s))
        announcer.stop()  # before the end: a start after it would open the run again
        control("end", 1, samples=sender.sent)  # fewer than announced: stopped early
    stats = sender.stats
    stats.answered = int(np.isfinite(sender.arrival_s).sum())
    result = stats.as_dict((sender.arrival_s - sender.sent_s) * 1e6)
    result.update(
        run_id=run_id, dataset=wire_name(run.name), pace=str(pace), transport=transport.name
    )
    if pace.lockstep:
        timer = sender.timer
        result["resend_timeout_ms"] = 1e3 * timer.timeout()
        result["srtt_us"] = None if timer.srtt_s is None else 1e6 * timer.srtt_s
    return result


def configure(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--data",
        type=existing_file,
        metavar="CSV",
        help="replay a dataset CSV (soc-hil datasets) or a measured file (LG HG2 or generic "
        "measured CSV) at its own level, honouring its time stamps",
    )
    src.add_argument(
        "--cycle",
        metavar="NAME",
        help="simulate the pack live over a drive cycle (udds, hwfet, us06, wltc_3a, wltc_3b)",
    )
    parser.add_argument(
        "--strategy",
        choices=("cd", "cs"),
        default=None,
        help="--cycle energy management: charge-depleting or charge-sustaining (default cs)",
    )
    parser.add_argument(
        "--soc0",
        type=fraction,
        default=None,
        metavar="X",
        help="--cycle: true initial SOC of the pack (default: the strategy's)",
    )
    parser.add_argument(
        "--seed", type=int_at_least(0), default=None, help="--cycle: sensor-error seed (default 0)"
    )
    parser.add_argument(
        "--pace",
        type=pace,
        default=Pace.parse("realtime"),
        help="realtime (default, 10 Hz) | Nx (e.g. 20x) | lockstep",
    )
    parser.add_argument(
        "--initial-soc",
        type=fraction,
        default=None,
        metavar="X",
        help="stored SOC announced to the estimator (default: the true initial SOC of the run)",
    )
    parser.add_argument(
        "--limit",
        type=int_at_least(2),
        default=None,
        metavar="N",
        help="send only the first N samples",
    )
    parser.add_argument("--run-id", default=None, help="run identifier (default: random)")
    parser.add_argument(
        "--lockstep-timeout-s",
        type=positive_float,
        default=1.0,
        metavar="S",
        help="lockstep: the resend timeout before a round trip is measured, and its ceiling "
        "(default 1.0); it adapts to the round trip in between",
    )
    parser.add_argument(
        "--retries",
        type=int_at_least(0),
        default=20,
        metavar="N",
        help="lockstep: resends of a measurement before it counts as lost",
    )
    parser.add_argument(
        "--wait-s",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="how long to wait for the estimator and evaluator to subscribe (default 30)",
    )
    parser.add_argument(
        "--stats-json",
        default=None,
        metavar="PATH",
        help="write the plant's statistics (round trips, rate) as JSON",
    )
    parser.add_argument(
        "--without-evaluator",
        action="store_true",
        help="do not wait for an evaluator to subscribe (benchmarks)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)
    add_data_args(parser)
    add_low_latency_arg(parser)
    add_transport_args(parser)


def check_source_flags(args: argparse.Namespace) -> None:
    """``UserError`` naming a flag that the source (--data or --cycle) does not use."""
    unused: list[str] = []
    if args.data:
        src = "--data"
        why = "it applies to --cycle only (a data file brings its own SOC and sensor errors)"
        if args.strategy is not None:
            unused.append(f"--strategy {args.strategy}")
        if args.soc0 is not None:
            unused.append(f"--soc0 {args.soc0:g}")
        if args.seed is not None:
            unused.append(f"--seed {args.seed}")
    else:
        src = "--cycle"
        why = "it applies to --data only (--cycle simulates the pack, with --seed's sensor errors)"
        if args.current_sign is not None:
            unused.append(f"--current-sign {args.current_sign}")
        if args.scale_to is not None:
            unused.append(f"--scale-to {args.scale_to}")
        if getattr(args, "_given_cell_capacity_Ah", None):
            unused.append(f"--cell-capacity-Ah {args.cell_capacity_Ah:g}")
        if args.current_offset_A != 0.0:
            unused.append(f"--current-offset-A {args.current_offset_A:g}")
        if args.current_gain != 1.0:
            unused.append(f"--current-gain {args.current_gain:g}")
    if unused:
        raise UserError(f"{unused[0]} does not go with {src}: {why}")


def _run_from_args(args: argparse.Namespace) -> Dataset:
    check_source_flags(args)
    if args.data:
        return read_data(args, "soc-hil plant").head(args.limit)
    from nodes.plant.cycles import CYCLE_NAMES
    from nodes.plant.live import run_from_cycle

    if args.cycle not in CYCLE_NAMES:
        raise UserError(f"bad --cycle {args.cycle!r}: known cycles are {', '.join(CYCLE_NAMES)}")
    return run_from_cycle(
        args.cycle,
        args.strategy or "cs",
        soc0=args.soc0,
        seed=0 if args.seed is None else args.seed,
        limit=args.limit,
    )


def run(args: argparse.Namespace) -> int:
    if args.stats_json:  # before the run, which may take hours
        check_output_file(args.stats_json, f"bad --stats-json {args.stats_json!r}")
    plant_run = _run_from_args(args)
    stop = StopFlag().install()
    with CpuLatencyQos(args.low_latency), open_transport(args, role="plant") as transport:
        write_ready_file(args.ready_file)
        try:
            stats = publish_run(
                transport,
                plant_run,
                pace=args.pace,
                initial_soc=args.initial_soc,
                run_id=args.run_id,
                lockstep_timeout_s=args.lockstep_timeout_s,
                retries=args.retries,
                wait_s=args.wait_s,
                stop=stop,
                progress=not args.no_progress,
                expect_evaluator=not args.without_evaluator,
            )
        except Stopped as exc:
            log.warning("%s", exc)
            return 130
        stats["streams"] = transport.stats()  # per stream: received, rejected, ...
    log.info("plant done: %s", json.dumps(stats))
    if args.stats_json:
        try:
            Path(args.stats_json).write_text(json.dumps(stats, indent=2) + "\n")
        except OSError as exc:  # the folder went away during the run: the stats are logged above
            raise UserError(f"bad --stats-json {args.stats_json!r}: {exc.strerror}") from None
    return 0
