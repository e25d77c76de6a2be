"""The evaluator peer: joins estimates to references by ``seq``, scores them, records the run.

Subscribes to a rig's ``run``, ``reference``, ``measurement`` and ``estimate`` streams. For every
run (framed by the plant's ``run`` start/end messages) it

- joins each HIL estimate to the reference of the same ``seq`` and counts what was received,
  lost, duplicated and late (latency = estimate arrival - reference arrival on this host's clock,
  so no clock sync between hosts is needed, and 0 when the estimate was read first; late =
  latency over one sample period);
- runs the same estimator offline over the measurements it received ("simulation") and checks
  whether every HIL estimate equals it bit for bit;
- writes a rerun recording (``<layout>_<dataset>.rrd``) live, in batches, and appends a "sim" and
  a "hil" row to ``summary.json``;
- with --mf4, also writes the finished recording as ``<layout>_<dataset>.mf4`` (ASAM MDF4, as
  ``soc-hil export`` does) beside it.

It ends after --runs runs (default: when the plant announces the end of one), or on
Ctrl-C/SIGTERM, finishing the recordings and the summary with everything it has. A run whose
plant is gone (its liveliness token gone for 5 s over Zenoh; silence for 5 s, or 10 sample
periods, over UDP) is closed as aborted with what it has (``aborted``/``abort_reason`` in
summary.json).

An evaluator started (or restarted) while a run is in progress joins it at the plant's next
announcement (every second) and scores what it sees from then on: the samples before count as
lost. summary.json is replaced atomically after every run. The recordings are written by a
process of their own, which outlives a kill -9 of the evaluator and finishes each file (footer
included) from what it had received (docs/faults.md).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codec.messages import Decoder, Estimate, Measurement, Reference, RunControl
from nodes import paths
from nodes.argtypes import int_at_least
from nodes.errors import UserError
from nodes.estimator import ESTIMATOR_SPECS, make_estimator, run_offline
from nodes.estimator.base import start_soc
from nodes.evaluator.summary import SummaryRow, load_summary, write_summary
from nodes.metrics import soc_metrics
from nodes.runtime import (
    PLANT_GONE_GRACE_S,
    CpuLatencyQos,
    StopFlag,
    add_low_latency_arg,
    fixed_malloc_threshold,
    percentiles,
    plant_silent_s,
    write_ready_file,
)
from nodes.transport import Transport, add_transport_args, open_transport

log = logging.getLogger(__name__)

#: how long after a run's end message estimates still count (they travel another path)
END_GRACE_S = 2.0
#: samples are recorded once their reference is this old (time for the estimate to arrive)
RECORD_LAG_S = 0.3
#: how long, and how many, samples that arrive before their run's start are held for it
EARLY_S = 2.0
EARLY_MAX = 4096


class ModelResolver:
    """Maps an estimate's ``model`` id to the estimator spec and level to rerun offline (coulomb
    and ekf have one id per level, a NARX artifact one in all)."""

    def __init__(self, specs: list[str], *, skip_missing: bool = False) -> None:
        self._by_id: dict[str, tuple[str, str]] = {}
        self._names: dict[str, str] = {}
        for spec in specs:
            for level in ("pack", "cell"):
                try:
                    est = make_estimator(spec, level=level)
                except FileNotFoundError as exc:
                    if not skip_missing:
                        raise
                    log.warning("no simulation for %s: %s", spec, exc)
                    break
                self._by_id.setdefault(est.model_id, (spec, getattr(est, "level", "pack")))
                self._names[est.model_id] = est.name

    def spec(self, model_id: str) -> tuple[str, str] | None:
        """(spec, level) of ``model_id``, None when unknown."""
        return self._by_id.get(model_id)

    def items(self) -> list[tuple[str, tuple[str, str]]]:
        """Every known (model id, (spec, level))."""
        return list(self._by_id.items())

    def name(self, model_id: str) -> str:
        return self._names.get(model_id, model_id.split(":", 1)[0])


@dataclass
class RunState:
    """Everything received for one run; arrays indexed by ``seq`` (NaN = not received)."""

    run_id: str
    dataset: str
    samples: int
    sample_period_s: float
    initial_soc: float
    started_s: float
    ended_s: float | None = None
    model_id: str | None = None
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    duplicates: int = 0
    out_of_range: int = 0
    recorded: int = 0  # samples [0, recorded) are in the recording
    recorder: object | None = None
    level: str = "pack"
    #: why the run was closed without its end message (None: it ended normally)
    aborted: str | None = None
    last_seen_s: float = 0.0  # monotonic time of the run's last plant message

    def __post_init__(self) -> None:
        for name in (
            "ref_soc",
            "ref_current_true_A",
            "ref_arrival_s",
            "time_s",
            "current_A",
            "voltage_V",
            "temperature_C",
            "est_soc",
            "est_arrival_s",
            "compute_us",
        ):
            self.arrays[name] = np.full(self.samples, np.nan)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def cut(self, samples: int, reason: str) -> None:
        """The run ends at `samples` (its later seqs were never sent or never came): aborted,
        scored on those."""
        self.aborted = reason
        log.warning("run %s aborted: %s", self.run_id, reason)
        self.samples = samples
        self.arrays = {k: a[:samples] for k, a in self.arrays.items()}


class Collector:
    """Pure bookkeeping of the evaluator (no network): decoded messages in, runs out.

    Samples carry no run id, and a run's first estimates (plant → estimator → evaluator) can be
    handled before its ``start`` (plant → evaluator, another link), most of all while the
    evaluator is busy finishing the previous run. A sample with no open run to go to, or one
    the ended current run already has, is held for up to :data:`EARLY_S` and given to the run
    that starts next; only then is it counted as an orphan.
    """

    def __init__(self) -> None:
        self._decoders = {
            cls: Decoder(cls) for cls in (Reference, Measurement, Estimate, RunControl)
        }
        self._lock = threading.Lock()
        self.current: RunState | None = None
        self.finished: list[RunState] = []
        self.orphans = 0  # samples that arrived outside any run
        self._early: collections.deque = collections.deque(maxlen=EARLY_MAX)
        # runs already closed: a late repeat of their start must not open them again
        self._closed_ids: collections.deque = collections.deque(maxlen=64)
        #: when the plant's liveliness token went (None: it is there, or UDP)
        self.plant_gone_s: float | None = None

    def on_run(self, payload: bytes, now_s: float) -> None:
        msg = self._decoders[RunControl].decode(payload)
        with self._lock:
            cur = self.current
            if msg.event == "start":
                if cur is not None and cur.run_id == msg.run_id:
                    cur.last_seen_s = now_s
                    return
                if msg.run_id in self._closed_ids:
                    return
                if cur is not None:
                    cur.ended_s = cur.ended_s or now_s
                    self.finished.append(cur)
                self.current = RunState(
                    msg.run_id,
                    msg.dataset,
                    msg.samples,
                    msg.sample_period_s,
                    msg.initial_soc,
                    now_s,
                    level=msg.level,
                    last_seen_s=now_s,
                )
                log.info("run %s started: %s, %d samples", msg.run_id, msg.dataset, msg.samples)
                early, self._early = self._early, collections.deque(maxlen=EARLY_MAX)
                for apply, m, t in early:
                    if now_s - t <= EARLY_S and m.seq < msg.samples:
                        apply(self.current, m, t)
                    else:
                        self.orphans += 1
            elif cur is not None and cur.run_id == msg.run_id and cur.ended_s is None:
                cur.ended_s = now_s
                # its plant was stopped: the run is what it sent (0: a client that fills in
                # nothing on an end, the run as announced)
                if 0 < msg.samples < cur.samples:
                    reason = f"its plant stopped after {msg.samples} of {cur.samples} samples"
                    cur.cut(msg.samples, reason)

    def plant_alive(self, alive: bool, now_s: float) -> None:
        """The plant's liveliness token came (True) or went (False)."""
        with self._lock:
            self.plant_gone_s = None if alive else now_s

    def abort(self, reason: str, now_s: float, silent_for_s: float | None = None) -> bool:
        """Close the current run as aborted (its plant is gone); with ``silent_for_s``, only if
        it has been silent that long. True if a run was closed."""
        with self._lock:
            cur = self.current
            if cur is None or cur.ended_s is not None:
                return False
            if silent_for_s is not None and now_s - cur.last_seen_s <= silent_for_s:
                return False
            cur.ended_s, cur.aborted = now_s, reason
            log.warning("run %s aborted: %s", cur.run_id, reason)
            return True

    def _route(self, apply, filled: str, msg, now_s: float) -> None:
        """Apply ``msg`` to the current run, or hold it for the next (see the class doc)."""
        st = self.current
        if st is None or (
            st.ended_s is not None and msg.seq < st.samples and not math.isnan(st[filled][msg.seq])
        ):
            if len(self._early) == self._early.maxlen:
                self.orphans += 1
            self._early.append((apply, msg, now_s))
            return
        if msg.seq >= st.samples:
            st.out_of_range += 1
            return
        if apply is not self._estimate:
            st.last_seen_s = now_s
        apply(st, msg, now_s)

    @staticmethod
    def _reference(st: RunState, msg: Reference, now_s: float) -> None:
        if math.isnan(st["ref_arrival_s"][msg.seq]):
            st["ref_soc"][msg.seq] = msg.soc
            st["ref_current_true_A"][msg.seq] = msg.current_true_A
            st["ref_arrival_s"][msg.seq] = now_s

    @staticmethod
    def _measurement(st: RunState, msg: Measurement, now_s: float) -> None:
        st["time_s"][msg.seq] = msg.time_s
        st["current_A"][msg.seq] = msg.current_A
        st["voltage_V"][msg.seq] = msg.voltage_V
        st["temperature_C"][msg.seq] = msg.temperature_C

    @staticmethod
    def _estimate(st: RunState, msg: Estimate, now_s: float) -> None:
        if not math.isnan(st["est_arrival_s"][msg.seq]):
            st.duplicates += 1
            return
        st.model_id = st.model_id or msg.model
        st["est_soc"][msg.seq] = msg.soc
        st["est_arrival_s"][msg.seq] = now_s
        st["compute_us"][msg.seq] = msg.compute_us

    def on_reference(self, payload: bytes, now_s: float) -> None:
        msg = self._decoders[Reference].decode(payload)
        with self._lock:
            self._route(self._reference, "ref_arrival_s", msg, now_s)

    def on_measurement(self, payload: bytes, now_s: float) -> None:
        msg = self._decoders[Measurement].decode(payload)
        with self._lock:
            self._route(self._measurement, "time_s", msg, now_s)

    def on_estimate(self, payload: bytes, now_s: float) -> None:
        msg = self._decoders[Estimate].decode(payload)
        with self._lock:
            self._route(self._estimate, "est_arrival_s", msg, now_s)

    def take_finished(self, now_s: float, stopping: bool) -> list[RunState]:
        """Runs that are complete: ended and every estimate in (or the grace time passed)."""
        with self._lock:
            cur = self.current
            if stopping and cur is not None and cur.ended_s is None:
                # cut short by this evaluator's stop: the run is scored up to what it had
                have = (
                    np.isfinite(cur["ref_arrival_s"])
                    | np.isfinite(cur["time_s"])
                    | np.isfinite(cur["est_soc"])
                )
                seen = np.flatnonzero(have)
                n = int(seen[-1]) + 1 if seen.size else 0
                cur.cut(n, f"the evaluator stopped during the run, at sample {n} of {cur.samples}")
                cur.ended_s = now_s
            if cur is not None and (
                stopping
                or (
                    cur.ended_s is not None
                    and (
                        np.isfinite(cur["est_arrival_s"]).all() or now_s - cur.ended_s > END_GRACE_S
                    )
                )
            ):
                self.finished.append(cur)
                self.current = None
            done, self.finished = self.finished, []
            self._closed_ids.extend(st.run_id for st in done)
            return done

    def recordable(self, st: RunState, now_s: float) -> slice:
        """The samples of `st` to record now: references older than the lag."""
        with self._lock:
            arrival = st["ref_arrival_s"][st.recorded :]
            fresh = ~(arrival <= now_s - RECORD_LAG_S)  # NaN (not arrived) counts as fresh
            upto = st.recorded + (int(np.argmax(fresh)) if fresh.any() else arrival.size)
            return slice(st.recorded, upto)


