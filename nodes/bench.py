"""Benchmark the rig between real processes on this machine.

``soc-hil bench [rig]`` (the default) prints one JSON object. For Zenoh and UDP: the plant ->
estimator -> plant round trip at real-time pacing (10 Hz, as in the paper's HIL), and lossless
lockstep throughput over a whole dataset. Then the cost of recording: the same lockstep run with
an evaluator that records and one that does not. Targets (this 2-core machine): Zenoh round trip
p50 <= 150 us, UDP p50 <= 50 us, lockstep >= 5,000 samples/s over Zenoh, recording slows
lockstep by <= 10 %.

``soc-hil bench soak --minutes M`` runs the three peers in real time (plant --pace realtime,
10 Hz, live over a drive cycle, runs back to back) for M minutes and prints one JSON line every
--interval-s seconds with each peer's RSS [MB] and open file descriptors, then a summary line.
Target: no peer's RSS grows by more than 5 MB after its first minute. Ctrl-C/SIGTERM ends it
early, with the summary.

Examples:
  soc-hil bench
  soc-hil bench --realtime-samples 300 --model layout1
  soc-hil bench soak --minutes 60 > soak.jsonl
  soc-hil bench soak --minutes 0.5 --transport udp --interval-s 5
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import signal
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nodes import paths
from nodes.argtypes import int_at_least, positive_float
from nodes.demo import ensure_datasets
from nodes.errors import UserError
from nodes.launcher import LocalRig, Peer
from nodes.runtime import CpuLatencyQos, StopFlag
from nodes.transport import free_udp_port_base

log = logging.getLogger(__name__)


def _echo_server(port: int, ready, stop) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        sock.settimeout(0.2)
        ready.set()
        while not stop.is_set():
            try:
                data, addr = sock.recvfrom(2048)
            except TimeoutError:
                continue
            sock.sendto(data, addr)


def raw_udp_baseline(samples: int, period_s: float) -> dict:
    """Round trip [us] of a bare Python UDP ping-pong between two processes (111-byte payload,
    blocking sockets), one datagram every `period_s`: the floor any peer here starts from."""
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    port = free_udp_port_base()
    proc = ctx.Process(target=_echo_server, args=(port, ready, stop), daemon=True)
    proc.start()
    rtt = []
    try:
        if not ready.wait(30):
            raise UserError("raw UDP echo process did not start")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.connect(("127.0.0.1", port))
            sock.settimeout(1.0)
            payload = bytes(111)
            t_next = time.perf_counter()
            for _ in range(samples):
                t0 = time.perf_counter()
                sock.send(payload)
                sock.recv(2048)
                rtt.append((time.perf_counter() - t0) * 1e6)
                t_next += period_s
                delay = t_next - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
    finally:
        stop.set()
        proc.join(5)
    r = np.asarray(rtt)
    return {
        "p50": float(np.percentile(r, 50)),
        "p99": float(np.percentile(r, 99)),
        "samples": int(r.size),
        "period_s": period_s,
    }


TARGETS = {
    "zenoh_rtt_p50_us": 150.0,
    "udp_rtt_p50_us": 50.0,
    "zenoh_lockstep_per_s": 5000.0,
    "recording_slowdown": 0.10,
}


LOW_LATENCY: list[str] = []  # ["--low-latency"] when asked for: passed to every peer


def _plant(rig: LocalRig, data: Path, pace: str, logs: Path, *extra: str) -> dict:
    stats = logs / f"plant-{rig.transport}-{pace}-{len(list(logs.glob('plant-*.json')))}.json"
    plant = Peer(
        "plant",
        [
            "--data",
            str(data),
            "--pace",
            pace,
            "--no-progress",
            "--stats-json",
            str(stats),
            *extra,
            *LOW_LATENCY,
            *rig.args("plant"),
        ],
        log_dir=logs,
    )
    if plant.wait(timeout_s=600) != 0:
        raise UserError(f"plant failed; see {plant.log_path}:\n{plant.tail()}")
    return json.loads(stats.read_text())


def measure_link(transport: str, model: str, data: Path, realtime_samples: int, logs: Path) -> dict:
    """Round trip at 10 Hz and lockstep throughput, plant and estimator only."""
    rig = LocalRig(transport, rig=f"bench-{transport}")
    estimator = Peer(
        "estimator", ["--model", model, *LOW_LATENCY, *rig.args("estimator")], log_dir=logs
    )
    try:
        estimator.wait_ready()
        rt = _plant(
            rig, data, "realtime", logs, "--without-evaluator", "--limit", str(realtime_samples)
        )
        ls = _plant(rig, data, "lockstep", logs, "--without-evaluator")
    finally:
        estimator.stop()
    return {
        "rtt_us_realtime": rt["rtt_us"],
        "realtime_samples": rt["samples"],
        "realtime_answered": rt["answered"],
        "lockstep_samples": ls["samples"],
        "lockstep_lost": ls["lost"],
        "lockstep_per_s": ls["samples_per_s"],
        "lockstep_rtt_us": ls["rtt_us"],
    }


def measure_recording(model: str, data: Path, logs: Path, repeats: int) -> dict:
    """Lockstep samples/s over Zenoh with the evaluator recording vs not recording."""
    rates: dict[str, list[float]] = {"no_record": [], "record": []}
    for i in range(repeats):
        for mode in ("no_record", "record"):
            rig = LocalRig("zenoh", rig=f"bench-rec-{i}-{mode}")
            out = logs / f"eval-{i}-{mode}"
            evaluator = Peer(
                "evaluator",
                [
                    "--out",
                    str(out),
                    "--runs",
                    "1",
                    "--model",
                    model,
                    *(["--no-record"] if mode == "no_record" else []),
                    *LOW_LATENCY,
                    *rig.args("evaluator"),
                ],
                log_dir=logs,
            )
            estimator = None
            try:
                evaluator.wait_ready()
                estimator = Peer(
                    "estimator",
                    ["--model", model, *LOW_LATENCY, *rig.args("estimator")],
                    log_dir=logs,
                )
                estimator.wait_ready()
                rates[mode].append(_plant(rig, data, "lockstep", logs)["samples_per_s"])
                evaluator.wait(timeout_s=120)
            finally:
                if estimator is not None:
                    estimator.stop()
                evaluator.stop()
    best = {k: max(v) for k, v in rates.items()}
    return {
        "lockstep_per_s": rates,
        "best_per_s": best,
        "slowdown": 1.0 - best["record"] / best["no_record"],
    }


# --- soak: memory and file descriptors over a long real-time run ------------------------------

SOAK_CYCLE = "wltc_3b"
#: target: a peer's RSS grows by at most this much after its first minute, MB
SOAK_GROWTH_TARGET_MB = 5.0
#: a peer's first report at or after this age [s] is the baseline of its growth
SOAK_WARMUP_S = 60.0
#: sample period of the plant's live drive cycles, s (10 Hz)
SOAK_SAMPLE_PERIOD_S = 0.1
#: a run shorter than this many samples is not started at the end of a soak
SOAK_MIN_RUN_SAMPLES = 20
#: how long the last plant run may overrun the soak before it is stopped, s
SOAK_END_GRACE_S = 15.0


def proc_usage(pid: int) -> dict | None:
    """RSS [MB = MiB, VmRSS of /proc/PID/status] and open file descriptors of `pid`, or None
    when the process is gone (or a zombie)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return {"rss_mb": round(int(line.split()[1]) / 1024, 3), "fds": fds}
    return None


