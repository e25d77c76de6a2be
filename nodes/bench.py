"""Benchmark the rig between real processes on this machine.

``soc-hil bench [rig]`` (the default) prints one JSON object. For Zenoh and UDP: the plant ->
estimator -> plant round trip at real-time pacing (10 Hz, as in the paper's HIL), and lossless
lockstep throughput over a whole dataset. Then the cost of recording: the same lockstep run with
an evaluator that records and one that does not. Targets (this 2-core machine): Zenoh round trip
p50 <= 150 us, UDP p50 <= 50 us, lockstep >= 5,000 samples/s over Zenoh, recording slows
lockstep by <= 10 %.

``soc-hil bench soak --minutes M`` runs the three peers in real time (plant --pace realtime,
10 Hz, live over a drive cycle, runs back to back) for M minutes and prints one JSON line every
--interval-s seconds with each peer's RSS [MB] and open file descriptors (a peer's child
processes included: the evaluator records each run in one), then a summary line.
Target: no peer's RSS grows by more than 5 MB after its first minute. Ctrl-C/SIGTERM ends it
early, with the summary.

The rig benchmark also measures the estimator against its floor with one client of its own
(Zenoh: one session timing each estimate on its receiving thread; UDP: blocking sockets), the
peers interleaved to cancel the machine's drift: the minimal peer of the same protocol
(bench/minimal_peer.py) and the estimator over Zenoh, back to back (alternating blocks of 250)
and at 10 Hz; the raw Python UDP ping-pong and the estimator over UDP at 10 Hz, and the same
pair like for like (the ping-pong waiting awake for each datagram as the estimator does, the
estimator with --no-spin), every 100 ms one sample to each of the six, 1/60 s apart. Targets
(`ratios` in the JSON): the estimator's p50 <= 1.2 x the floor's (Zenoh back to back and
10 Hz; UDP 10 Hz), p99 <= 2 x, and the Zenoh lockstep of plant + estimator >= 0.8 / (the
minimal peer's mean back-to-back round trip).

``soc-hil bench fleet`` plays fleets of 100, 300, 1,000 and 3,000 rigs at 10 Hz (soc-hil fleet)
against the estimator (--rig 'fleet-*') and the minimal peer in turn, and 10,000 rigs through
one gateway (--batched) against the estimator; per run: answered fraction, latency, CPU per rig.

Examples:
  soc-hil bench
  soc-hil bench fleet --rigs-list 100,1000 --fleet-duration-s 10 --batched-rigs 0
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
import select
import signal
import socket
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from nodes import paths
from nodes.argtypes import int_at_least, positive_float
from nodes.demo import ensure_datasets
from nodes.errors import UserError
from nodes.launcher import LocalRig, Peer
from nodes.runtime import CpuLatencyQos, StopFlag
from nodes.transport import free_udp_port_base, udp_loopback_args

log = logging.getLogger(__name__)


def _echo_server(port: int, ready, stop, spin: bool = False) -> None:
    """The raw ping-pong's echo: a blocking socket. `spin`: waiting as the UDP estimator does
    (asleep until 1.5 ms before the next datagram is expected, then awake until it comes or
    1 ms past that: the same `Rehearsal` schedule, with nothing to rehearse)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        ready.set()
        if not spin:
            sock.settimeout(0.2)
            while not stop.is_set():
                try:
                    data, addr = sock.recvfrom(2048)
                except TimeoutError:
                    continue
                sock.sendto(data, addr)
            return
        from nodes.transport.base import RateLimited, Rehearsal, StreamCounters
        from nodes.transport.udp import poll_awake

        schedule = Rehearsal("echo", lambda: None, StreamCounters(), RateLimited(log), spin=True)
        sock.setblocking(False)
        poller = select.poll()
        poller.register(sock, select.POLLIN)
        while not stop.is_set():
            if schedule.spin_until_s:
                events = poll_awake(poller, schedule.spin_until_s)
                schedule.spin_until_s = 0.0
            else:
                due = schedule.due_s
                timeout_ms = 200.0 if due is None else max(0.0, (due - time.monotonic()) * 1e3)
                events = poller.poll(timeout_ms)
                if not events and schedule.due_s is not None:
                    schedule.run()
                    continue
            if events:
                data, addr = sock.recvfrom(2048)
                sock.sendto(data, addr)
                schedule.arrived(time.monotonic())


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