def latency_of(est_arrival_s: np.ndarray, ref_arrival_s: np.ndarray) -> np.ndarray:
    """Latency [ms] per sample: estimate arrival − reference arrival, at least 0 (NaN if either
    is missing). A negative difference only means that both were waiting when the evaluator
    read them and it read the estimate first (the UDP receiver serves lockstep answers first):
    the latency was below what it can resolve.
    """
    with np.errstate(invalid="ignore"):
        return np.maximum((est_arrival_s - ref_arrival_s) * 1e3, 0.0)


def score_run(
    st: RunState, resolver: ModelResolver, transport: str
) -> tuple[list[SummaryRow], np.ndarray | None]:
    """The summary rows ("sim" and "hil") of a finished run, and the simulated SOC per seq."""
    layout = resolver.name(st.model_id) if st.model_id else "unknown"
    have_ref = np.isfinite(st["ref_soc"])
    have_meas = np.isfinite(st["time_s"])
    have_est = np.isfinite(st["est_soc"]) & have_ref
    received = int(np.isfinite(st["est_soc"]).sum())
    latency_ms = latency_of(st["est_arrival_s"], st["ref_arrival_s"])
    rows: list[SummaryRow] = []
    sim = None
    spec = resolver.spec(st.model_id) if st.model_id else None
    if spec is not None and have_meas.sum() >= 2:
        idx = np.flatnonzero(have_meas)
        sim = np.full(st.samples, np.nan)
        sim[idx] = run_offline(
            make_estimator(*spec),
            st["current_A"][idx],
            st["voltage_V"][idx],
            st["temperature_C"][idx],
            st["time_s"][idx],
            start_soc(st.initial_soc),  # as the estimator starts it
        )
        ok = have_ref & np.isfinite(sim)
        rows.append(
            SummaryRow(
                layout,
                st.dataset,
                "sim",
                received=int(ok.sum()),
                lost=0,
                duplicates=0,
                late=0,
                level=st.level,
            ).with_metrics(soc_metrics(st["ref_soc"][ok], sim[ok]))
        )
    elif st.model_id:
        log.warning(
            "run %s: model %s is not known here: no simulation (pass --model)",
            st.run_id,
            st.model_id,
        )
    identical = max_diff = None
    if sim is not None and received:
        both = np.isfinite(st["est_soc"])
        identical = bool(received == st.samples and np.array_equal(st["est_soc"][both], sim[both]))
        max_diff = float(np.max(np.abs(st["est_soc"][both] - sim[both])))
    hil = SummaryRow(
        layout,
        st.dataset,
        "hil",
        transport=transport,
        samples=0,
        received=received,
        lost=st.samples - received,
        duplicates=st.duplicates,
        late=int((latency_ms > st.sample_period_s * 1e3).sum()),
        latency_ms=percentiles(latency_ms),
        identical_to_sim=identical,
        run_id=st.run_id,
        model=st.model_id,
        compute_us_p50=percentiles(st["compute_us"])["p50"],
        max_abs_diff_to_sim=max_diff,
        level=st.level,
    )
    if have_est.any():
        hil = hil.with_metrics(soc_metrics(st["ref_soc"][have_est], st["est_soc"][have_est]))
    rows.append(hil)
    return rows, sim