@dataclass
class PeerTrace:
    """The reports of one peer process: its age [s], RSS [MB] and open fds at each."""

    role: str
    pid: int
    started_s: float  # time.monotonic() when it was started
    age_s: list[float] = field(default_factory=list)
    rss_mb: list[float] = field(default_factory=list)
    fds: list[int] = field(default_factory=list)

    def add(self, now_s: float) -> dict | None:
        """Read the process now; its report (None when it is gone)."""
        usage = proc_usage(self.pid)
        if usage is None:
            return None
        age = round(now_s - self.started_s, 3)
        self.age_s.append(age)
        self.rss_mb.append(usage["rss_mb"])
        self.fds.append(usage["fds"])
        return {"pid": self.pid, "age_s": age, **usage}

    def summary(self, warmup_s: float = SOAK_WARMUP_S) -> dict:
        """RSS [MB] first, after the first minute (the first report at age >= `warmup_s`), max,
        last; growth after the first minute (last and peak minus the baseline) and its linear
        rate [MB/h]; fds first, after the first minute, last. Growth figures are None when
        the process was not reported after its first minute."""
        out: dict = {"pid": self.pid, "reports": len(self.age_s)}
        if not self.age_s:
            return out
        b = next((i for i, a in enumerate(self.age_s) if a >= warmup_s), None)
        rss, fds = self.rss_mb, self.fds
        out |= {
            "age_s": self.age_s[-1],
            "rss_first_mb": rss[0],
            "rss_1min_mb": None if b is None else rss[b],
            "rss_max_mb": max(rss),
            "rss_last_mb": rss[-1],
            "growth_mb": None if b is None else round(rss[-1] - rss[b], 3),
            "peak_growth_mb": None if b is None else round(max(rss[b:]) - rss[b], 3),
            "growth_mb_per_h": None,
            "fd_first": fds[0],
            "fd_1min": None if b is None else fds[b],
            "fd_last": fds[-1],
            "fd_max": max(fds),
        }
        if b is not None and len(rss) - b >= 3 and self.age_s[-1] > self.age_s[b]:
            slope = np.polyfit(np.asarray(self.age_s[b:]), np.asarray(rss[b:]), 1)[0]
            out["growth_mb_per_h"] = round(float(slope) * 3600.0, 3)
        return out