# --- the same client against the minimal peer and the estimator ------------------------------

#: 10 Hz samples per stream of the same-client comparison (interleaved: 4 streams in 100 ms)
RATIO_SAMPLES = 2000
#: back-to-back samples per peer of the same-client comparison (in alternating blocks)
B2B_SAMPLES = 5000
B2B_BLOCK = 250
#: samples of each block left out: the first ones after the other peer's block
B2B_SKIP = 5
#: ratio targets: p50 at most this many times the floor's, p99 at most RATIO_P99 times, and
#: lockstep at least LOCKSTEP_FRACTION of 1 / (the minimal peer's mean back-to-back round trip)
RATIO_P50 = 1.2
RATIO_P99 = 2.0
LOCKSTEP_FRACTION = 0.8
#: how long the same client waits for one answer [s]
PING_TIMEOUT_S = 1.0


def _rtt_stats(rtt_us) -> dict:
    r = np.asarray(rtt_us, dtype=np.float64)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None, "samples": 0}
    return {
        "p50": float(np.percentile(r, 50)),
        "p99": float(np.percentile(r, 99)),
        "max": float(r.max()),
        "mean": float(r.mean()),
        "samples": int(r.size),
    }


class _Rows:
    """Measurement payloads of one stream: rows of a dataset played over and over, each with
    its own seq and time_s (k + 1) * 0.1 s (a run from seq 0)."""

    def __init__(self, data: Path) -> None:
        from nodes.dataset import load_csv

        d = load_csv(data)
        cols = (d.current_A.tolist(), d.voltage_V.tolist(), d.temperature_C.tolist())
        self.rows = list(zip(*cols, strict=True))

    def payload(self, k: int) -> bytes:
        from codec.messages import Measurement, encode

        i, v, t = self.rows[k % len(self.rows)]
        return encode(
            Measurement(seq=k, time_s=(k + 1) * 0.1, current_A=i, voltage_V=v, temperature_C=t)
        )


def _run_start(run_id: str) -> bytes:
    from codec.messages import RunControl, encode

    return encode(RunControl(0, "start", run_id, "bench", 10**9, 0.1, 0.6))


class ZenohPing:
    """The same client for every Zenoh peer: one session, one measurement publisher per rig
    (lossless, express, as the plant's), one estimate subscriber per rig whose callback runs on
    Zenoh's receiving thread (no hand-off: the arrival time is taken there) and, back to back,
    sends the next measurement itself. One measurement in flight at a time."""

    def __init__(self, endpoints: list[str], rigs: list[str], rows: _Rows) -> None:
        import zenoh

        from codec.keys import key
        from nodes.transport.zenoh import zenoh_config

        conf = zenoh_config(mode="peer", connect=endpoints, multicast_scouting=False)
        conf.insert_json5("scouting/gossip/enabled", "false")
        self.session = zenoh.open(conf)
        self.rows = rows
        self.pub, self.run_pub = {}, {}
        self.sent_s: dict[str, dict[int, float]] = {}
        self.rtt_us: dict[str, list[float]] = {}
        self.seq: dict[str, int] = {}
        self._left: dict[str, int] = {}
        self._done = threading.Event()
        block = zenoh.CongestionControl.BLOCK
        for rig in rigs:
            self.pub[rig] = self.session.declare_publisher(
                key(rig, "measurement"), congestion_control=block, express=True
            )
            self.run_pub[rig] = self.session.declare_publisher(
                key(rig, "run"), congestion_control=block, express=True
            )
            self.sent_s[rig], self.rtt_us[rig], self.seq[rig], self._left[rig] = {}, [], 0, 0
            self.session.declare_subscriber(
                key(rig, "estimate"),
                zenoh.handlers.Callback(self._on_estimate(rig), indirect=False),
            )
        deadline = time.monotonic() + 30.0
        while not all(p.matching_status.matching for p in self.pub.values()):
            if time.monotonic() > deadline:
                raise UserError(f"bench: no subscriber of {rigs} within 30 s")
            time.sleep(0.01)

    def _on_estimate(self, rig: str):
        sent_s, rtt_us = self.sent_s[rig], self.rtt_us[rig]

        def on_sample(sample) -> None:
            now = time.perf_counter()
            seq = msgpack.unpackb(sample.payload.to_bytes())["seq"]
            t0 = sent_s.pop(seq, None)
            if t0 is None:
                return  # a duplicate or a stale answer
            rtt_us.append((now - t0) * 1e6)
            if self._left[rig] > 0:
                self._left[rig] -= 1
                self.send(rig)
            elif self._left[rig] == 0:
                self._left[rig] = -1
                self._done.set()

        return on_sample

    def start_runs(self, tag: str) -> None:
        """A new run on every rig (seq from 0)."""
        for rig, pub in self.run_pub.items():
            self.seq[rig] = 0
            pub.put(_run_start(f"{tag}-{rig}-{uuid.uuid4().hex[:8]}"))

    def send(self, rig: str) -> None:
        k = self.seq[rig]
        self.seq[rig] = k + 1
        payload = self.rows.payload(k)
        self.sent_s[rig][k] = time.perf_counter()
        self.pub[rig].put(payload)

    def back_to_back(self, rig: str, n: int) -> list[float]:
        """Round trips [us] of `n` samples back to back (the answer sends the next)."""
        start = len(self.rtt_us[rig])
        self._done.clear()
        self._left[rig] = n - 1
        self.send(rig)
        if not self._done.wait(max(30.0, n * 0.01)):
            raise UserError(f"bench: back-to-back samples on {rig} stopped being answered")
        self.sent_s[rig].clear()
        return self.rtt_us[rig][start:]

    def close(self) -> None:
        self.session.close()


