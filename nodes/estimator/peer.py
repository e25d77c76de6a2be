"""The estimator peer: answers every measurement of a rig with a SOC estimate.

Subscribes to ``soc-hil/<rig>/plant/run`` and ``.../plant/measurement``, publishes
``.../estimator/estimate`` (one estimate per measurement, same ``seq``). State is kept per rig and
reset at each run start, from the run's announced ``initial_soc`` (the BMS's stored SOC) or from
``--initial-soc``. A repeated measurement (same ``seq`` as the last one, e.g. a lockstep resend over
UDP) is answered again from cache without touching the state; an older one is dropped. A malformed
or non-finite measurement is counted, logged (rate-limited) and skipped.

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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from codec.messages import SOC_ESTIMATE_RANGE, Decoder, Estimate, Measurement, RunControl, encode
from nodes.argtypes import fraction, int_at_least
from nodes.errors import UserError
from nodes.estimator import Estimator, make_estimator
from nodes.estimator.base import check_initial_soc
from nodes.runtime import CpuLatencyQos, StopFlag, add_low_latency_arg, write_ready_file
from nodes.transport import Transport, add_transport_args, open_transport

log = logging.getLogger(__name__)


@dataclass
class RigState:
    """Everything the estimator keeps for one rig (one pack)."""

    estimator: Estimator
    run_id: str | None = None
    sample_period_s: float = 0.1
    last_seq: int | None = None
    last_time_s: float | None = None
    last_reply: bytes | None = None
    answered: int = 0
    resent: int = 0
    stale: int = 0
    before_start: int = 0
    clipped: int = 0
    refused: int = 0
    refused_run_id: str | None = None


class EstimatorService:
    """Pure message handling of the estimator peer: bytes in, bytes out (no sockets)."""

    def __init__(
        self,
        model_spec: str,
        initial_soc_override: float | None = None,
        *,
        make: Callable[[str], Estimator] = make_estimator,
    ) -> None:
        """``make(spec, level)`` builds one rig's estimator (tests inject wrappers)."""
        self._model_spec = model_spec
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

    def _at_level(self, rig: str, state: RigState, msg: RunControl) -> bool:
        """Make the rig's estimator one of the run's level; False (run refused) if none is."""
        if getattr(state.estimator, "level", "pack") != msg.level:
            est = self._make(self._model_spec, level=msg.level)
            if getattr(est, "level", "pack") == msg.level:
                state.estimator = est
        level = getattr(state.estimator, "level", "pack")
        if level == msg.level:
            return True
        if state.refused_run_id != msg.run_id:
            state.refused += 1
            state.refused_run_id = msg.run_id
            log.error(
                "rig %s: run %s refused: its data is %s-level and model %s is %s-level "
                "(start the plant with --scale-to %s, or serve a %s-level model)",
                rig,
                msg.run_id,
                msg.level,
                state.estimator.model_id,
                level,
                level,
                msg.level,
            )
        return False

    def on_run(self, rig: str, payload: bytes) -> None:
        msg = self._run_decoder.decode(payload)
        with self._lock:
            state = self._rig(rig)
            if msg.event == "start":
                if msg.run_id == state.run_id:
                    return  # a repeated announcement
                if not self._at_level(rig, state, msg):
                    state.run_id = None
                    return
                soc0 = self._override if self._override is not None else msg.initial_soc
                state.estimator.reset(check_initial_soc(soc0))
                state.run_id, state.sample_period_s = msg.run_id, msg.sample_period_s
                state.last_seq = state.last_time_s = state.last_reply = None
                log.info(
                    "rig %s: run %s started (%s, initial SOC %.4f)",
                    rig,
                    msg.run_id,
                    msg.dataset,
                    soc0,
                )
            elif msg.event == "end" and msg.run_id == state.run_id:
                state.run_id = None
                self.runs_ended += 1
                log.info("rig %s: run %s ended after %d estimates", rig, msg.run_id, state.answered)

    def on_measurement(self, rig: str, payload: bytes) -> bytes | None:
        """The encoded estimate answering `payload`, or None when there is nothing to answer."""
        msg = self._measurement_decoder.decode(payload)
        with self._lock:
            state = self._rig(rig)
            if state.run_id is None:
                state.before_start += 1
                return None
            if state.last_seq is not None:
                if msg.seq == state.last_seq:
                    state.resent += 1
                    return state.last_reply
                if msg.seq < state.last_seq:
                    state.stale += 1
                    return None
            dt_s = (
                state.sample_period_s
                if state.last_time_s is None
                else msg.time_s - state.last_time_s
            )
            t0 = time.perf_counter_ns()
            soc = state.estimator.step(msg.current_A, msg.voltage_V, msg.temperature_C, dt_s)
            compute_us = (time.perf_counter_ns() - t0) / 1000.0
            if not math.isfinite(soc):
                raise ValueError(f"estimator produced a non-finite SOC {soc!r} at seq {msg.seq}")
            lo, hi = SOC_ESTIMATE_RANGE
            if not lo <= soc <= hi:  # a diverged estimate must still reach the evaluator
                state.clipped += 1
                soc = min(max(soc, lo), hi)
            reply = encode(
                Estimate(
                    seq=msg.seq,
                    time_s=msg.time_s,
                    soc=soc,
                    model=state.estimator.model_id,
                    compute_us=compute_us,
                )
            )
            state.last_seq, state.last_time_s, state.last_reply = msg.seq, msg.time_s, reply
            state.answered += 1
            return reply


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
    parser.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)
    add_low_latency_arg(parser)
    add_transport_args(parser)


def serve(
    transport: Transport,
    service: EstimatorService,
    stop: StopFlag,
    runs: int = 0,
    ready_file: str | None = None,
) -> None:
    """Subscribe and answer until `stop` is set (or `runs` runs have ended)."""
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

    transport.subscribe("run", on_run)
    transport.subscribe("measurement", on_measurement)
    transport.declare_alive("estimator")
    write_ready_file(ready_file)
    while not stop.wait(0.5):
        pass


def run(args: argparse.Namespace) -> int:
    try:
        service = EstimatorService(args.model, args.initial_soc)
    except (ValueError, FileNotFoundError) as exc:  # unknown name, bad or missing artifact
        raise UserError(f"bad --model {args.model!r}: {exc}") from None
    stop = StopFlag().install()
    with CpuLatencyQos(args.low_latency), open_transport(args, role="estimator") as transport:
        log.info("estimator %s on rig %s over %s", service.model_id, transport.rig, transport.name)
        serve(transport, service, stop, args.runs, args.ready_file)
        stats = {
            rig: {
                "answered": s.answered,
                "resent": s.resent,
                "stale": s.stale,
                "before_start": s.before_start,
                "clipped": s.clipped,
                "refused_runs": s.refused,
            }
            for rig, s in service.rigs.items()
        }
        log.info(
            "estimator done: %s transport %s", json.dumps(stats), json.dumps(transport.stats())
        )
    return 0