#: samples of the synthetic run each model is scored on when an evaluator starts
WARM_UP_SAMPLES = 100


def warm_up(resolver: ModelResolver) -> None:
    """Score a short synthetic run with every model of `resolver`, results discarded.

    What the first scoring loads (modules, caches, the allocator's first high-water mark; about
    6 MB, measured) is then loaded at start-up, not at the end of the first run, and a model
    whose offline simulation fails, fails here, before any run.
    """
    n = WARM_UP_SAMPLES
    for model_id, (_spec, level) in resolver.items():
        st = RunState("warm-up", "warm-up", n, 0.1, 0.6, 0.0, model_id=model_id, level=level)
        cells = 1 if level == "cell" else 14
        st["time_s"][:] = np.arange(n) * 0.1
        st["current_A"][:] = np.linspace(-10.0, 10.0, n)
        st["voltage_V"][:] = 3.7 * cells
        st["temperature_C"][:] = 25.0
        st["ref_soc"][:] = 0.6
        st["est_soc"][:] = 0.6
        st["ref_arrival_s"][:] = st["time_s"]
        st["est_arrival_s"][:] = st["time_s"] + 1e-3
        st["compute_us"][:] = 1.0
        score_run(st, resolver, "warm-up")


class Evaluator:
    """The evaluator's main loop: records live, scores finished runs, writes summary.json."""

    def __init__(
        self,
        out_dir: Path,
        resolver: ModelResolver,
        transport_name: str,
        *,
        record: bool = True,
        rerun_connect: str | None = None,
        mf4: bool = False,
    ) -> None:
        if mf4 and not record:
            raise ValueError("mf4 export needs the recording (record=True)")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.collector = Collector()
        self.resolver = resolver
        self.transport_name = transport_name
        self.record = record
        self.rerun_connect = rerun_connect
        self.mf4 = mf4
        self.runs: list[SummaryRow] = []
        self.info: dict = {}
        self.runs_done = 0
        self._rrd_paths: set[Path] = set()  # the recordings this session has begun
        self._load_existing()

    def _load_existing(self) -> None:
        try:  # another evaluator session of the same run folder: append
            self.info, self.runs = load_summary(self.out_dir)
        except ValueError as exc:
            log.warning("%s: starting a new summary", exc)

    def _recorder(self, st: RunState):
        if st.recorder is None and self.record and st.model_id:
            from nodes.evaluator.recorder import RecorderProcess, new_rrd_path

            layout = self.resolver.name(st.model_id)
            # an earlier run of the same layout x dataset in this folder keeps its recording
            path = new_rrd_path(self.out_dir, layout, st.dataset, self._rrd_paths)
            self._rrd_paths.add(path)
            # each recording in a process of its own: what rerun keeps per closed recording
            # would otherwise add up, run after run, in a long-lived evaluator
            st.recorder = RecorderProcess(
                path,
                layout=layout,
                dataset=st.dataset,
                run_id=st.run_id,
                connect_url=self.rerun_connect,
                level=st.level,
                # a live recording may run for hours: rerun's in-memory footer index would grow
                footer_at_close=True,
            )
        return st.recorder

    def record_pending(self, st: RunState, now_s: float, everything: bool = False) -> None:
        sl = slice(st.recorded, st.samples) if everything else self.collector.recordable(st, now_s)
        if sl.stop <= sl.start or self._recorder(st) is None:
            return
        seq = np.arange(sl.start, sl.stop)
        have = np.isfinite(st["ref_soc"][sl]) & np.isfinite(st["time_s"][sl])
        latency_ms = latency_of(st["est_arrival_s"][sl], st["ref_arrival_s"][sl])
        st.recorder.log_batch(
            seq=seq[have],
            time_s=st["time_s"][sl][have],
            soc_ref=st["ref_soc"][sl][have],
            current_A=st["current_A"][sl][have],
            voltage_V=st["voltage_V"][sl][have],
            temperature_C=st["temperature_C"][sl][have],
            soc_hil=st["est_soc"][sl][have],
            latency_ms=latency_ms[have],
        )
        st.recorded = sl.stop

    def finish(self, st: RunState) -> None:
        self.record_pending(st, time.monotonic(), everything=True)
        rows, sim = score_run(st, self.resolver, self.transport_name)
        if st.aborted:
            rows = [dataclasses.replace(r, aborted=True, abort_reason=st.aborted) for r in rows]
        if st.recorder is not None:
            if sim is not None:
                ok = np.isfinite(sim) & np.isfinite(st["time_s"])
                st.recorder.log_sim(
                    seq=np.flatnonzero(ok), time_s=st["time_s"][ok], soc_sim=sim[ok]
                )
            st.recorder.close(hold=self.mf4)
        self.runs.extend(rows)
        self.runs_done += 1
        self.write_summary()
        if self.mf4 and st.recorder is not None:
            self.export_mf4(st.recorder)
        hil = rows[-1]
        log.info(
            "run %s scored: %s %s mape=%s received=%d lost=%d",
            st.run_id,
            hil.layout,
            hil.dataset,
            hil.mape,
            hil.received,
            hil.lost,
        )

    def write_summary(self) -> Path:
        return write_summary(self.out_dir, self.runs, self.info)

    def export_mf4(self, recorder) -> None:
        """Write the closed recording as MDF4 beside it, in its recording process (a failure
        is logged: the recording and the summary are already complete, and other runs still
        finish)."""
        try:
            for path in recorder.export("mf4", info=self.info, rows=self.runs):
                log.info("MDF4 written: %s", path)
        except RuntimeError as exc:
            log.error("no MDF4 of %s: %s", recorder.path, exc)

    def poll(self, stopping: bool = False) -> None:
        now = time.monotonic()
        cur = self.collector.current
        if cur is not None and not stopping:
            gone = self.collector.plant_gone_s
            if gone is not None:
                # a grace time: a plant that ends normally drops its token right after the end,
                # and a router restart drops every token for a moment. While the token is gone,
                # the run's fate is the token's: silence (a plant killed stops both at once)
                # would otherwise win or lose a race against it
                if now - gone > PLANT_GONE_GRACE_S:
                    self.collector.abort("its plant left (liveliness token gone)", now)
            else:
                self.collector.abort(
                    f"its plant fell silent for {plant_silent_s(cur.sample_period_s):g} s",
                    now,
                    silent_for_s=plant_silent_s(cur.sample_period_s),
                )
            self.record_pending(cur, now)
        for st in self.collector.take_finished(now, stopping):
            self.finish(st)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="run folder for summary.json and recordings (default: ./recordings/<date-time>)",
    )
    parser.add_argument(
        "--runs",
        type=int_at_least(0),
        default=1,
        metavar="N",
        help="exit after N runs have ended (default 1; 0: until Ctrl-C/SIGTERM)",
    )
    parser.add_argument(
        "--model",
        action="append",
        default=None,
        metavar="SPEC",
        help="estimator to rerun offline for runs that use it (repeatable; "
        "default: the shipped layouts, coulomb and ekf)",
    )
    parser.add_argument("--no-record", action="store_true", help="no rerun recordings")
    parser.add_argument(
        "--mf4",
        action="store_true",
        help="also write each finished recording as <layout>_<dataset>.mf4 (MDF4, needs "
        "asammdf), on Ctrl-C/SIGTERM too",
    )
    parser.add_argument(
        "--rerun-connect",
        default=None,
        metavar="URL",
        help="also stream the recordings live to a rerun viewer, e.g. "
        "rerun+http://127.0.0.1:9876/proxy (start one with `rerun`)",
    )
    parser.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)
    add_low_latency_arg(parser)
    add_transport_args(parser)