class UdpPing:
    """The same client for both UDP peers: one blocking socket per peer, send then receive
    (the raw ping-pong's own client loop). The estimator's estimates come to the plant's port,
    so its socket is bound there."""

    def __init__(self, estimator_base: int, echo_port: int, rows: _Rows) -> None:
        from nodes.transport.cli import UDP_PORT_OFFSETS

        self.rows = rows
        self.est = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.est.bind(("127.0.0.1", estimator_base + UDP_PORT_OFFSETS[("plant", "estimate")]))
        self.est.settimeout(PING_TIMEOUT_S)
        self.est_measurement = (
            "127.0.0.1",
            estimator_base + UDP_PORT_OFFSETS[("estimator", "measurement")],
        )
        self.est_run = ("127.0.0.1", estimator_base + UDP_PORT_OFFSETS[("estimator", "run")])
        self.echo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.echo.connect(("127.0.0.1", echo_port))
        self.echo.settimeout(PING_TIMEOUT_S)
        self.seq = 0

    def start_run(self, tag: str) -> None:
        self.seq = 0
        for _ in range(3):  # as the plant does over UDP
            self.est.sendto(_run_start(f"{tag}-{uuid.uuid4().hex[:8]}"), self.est_run)
        time.sleep(0.05)

    def ping_estimator(self) -> float:
        """One round trip [us] to the estimator (NaN when unanswered)."""
        k = self.seq
        self.seq += 1
        payload = self.rows.payload(k)
        t0 = time.perf_counter()
        self.est.sendto(payload, self.est_measurement)
        try:
            while True:
                data = self.est.recv(2048)
                if data and msgpack.unpackb(data).get("seq") == k:
                    return (time.perf_counter() - t0) * 1e6
        except TimeoutError:
            return float("nan")

    def ping_echo(self) -> float:
        """One round trip [us] of the raw ping-pong (a 111-byte datagram echoed)."""
        payload = self.rows.payload(self.seq)
        t0 = time.perf_counter()
        self.echo.send(payload)
        try:
            self.echo.recv(2048)
        except TimeoutError:
            return float("nan")
        return (time.perf_counter() - t0) * 1e6

    def close(self) -> None:
        self.est.close()
        self.echo.close()


