"""Benchmark the rig between real processes on this machine; prints one JSON object.

For Zenoh and UDP: the plant -> estimator -> plant round trip at real-time pacing (10 Hz, as in
the paper's HIL), and lossless lockstep throughput over a whole dataset. Then the cost of
recording: the same lockstep run with an evaluator that records and one that does not.
Targets (this 2-core machine): Zenoh round trip p50 <= 150 us, UDP p50 <= 50 us, lockstep
>= 5,000 samples/s over Zenoh, recording slows lockstep by <= 10 %.

Examples:
  soc-hil bench
  soc-hil bench --realtime-samples 300 --model layout1
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nodes import paths
from nodes.argtypes import int_at_least
from nodes.demo import ensure_datasets
from nodes.errors import UserError
from nodes.launcher import LocalRig, Peer
from nodes.runtime import CpuLatencyQos
from nodes.transport import free_udp_port_base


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


def configure(parser: argparse.ArgumentParser) -> None:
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


def run(args: argparse.Namespace) -> int:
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