def serve(
    transport: Transport,
    ev: Evaluator,
    stop: StopFlag,
    runs: int = 0,
    ready_file: str | None = None,
) -> None:
    """Subscribe, record and score until `stop` is set or `runs` runs are scored; then finish
    every open run and write the summary."""
    c = ev.collector
    # Estimates first: once the plant sees the reference subscription (what it waits for), the
    # estimate subscription has already been announced to the estimator too.
    for stream, handler in (
        ("estimate", c.on_estimate),
        ("measurement", c.on_measurement),
        ("reference", c.on_reference),
        ("run", c.on_run),
    ):
        transport.subscribe(stream, lambda p, h=handler: h(p, time.monotonic()))

    def on_alive(role: str, alive: bool) -> None:
        if role == "plant":
            c.plant_alive(alive, time.monotonic())

    transport.watch_alive(on_alive)
    transport.declare_alive("evaluator")
    write_ready_file(ready_file)
    log.info("evaluator on rig %s over %s, writing %s", transport.rig, transport.name, ev.out_dir)
    try:
        while not (runs and ev.runs_done >= runs):
            if stop.wait(0.2):
                log.warning(
                    "%s: finishing the recordings and the summary", stop.signal_name or "stop"
                )
                break
            ev.poll()
    finally:
        ev.poll(stopping=True)
        ev.write_summary()
        stats = json.dumps(transport.stats())
        log.info("evaluator done: %d runs; transport %s", ev.runs_done, stats)


def run(args: argparse.Namespace) -> int:
    try:
        resolver = (
            ModelResolver(args.model)
            if args.model
            else ModelResolver(list(ESTIMATOR_SPECS), skip_missing=True)
        )
    except (ValueError, FileNotFoundError) as exc:  # unknown name, bad or missing artifact
        raise UserError(f"bad --model: {exc}") from None
    fixed_malloc_threshold()  # scoring's large temporaries go back to the OS after each run
    warm_up(resolver)
    if args.mf4:
        from nodes.evaluator.export import check_format

        if args.no_record:
            raise UserError("--mf4 exports the rerun recordings: it cannot go with --no-record")
        check_format("mf4")
    out_dir = Path(args.out) if args.out else paths.new_run_dir()
    stop = StopFlag().install()
    with CpuLatencyQos(args.low_latency), open_transport(args, role="evaluator") as transport:
        ev = Evaluator(
            out_dir,
            resolver,
            transport.name,
            record=not args.no_record,
            rerun_connect=args.rerun_connect,
            mf4=args.mf4,
        )
        serve(transport, ev, stop, args.runs, args.ready_file)
    print(out_dir)
    return 0