def measure_same_client(
    model: str, data: Path, logs: Path, ratio_samples: int, b2b_samples: int
) -> dict:
    """The minimal peer (bench/minimal_peer.py) and the estimator measured by the same client,
    interleaved: Zenoh back to back in alternating blocks, then every 100 ms one sample to each
    of six peers in turn (Zenoh minimal, Zenoh estimator, raw UDP ping-pong, UDP estimator, the
    raw ping-pong waiting awake as the UDP estimator does, the UDP estimator with --no-spin;
    1/60 s apart, so each peer sees 10 Hz)."""
    from nodes.fleet import MINIMAL_PEER
    from nodes.transport import free_tcp_ports

    if not MINIMAL_PEER.is_file():
        raise UserError(f"{MINIMAL_PEER} not found: soc-hil bench runs from a source checkout")
    ports = free_tcp_ports(["minimal", "estimator"])
    ep = {role: f"tcp/127.0.0.1:{port}" for role, port in ports.items()}
    rig_min, rig_est = "bench-minimal", "bench-estimator"
    udp_base, udp_nospin_base = free_udp_port_base(), free_udp_port_base()
    zenoh_args = ["--transport", "zenoh", "--mode", "peer", "--no-multicast-scouting"]
    est_args = ["--model", model, "--no-state", *LOW_LATENCY]
    peers = [
        Peer(
            "minimal",
            ["--rig", rig_min, "--listen", ep["minimal"]],
            log_dir=logs,
            program=[sys.executable, str(MINIMAL_PEER)],
        ),
        Peer(
            "estimator",
            [*est_args, "--rig", rig_est, *zenoh_args, "--listen", ep["estimator"]],
            log_dir=logs,
        ),
        Peer("estimator", [*est_args, *udp_loopback_args(udp_base)], log_dir=logs),
        Peer(
            "estimator",
            [*est_args, "--no-spin", *udp_loopback_args(udp_nospin_base)],
            log_dir=logs,
        ),
    ]
    ctx = mp.get_context("spawn")
    ready, spin_ready, stop = ctx.Event(), ctx.Event(), ctx.Event()
    echo_port, spin_port = free_udp_port_base(), free_udp_port_base()
    echo = ctx.Process(target=_echo_server, args=(echo_port, ready, stop), daemon=True)
    echo.start()
    spin_echo = ctx.Process(
        target=_echo_server, args=(spin_port, spin_ready, stop, True), daemon=True
    )
    spin_echo.start()
    zping = uping = uping_spin = None
    rows = _Rows(data)
    try:
        for peer in peers:
            peer.wait_ready()
        if not (ready.wait(30) and spin_ready.wait(30)):
            raise UserError("raw UDP echo process did not start")
        zping = ZenohPing([ep["minimal"], ep["estimator"]], [rig_min, rig_est], rows)
        uping = UdpPing(udp_base, echo_port, rows)
        uping_spin = UdpPing(udp_nospin_base, spin_port, rows)
        b2b: dict[str, list[float]] = {
            "minimal": [],
            "estimator": [],
            "raw_udp": [],
            "udp_estimator": [],
        }
        zping.start_runs("b2b")
        uping.start_run("b2b")
        zping.back_to_back(rig_est, 50)  # warm-up, both
        zping.back_to_back(rig_min, 50)
        print(f"bench: same client, back to back ({b2b_samples} per peer) ...", file=sys.stderr)
        done = 0
        while done < b2b_samples:
            n = min(B2B_BLOCK, b2b_samples - done) + B2B_SKIP
            b2b["minimal"] += zping.back_to_back(rig_min, n)[B2B_SKIP:]
            b2b["estimator"] += zping.back_to_back(rig_est, n)[B2B_SKIP:]
            b2b["raw_udp"] += [uping.ping_echo() for _ in range(n)][B2B_SKIP:]
            b2b["udp_estimator"] += [uping.ping_estimator() for _ in range(n)][B2B_SKIP:]
            done += n - B2B_SKIP
        print(
            f"bench: same client, 10 Hz ({ratio_samples} per peer, interleaved, "
            f"{ratio_samples * 0.1:.0f} s) ...",
            file=sys.stderr,
        )
        zping.start_runs("10hz")
        uping.start_run("10hz")
        uping_spin.start_run("10hz")
        start = {rig: len(zping.rtt_us[rig]) for rig in (rig_min, rig_est)}
        udp_pings = {
            "raw_udp": uping.ping_echo,
            "udp_estimator": uping.ping_estimator,
            "raw_udp_spin": uping_spin.ping_echo,
            "udp_estimator_nospin": uping_spin.ping_estimator,
        }
        udp: dict[str, list[float]] = {k: [] for k in udp_pings}
        slots = (rig_min, rig_est, *udp_pings)
        t0 = time.perf_counter() + 0.1
        for k in range(ratio_samples):
            for slot, what in enumerate(slots):
                delay = t0 + k * 0.1 + slot * 0.1 / len(slots) - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                if what in udp_pings:
                    udp[what].append(udp_pings[what]())
                else:
                    zping.send(what)
        time.sleep(0.2)
        realtime = {
            "minimal": zping.rtt_us[rig_min][start[rig_min] :],
            "estimator": zping.rtt_us[rig_est][start[rig_est] :],
            **udp,
        }
    finally:
        if zping is not None:
            zping.close()
        for ping in (uping, uping_spin):
            if ping is not None:
                ping.close()
        stop.set()
        echo.join(5)
        spin_echo.join(5)
        for peer in peers:
            peer.stop()
    return {
        "client": "one process: a Zenoh session (answers timed on its receiving thread) and "
        "blocking UDP sockets; peers measured interleaved",
        "zenoh_b2b_us": {k: _rtt_stats(b2b[k]) for k in ("minimal", "estimator")},
        "zenoh_10hz_us": {k: _rtt_stats(realtime[k]) for k in ("minimal", "estimator")},
        "udp_b2b_us": {k: _rtt_stats(b2b[k]) for k in ("raw_udp", "udp_estimator")},
        "udp_10hz_us": {k: _rtt_stats(realtime[k]) for k in udp_pings},
        "answered": {k: int(np.isfinite(v).sum()) for k, v in realtime.items()},
    }