def soak_peer_summary(traces: list[PeerTrace]) -> dict:
    """One role's figures: those of its longest-lived process, the number of processes (the
    plant is one per run) and the worst peak growth of any of them [MB]."""
    if not traces:
        return {"processes": 0}
    main = max(traces, key=lambda t: t.age_s[-1] if t.age_s else -1.0)
    each = [t.summary() for t in traces]
    peaks = [s["peak_growth_mb"] for s in each if s.get("peak_growth_mb") is not None]
    out = {**main.summary(), "processes": len(traces)}
    out["worst_peak_growth_mb"] = max(peaks) if peaks else None
    out["met"] = None if not peaks else max(peaks) <= SOAK_GROWTH_TARGET_MB
    if len(traces) > 1:
        out["each"] = each
    return out


class SoakRig:
    """The three peers of a soak: evaluator and estimator for the whole soak, a plant per run."""

    def __init__(self, args: argparse.Namespace, logs: Path) -> None:
        self.transport = args.transport or "zenoh"
        self.model = args.model
        self.cycle = args.cycle or SOAK_CYCLE
        self.logs = logs
        self.rig = LocalRig(self.transport, rig=f"soak-{os.getpid()}")
        self.eval_dir = logs / "evaluator"
        self.traces: dict[str, list[PeerTrace]] = {
            r: [] for r in ("plant", "estimator", "evaluator")
        }
        self.peers: dict[str, Peer] = {}
        self.runs: list[dict] = []
        self._record = [] if not args.no_record else ["--no-record"]

    def _start(self, role: str, args: list[str]) -> Peer:
        started = time.monotonic()
        peer = Peer(role, [*args, *LOW_LATENCY, *self.rig.args(role)], log_dir=self.logs)
        self.peers[role] = peer
        self.traces[role].append(PeerTrace(role, peer.proc.pid, started))
        return peer

    def start(self) -> None:
        """Start the evaluator and the estimator and wait until both are subscribed."""
        ev = self._start(
            "evaluator",
            ["--out", str(self.eval_dir), "--runs", "0", "--model", self.model, *self._record],
        )
        ev.wait_ready()
        self._start("estimator", ["--model", self.model]).wait_ready()

    def start_plant(self, samples: int) -> None:
        k = len(self.runs)
        stats = self.logs / f"plant-run{k}.json"
        self._start(
            "plant",
            [
                "--cycle",
                self.cycle,
                "--pace",
                "realtime",
                "--limit",
                str(samples),
                "--run-id",
                f"soak-{os.getpid()}-{k}",
                "--no-progress",
                "--stats-json",
                str(stats),
            ],
        )
        self.runs.append({"run": k, "samples": samples, "stats": stats})

    def plant_done(self) -> bool:
        """True when there is no plant, or it has exited (UserError if it failed)."""
        plant = self.peers.get("plant")
        if plant is None or plant.proc.poll() is None:
            return plant is None
        rc = plant.wait()
        del self.peers["plant"]
        self._run_done(rc)
        if rc != 0:
            raise UserError(
                f"plant of run {self.runs[-1]['run']} exited with {rc}:\n{plant.tail()}"
            )
        return True

    def _run_done(self, rc: int) -> None:
        """Fill in the last run's figures from its plant's statistics."""
        run = self.runs[-1]
        try:
            st = json.loads(run.pop("stats").read_text())
        except (OSError, ValueError):
            st = {}
        run.update(
            {k: st.get(k) for k in ("sent", "answered", "lost", "wall_s")},
            rtt_us=st.get("rtt_us"),
            exit_status=rc,
        )
        log.info("soak: plant run %d done: %s", run["run"], run)

    def check_alive(self) -> None:
        """UserError naming the estimator or evaluator if one of them has exited."""
        for role in ("estimator", "evaluator"):
            peer = self.peers.get(role)
            if peer is not None and peer.proc.poll() is not None:
                raise UserError(
                    f"{role} exited with {peer.proc.returncode} during the soak:\n{peer.tail()}"
                )

    def report(self, t_s: float) -> dict:
        """One report: every running peer's pid, age [s], RSS [MB] and fds."""
        now = time.monotonic()
        line: dict = {"t_s": round(t_s, 3), "run": len(self.runs) - 1, "peers": {}}
        for role, peer in self.peers.items():
            trace = self.traces[role][-1]
            if peer.proc.poll() is None:
                usage = trace.add(now)
                if usage is not None:
                    line["peers"][role] = usage
        return line

    def stop(self) -> None:
        """Stop the plant (if still running), then the estimator and the evaluator (which
        finishes its summary on SIGTERM)."""
        for role in ("plant", "estimator", "evaluator"):
            peer = self.peers.pop(role, None)
            if peer is not None:
                rc = peer.stop(timeout_s=60)
                if role == "plant":
                    self._run_done(rc)

    def evaluator_rows(self) -> list[dict]:
        """The evaluator's HIL rows of summary.json: what it received, lost and whether the
        estimates were identical to its offline simulation."""
        try:
            data = json.loads((self.eval_dir / "summary.json").read_text())
        except (OSError, ValueError):
            return []
        keys = ("run_id", "received", "lost", "late", "duplicates", "identical_to_sim")
        return [{k: r.get(k) for k in keys} for r in data.get("runs", []) if r.get("mode") == "hil"]