def same_client_ratios(same: dict, zenoh_lockstep_per_s: float | None) -> dict:
    """The estimator against its floor: {name: {measured, target, met}} (ratios)."""

    def ratio(group: str, real: str, floor: str, q: str, target: float) -> dict:
        a, b = same[group][real][q], same[group][floor][q]
        value = None if a is None or not b else a / b
        return {"target": target, "measured": value, "met": value is not None and value <= target}

    out = {
        "zenoh_b2b_p50_vs_minimal": ratio("zenoh_b2b_us", "estimator", "minimal", "p50", RATIO_P50),
        "zenoh_10hz_p50_vs_minimal": ratio(
            "zenoh_10hz_us", "estimator", "minimal", "p50", RATIO_P50
        ),
        "zenoh_b2b_p99_vs_minimal": ratio("zenoh_b2b_us", "estimator", "minimal", "p99", RATIO_P99),
        "zenoh_10hz_p99_vs_minimal": ratio(
            "zenoh_10hz_us", "estimator", "minimal", "p99", RATIO_P99
        ),
        "udp_10hz_p50_vs_raw_udp": ratio(
            "udp_10hz_us", "udp_estimator", "raw_udp", "p50", RATIO_P50
        ),
        "udp_10hz_p99_vs_raw_udp": ratio(
            "udp_10hz_us", "udp_estimator", "raw_udp", "p99", RATIO_P99
        ),
        # like for like: the floor waiting awake as the estimator does, and the estimator
        # sleeping as the floor does
        "udp_10hz_p50_vs_raw_udp_spin": ratio(
            "udp_10hz_us", "udp_estimator", "raw_udp_spin", "p50", RATIO_P50
        ),
        "udp_10hz_nospin_p50_vs_raw_udp": ratio(
            "udp_10hz_us", "udp_estimator_nospin", "raw_udp", "p50", RATIO_P50
        ),
    }
    mean_us = same["zenoh_b2b_us"]["minimal"]["mean"]
    value = None
    if zenoh_lockstep_per_s and mean_us:
        value = zenoh_lockstep_per_s * mean_us / 1e6  # lockstep rate x the floor's round trip
    out["zenoh_lockstep_vs_minimal_rtt"] = {
        "target": LOCKSTEP_FRACTION,
        "measured": value,
        "met": value is not None and value >= LOCKSTEP_FRACTION,
        "lockstep_per_s": zenoh_lockstep_per_s,
        "target_per_s": None if not mean_us else LOCKSTEP_FRACTION * 1e6 / mean_us,
        "rule": "plant+estimator lockstep samples/s >= 0.8 / (minimal peer's mean b2b round trip)",
    }
    return out


def measure_minimal_lockstep(data: Path, logs: Path) -> dict:
    """The real plant in lockstep over Zenoh against the minimal peer: the floor of lockstep."""
    from nodes.fleet import MINIMAL_PEER
    from nodes.transport import free_tcp_ports

    port = free_tcp_ports(["minimal"])["minimal"]
    ep = f"tcp/127.0.0.1:{port}"
    minimal = Peer(
        "minimal",
        ["--rig", "bench-minimal-ls", "--listen", ep],
        log_dir=logs,
        program=[sys.executable, str(MINIMAL_PEER)],
    )
    try:
        minimal.wait_ready()
        stats = logs / "plant-minimal-lockstep.json"
        plant = Peer(
            "plant",
            [
                "--data",
                str(data),
                "--pace",
                "lockstep",
                "--no-progress",
                "--without-evaluator",
                "--stats-json",
                str(stats),
                *LOW_LATENCY,
                "--rig",
                "bench-minimal-ls",
                "--transport",
                "zenoh",
                "--mode",
                "peer",
                "--no-multicast-scouting",
                "--connect",
                ep,
            ],
            log_dir=logs,
        )
        if plant.wait(timeout_s=600) != 0:
            raise UserError(f"plant failed; see {plant.log_path}:\n{plant.tail()}")
        st = json.loads(stats.read_text())
    finally:
        minimal.stop()
    return {
        "lockstep_per_s": st["samples_per_s"],
        "lockstep_rtt_us": st["rtt_us"],
        "lockstep_lost": st["lost"],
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


def _descendants(pid: int) -> list[int]:
    """The pids of every live descendant of `pid` (from each process's parent in /proc)."""
    children: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
        except OSError:
            continue
        # the name in parentheses may hold spaces: the fields after its last ')' are fixed
        ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        out.extend(kids)
        todo.extend(kids)
    return out


def _one_usage(pid: int) -> tuple[float, int] | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024, fds
    return None  # a zombie


def proc_usage(pid: int) -> dict | None:
    """RSS [MB = MiB, VmRSS of /proc/PID/status] and open file descriptors of `pid` with all
    its descendants (the evaluator records each run in a child process), the process's own
    RSS (``rss_self_mb``) and the number of processes; None when `pid` is gone (or a zombie)."""
    own = _one_usage(pid)
    if own is None:
        return None
    rss, fds, n = own[0], own[1], 1
    for kid in _descendants(pid):
        usage = _one_usage(kid)
        if usage is not None:
            rss, fds, n = rss + usage[0], fds + usage[1], n + 1
    return {"rss_mb": round(rss, 3), "fds": fds, "rss_self_mb": round(own[0], 3), "processes": n}


@dataclass
class PeerTrace:
    """The reports of one peer process: its age [s], RSS [MB] and open fds at each, with its
    child processes (and its own RSS alone)."""

    role: str
    pid: int
    started_s: float  # time.monotonic() when it was started
    age_s: list[float] = field(default_factory=list)
    rss_mb: list[float] = field(default_factory=list)
    fds: list[int] = field(default_factory=list)
    rss_self_mb: list[float] = field(default_factory=list)
    processes: list[int] = field(default_factory=list)

    def add(self, now_s: float) -> dict | None:
        """Read the process now; its report (None when it is gone)."""
        usage = proc_usage(self.pid)
        if usage is None:
            return None
        age = round(now_s - self.started_s, 3)
        self.age_s.append(age)
        self.rss_mb.append(usage["rss_mb"])
        self.fds.append(usage["fds"])
        self.rss_self_mb.append(usage["rss_self_mb"])
        self.processes.append(usage["processes"])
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
            # the process alone, without its children
            "rss_self_1min_mb": None if b is None else self.rss_self_mb[b],
            "self_peak_growth_mb": None
            if b is None
            else round(max(self.rss_self_mb[b:]) - self.rss_self_mb[b], 3),
            "processes_max": max(self.processes),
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
                    "rule": "peak RSS after a peer's first minute - RSS at its first minute "
                    "(the peer with its child processes)",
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


BENCHMARKS = ("rig", "soak", "fleet")
#: options of `bench fleet` only (dest -> flag), refused by the others
FLEET_OPTIONS = {
    "rigs_list": "--rigs-list",
    "fleet_duration_s": "--fleet-duration-s",
    "batched_rigs": "--batched-rigs",
    "batched_duration_s": "--batched-duration-s",
}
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
        "soak: memory and file descriptors of the peers over a long real-time run; "
        "fleet: one estimator serving 100-3,000 rigs (and 10,000 batched) against the "
        "minimal peer",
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
        "--ratio-samples",
        type=int_at_least(20),
        default=RATIO_SAMPLES,
        metavar="N",
        help="10 Hz samples per peer of the minimal-peer comparison (default %(default)s; "
        "the four peers interleaved: N x 0.1 s)",
    )
    parser.add_argument(
        "--b2b-samples",
        type=int_at_least(20),
        default=B2B_SAMPLES,
        metavar="N",
        help="back-to-back samples per peer of the minimal-peer comparison (default %(default)s)",
    )
    parser.add_argument(
        "--skip-ratios",
        action="store_true",
        help="skip the comparison with the minimal peer and the raw UDP ping-pong",
    )
    parser.add_argument(
        "--low-latency",
        action="store_true",
        help="run every peer with --low-latency (PM QoS; needs root)",
    )
    fl = parser.add_argument_group("fleet")
    fl.add_argument(
        "--rigs-list",
        type=_rigs_list,
        default=None,
        metavar="N,N,...",
        help="fleet: rig counts, each against the estimator and the minimal peer "
        "(default 100,300,1000,3000)",
    )
    fl.add_argument(
        "--fleet-duration-s",
        type=positive_float,
        default=None,
        metavar="S",
        help="fleet: length of each run at 10 Hz [s] (default 20)",
    )
    fl.add_argument(
        "--batched-rigs",
        type=int_at_least(0),
        default=None,
        metavar="N",
        help="fleet: rigs of the batched run through one gateway (default 10000; 0: none)",
    )
    fl.add_argument(
        "--batched-duration-s",
        type=positive_float,
        default=None,
        metavar="S",
        help="fleet: length of the batched run [s] (default 20)",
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


def _rigs_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected rig counts separated by commas, e.g. 100,300,1000"
        ) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: every rig count must be >= 1")
    return values