def _progress(line: dict, minutes: float) -> str:
    parts = [f"{role} {u['rss_mb']:.1f} MB {u['fds']} fd" for role, u in line["peers"].items()]
    return f"soak: {line['t_s'] / 60:.1f}/{minutes:g} min, run {line['run']}: " + ", ".join(parts)


def soak(args: argparse.Namespace, stop: StopFlag, out=sys.stdout) -> dict:
    """Run the soak (see the module docstring); prints the JSON reports to `out`, returns the
    summary (also printed)."""
    from nodes.plant.cycles import CYCLE_NAMES, load_cycle

    cycle = args.cycle or SOAK_CYCLE
    if cycle not in CYCLE_NAMES:
        raise UserError(f"bad --cycle {cycle!r}: known cycles are {', '.join(CYCLE_NAMES)}")
    minutes = args.minutes if args.minutes is not None else 60.0
    interval_s = args.interval_s if args.interval_s is not None else 60.0
    duration_s = minutes * 60.0
    cycle_samples = int(round(load_cycle(cycle).duration_s / SOAK_SAMPLE_PERIOD_S))
    if args.run_s is not None:
        cycle_samples = min(cycle_samples, max(2, int(args.run_s / SOAK_SAMPLE_PERIOD_S)))
    failure = None
    t0 = time.monotonic()

    def emit(obj: dict) -> None:
        print(json.dumps(obj), file=out, flush=True)

    with tempfile.TemporaryDirectory(prefix="soc-hil-soak-") as tmp:
        rig = SoakRig(args, Path(tmp))
        print(
            f"soak: {minutes:g} min over {rig.transport}, {rig.model}, cycle {cycle} "
            f"({cycle_samples} samples a run), a report every {interval_s:g} s",
            file=sys.stderr,
        )
        try:
            rig.start()
            t0 = time.monotonic()
            end = t0 + duration_s
            rig.start_plant(min(cycle_samples, max(2, int(duration_s / SOAK_SAMPLE_PERIOD_S))))
            rig.traces["plant"][-1].started_s = t0
            k_report = 0
            while not stop.is_set():
                now = time.monotonic()
                if now >= t0 + k_report * interval_s and now < end:
                    line = rig.report(now - t0)
                    emit(line)
                    print(_progress(line, minutes), file=sys.stderr, flush=True)
                    k_report += 1
                if now >= end:
                    break
                rig.check_alive()
                if rig.plant_done():
                    left = int((end - now) / SOAK_SAMPLE_PERIOD_S)
                    if left >= SOAK_MIN_RUN_SAMPLES:
                        rig.start_plant(min(cycle_samples, left))
                stop.wait(max(0.0, min(0.25, t0 + k_report * interval_s - now, end - now)))
            line = rig.report(time.monotonic() - t0)
            line["final"] = True
            emit(line)
            print(_progress(line, minutes), file=sys.stderr, flush=True)
            if not stop.is_set() and "plant" in rig.peers:  # let the last run end by itself
                deadline = time.monotonic() + SOAK_END_GRACE_S
                while not rig.plant_done() and time.monotonic() < deadline:
                    stop.wait(0.1)
        except UserError as exc:
            failure = str(exc)
            log.error("soak: %s", exc)
        finally:
            elapsed = time.monotonic() - t0
            rig.stop()
        peers = {role: soak_peer_summary(traces) for role, traces in rig.traces.items()}
        verdicts = [p.get("met") for p in peers.values()]
        if failure is not None:
            verdict = "failed"
        elif any(v is False for v in verdicts):
            verdict = "NOT met"
        elif all(v is True for v in verdicts):
            verdict = "met"
        else:
            verdict = "inconclusive (no report after a peer's first minute)"
        summary = {
            "summary": {
                "transport": rig.transport,
                "model": rig.model,
                "cycle": cycle,
                "minutes": minutes,
                "elapsed_s": round(elapsed, 3),
                "interval_s": interval_s,
                "stopped_by": stop.signal_name,
                "failure": failure,
                "target": {
                    "growth_mb": SOAK_GROWTH_TARGET_MB,
                    "after_s": SOAK_WARMUP_S,
                    "rule": "peak RSS after a peer's first minute - RSS at its first minute",
                },
                "verdict": verdict,
                "peers": peers,
                "plant_runs": rig.runs,
                "evaluator_runs": rig.evaluator_rows(),
            }
        }
    emit(summary)
    for role, p in peers.items():
        print(
            f"soak: {role}: RSS 1 min {p.get('rss_1min_mb')} MB, max {p.get('rss_max_mb')}, "
            f"last {p.get('rss_last_mb')}, growth {p.get('worst_peak_growth_mb')} MB; "
            f"fd {p.get('fd_first')} -> {p.get('fd_last')} ({p.get('processes')} process(es))",
            file=sys.stderr,
        )
    print(f"soak: target (growth <= {SOAK_GROWTH_TARGET_MB:g} MB): {verdict}", file=sys.stderr)
    return summary["summary"]


def run_soak(args: argparse.Namespace) -> int:
    from nodes.plant.cycles import CYCLE_NAMES

    if args.cycle is not None and args.cycle not in CYCLE_NAMES:
        raise UserError(f"bad --cycle {args.cycle!r}: known cycles are {', '.join(CYCLE_NAMES)}")
    LOW_LATENCY[:] = ["--low-latency"] if args.low_latency else []
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = soak(args, StopFlag().install())
    finally:  # Ctrl-C/SIGTERM end the soak only while it runs
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    return 1 if result["failure"] else 0


BENCHMARKS = ("rig", "soak")
#: options of `bench soak` only (dest -> flag), refused by `bench rig`
SOAK_OPTIONS = {
    "minutes": "--minutes",
    "transport": "--transport",
    "interval_s": "--interval-s",
    "cycle": "--cycle",
    "run_s": "--run-s",
    "no_record": "--no-record",
}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "benchmark",
        nargs="?",
        choices=BENCHMARKS,
        default="rig",
        help="rig (default): round trips, lockstep rate, recording cost; "
        "soak: memory and file descriptors of the peers over a long real-time run",
    )
    parser.add_argument("--model", default="layout2", help="estimator to run (default layout2)")
    parser.add_argument("--dataset", default="test_a", help="dataset of --data-dir (test_a)")
    parser.add_argument("--data-dir", default=None, help="default: ./data")
    parser.add_argument(
        "--realtime-samples",
        type=int_at_least(2),
        default=100,
        help="samples of the 10 Hz round-trip run per transport (default 100)",
    )
    parser.add_argument(
        "--repeats",
        type=int_at_least(1),
        default=2,
        help="repeats of the recording-cost pair (best of each is compared)",
    )
    parser.add_argument("--skip-recording", action="store_true")
    parser.add_argument(
        "--low-latency",
        action="store_true",
        help="run every peer with --low-latency (PM QoS; needs root)",
    )
    soak = parser.add_argument_group("soak")
    soak.add_argument(
        "--minutes",
        type=positive_float,
        default=None,
        metavar="M",
        help="soak: how long the rig runs, minutes (default 60; fractions allowed)",
    )
    soak.add_argument(
        "--transport",
        choices=("zenoh", "udp"),
        default=None,
        help="soak: transport of the rig (default zenoh)",
    )
    soak.add_argument(
        "--interval-s",
        type=positive_float,
        default=None,
        metavar="S",
        help="soak: seconds between two reports (default 60)",
    )
    soak.add_argument(
        "--cycle",
        default=None,
        metavar="NAME",
        help=f"soak: drive cycle the plant simulates live (default {SOAK_CYCLE})",
    )
    soak.add_argument(
        "--run-s",
        type=positive_float,
        default=None,
        metavar="S",
        help="soak: length of one plant run, s (default: the whole cycle); runs go back to back",
    )
    soak.add_argument(
        "--no-record",
        action="store_true",
        default=None,
        help="soak: the evaluator writes no rerun recordings",
    )