def run(args: argparse.Namespace) -> int:
    fleet_given = [flag for dest, flag in FLEET_OPTIONS.items() if getattr(args, dest) is not None]
    if fleet_given and args.benchmark != "fleet":
        raise UserError(
            f"{fleet_given[0]} is an option of `soc-hil bench fleet`, "
            f"not of `bench {args.benchmark}`"
        )
    if args.benchmark == "soak":
        return run_soak(args)
    given = [flag for dest, flag in SOAK_OPTIONS.items() if getattr(args, dest) is not None]
    if given:
        raise UserError(
            f"{given[0]} is an option of `soc-hil bench soak`, not of `bench {args.benchmark}`"
        )
    if args.benchmark == "fleet":
        return run_fleet_bench(args)
    return run_rig(args)


def run_fleet_bench(args: argparse.Namespace) -> int:
    from nodes import fleet

    if args.batched_rigs is not None and args.batched_rigs > fleet.MAX_RIGS:
        raise UserError(f"bad --batched-rigs {args.batched_rigs}: at most {fleet.MAX_RIGS}")
    result = fleet.bench_fleet(
        model=args.model,
        rigs_list=args.rigs_list or fleet.BENCH_RIGS,
        duration_s=args.fleet_duration_s or fleet.BENCH_DURATION_S,
        batched_rigs=fleet.BENCH_BATCHED_RIGS if args.batched_rigs is None else args.batched_rigs,
        batched_duration_s=args.batched_duration_s or fleet.BENCH_BATCHED_DURATION_S,
        low_latency=["--low-latency"] if args.low_latency else [],
    )
    print(json.dumps(result, indent=2))
    for name in ("estimator", "minimal"):
        for row in result[name]["runs"]:
            print(f"bench fleet: {name}: {fleet.bench_line(row)}", file=sys.stderr)
    if "batched" in result:
        print(f"bench fleet: batched: {fleet.bench_line(result['batched'])}", file=sys.stderr)
    return 0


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
        if not args.skip_ratios:
            result["same_client"] = measure_same_client(
                args.model, data, logs, args.ratio_samples, args.b2b_samples
            )
            print("bench: the plant in lockstep against the minimal peer ...", file=sys.stderr)
            result["minimal_lockstep"] = measure_minimal_lockstep(data, logs)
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
    if "same_client" in result:
        ratios = same_client_ratios(result["same_client"], result["zenoh"]["lockstep_per_s"])
        result["ratios"] = ratios
        result["targets"].update(ratios)
        for name, r in ratios.items():
            value = "-" if r["measured"] is None else f"{r['measured']:.2f}"
            bound = ">=" if name.startswith("zenoh_lockstep") else "<="
            print(
                f"bench: {name} {value} (target {bound} {r['target']:g}): "
                f"{'met' if r['met'] else 'NOT met'}",
                file=sys.stderr,
            )
    print(json.dumps(result, indent=2))
    return 0