def run(args: argparse.Namespace) -> int:
    if args.benchmark == "soak":
        return run_soak(args)
    given = [flag for dest, flag in SOAK_OPTIONS.items() if getattr(args, dest) is not None]
    if given:
        raise UserError(f"{given[0]} is an option of `soc-hil bench soak`, not of `bench rig`")
    return run_rig(args)


def run_rig(args: argparse.Namespace) -> int:
    data_dir = Path(args.data_dir) if args.data_dir else paths.data_dir()
    data = ensure_datasets(data_dir, (args.dataset,), seed=0)[args.dataset]
    LOW_LATENCY[:] = ["--low-latency"] if args.low_latency else []
    result: dict = {"model": args.model, "dataset": str(data), "low_latency": args.low_latency}
    print("bench: raw UDP baseline ...", file=sys.stderr)
    with CpuLatencyQos(args.low_latency):
        result["raw_udp_baseline_us"] = {
            "realtime_10hz": raw_udp_baseline(args.realtime_samples, 0.1),
            "back_to_back": raw_udp_baseline(2000, 0.0),
        }
    with tempfile.TemporaryDirectory(prefix="soc-hil-bench-") as tmp:
        logs = Path(tmp)
        for transport in ("zenoh", "udp"):
            print(f"bench: {transport} link ...", file=sys.stderr)
            result[transport] = measure_link(
                transport, args.model, data, args.realtime_samples, logs
            )
        if not args.skip_recording:
            print("bench: recording cost ...", file=sys.stderr)
            result["recording"] = measure_recording(args.model, data, logs, args.repeats)
    measured = {
        "zenoh_rtt_p50_us": result["zenoh"]["rtt_us_realtime"]["p50"],
        "udp_rtt_p50_us": result["udp"]["rtt_us_realtime"]["p50"],
        "zenoh_lockstep_per_s": result["zenoh"]["lockstep_per_s"],
    }
    if "recording" in result:
        measured["recording_slowdown"] = result["recording"]["slowdown"]
    base = result["raw_udp_baseline_us"]["realtime_10hz"]["p50"]
    result["ratio_to_raw_udp_10hz"] = {
        t: result[t]["rtt_us_realtime"]["p50"] / base for t in ("zenoh", "udp")
    }
    result["targets"] = {
        k: {
            "target": TARGETS[k],
            "measured": v,
            "met": (v >= TARGETS[k]) if k.endswith("per_s") else (v <= TARGETS[k]),
        }
        for k, v in measured.items()
    }
    print(json.dumps(result, indent=2))
    return 0
