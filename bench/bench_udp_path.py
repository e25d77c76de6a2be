"""Where the UDP round trip at 10 Hz goes: the estimator's path taken apart, stage by stage.

One client pings, interleaved (each stage sees 10 Hz; the machine's drift hits all alike):

- ``raw``: the bare Python echo of ``soc-hil bench`` (blocking socket, the floor);
- ``transport``: `UdpTransport`'s receiver thread handing each datagram to a publisher
  (the peers' UDP path with no decode: poll, source check, guarded callback, put);
- ``codec``: the same plus decoding the Measurement and encoding an Estimate;
- one ``soc-hil estimator --transport udp --no-state`` per ``--models`` entry (default
  coulomb, whose step is a few float operations, and layout2, the NARX network), and the same
  with ``--no-rehearsal`` (``<model>-cold``: no rehearsal of the step before each sample;
  ``--no-cold`` leaves these out);
- with ``--program NAME=PATH``: another UDP estimator program with the same flags, e.g. the
  generated C peer (``soc-hil export-c --model layout2 --out build/c_layout2``, then
  ``--program c_layout2=build/c_layout2/soc_hil_estimator``).

Each stage's p50 minus the previous one's is what that stage costs at 10 Hz, where every sample
starts on cold caches (several times its cost back to back). Prints a table and, with
``--json``, one JSON object.

    python bench/bench_udp_path.py [--rounds 600] [--models coulomb layout2]
                                   [--program NAME=PATH ...] [--json]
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

LOOPBACK = "127.0.0.1"


def _transport_echo(port_in: int, port_out: int, with_codec: bool, ready, stop) -> None:
    """Child: UdpTransport listening on `port_in`, answering to `port_out`."""
    from codec.messages import Decoder, Estimate, Measurement, encode_fields
    from nodes.transport.udp import Addr, UdpTransport

    t = UdpTransport(
        listen={"measurement": Addr(LOOPBACK, port_in)},
        peers={"measurement": [Addr(LOOPBACK, 0)], "estimate": [Addr(LOOPBACK, port_out)]},
    )
    pub = t.publisher("estimate")
    if with_codec:
        decoder = Decoder(Measurement)

        def answer(payload: bytes) -> None:  # the estimator's own decode and encode
            seq, time_s, _i, _v, _t = decoder.decode_fields(payload)
            pub.put(encode_fields(Estimate, seq, time_s, 0.5, "bench", 1.0))

        t.subscribe("measurement", answer)
    else:
        t.subscribe("measurement", pub.put)
    ready.set()
    stop.wait()
    t.close()


class _EchoClient:
    """A blocking client socket for one transport-echo child."""

    def __init__(self, ctx, with_codec: bool, stop, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.settimeout(1.0)
        self.target = (LOOPBACK, port)
        self.ready = ctx.Event()
        self.proc = ctx.Process(
            target=_transport_echo,
            args=(self.target[1], self.sock.getsockname()[1], with_codec, self.ready, stop),
            daemon=True,
        )
        self.proc.start()

    def ping(self, payload: bytes) -> float:
        t0 = time.perf_counter()
        self.sock.sendto(payload, self.target)
        try:
            self.sock.recv(2048)
        except TimeoutError:
            return float("nan")
        return (time.perf_counter() - t0) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=600, help="samples per stage (10 Hz each)")
    ap.add_argument("--models", nargs="+", default=["coulomb", "layout2"])
    ap.add_argument(
        "--program",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="also measure this UDP estimator program (repeatable)",
    )
    ap.add_argument(
        "--no-cold", action="store_true", help="leave out the estimators run with --no-rehearsal"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.rounds < 10:
        ap.error(f"--rounds {args.rounds}: at least 10")
    programs = {}
    for item in args.program:
        name, sep, path = item.partition("=")
        if not sep or not name or not Path(path).is_file():
            ap.error(f"--program {item!r}: expected NAME=PATH of an existing program")
        programs[name] = Path(path).resolve()

    from nodes.bench import UdpPing, _echo_server, _Rows, _rtt_stats
    from nodes.demo import ensure_datasets
    from nodes.launcher import Peer
    from nodes.transport import free_udp_port_base, udp_loopback_args

    work = Path(tempfile.mkdtemp(prefix="bench_udp_path_"))
    ensure_datasets(work / "data", ["test_a"], 0)
    rows = _Rows(work / "data" / "test_a.csv")
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    raw_ready = ctx.Event()
    raw_port = free_udp_port_base()
    raw = ctx.Process(target=_echo_server, args=(raw_port, raw_ready, stop), daemon=True)
    raw.start()
    spin_ready = ctx.Event()
    spin_port = free_udp_port_base()
    ctx.Process(target=_echo_server, args=(spin_port, spin_ready, stop, True), daemon=True).start()
    spin_echo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spin_echo.connect((LOOPBACK, spin_port))
    spin_echo.settimeout(1.0)
    echoes = {
        name: _EchoClient(ctx, with_codec, stop, free_udp_port_base())
        for name, with_codec in (("transport", False), ("codec", True))
    }
    peers, pings = [], {}
    variants = [(m, m, []) for m in args.models]
    variants += [(f"{m}-nospin", m, ["--no-spin"]) for m in args.models]
    if not args.no_cold:
        variants += [(f"{m}-cold", m, ["--no-rehearsal"]) for m in args.models]
    alone = {name for name, _, extra in variants if extra} | set(programs) | {"raw-spin"}
    try:
        for name, model, extra in variants:
            base = free_udp_port_base()
            peer = Peer(
                "estimator",
                ["--model", model, "--no-state", *extra, *udp_loopback_args(base)],
                log_dir=work,
            )
            peers.append(peer)
            pings[name] = base
        for name, path in programs.items():
            base = free_udp_port_base()
            peers.append(
                Peer("estimator", udp_loopback_args(base), log_dir=work, program=[str(path)])
            )
            pings[name] = base
        for peer in peers:
            peer.wait_ready()
        for ev in (raw_ready, spin_ready, *(e.ready for e in echoes.values())):
            if not ev.wait(30):
                print("an echo process did not start", file=sys.stderr)
                return 1
        udp = {m: UdpPing(base, raw_port, rows) for m, base in pings.items()}
        for u in udp.values():
            u.start_run("path")
        first = next(iter(udp.values()))
        stages = [("raw", first.ping_echo)]

        def ping_spin() -> float:
            t0 = time.perf_counter()
            spin_echo.send(rows.payload(0))
            try:
                spin_echo.recv(2048)
            except TimeoutError:
                return float("nan")
            return (time.perf_counter() - t0) * 1e6

        stages += [(name, lambda e=e: e.ping(rows.payload(0))) for name, e in echoes.items()]
        stages += [(m, u.ping_estimator) for m, u in udp.items()]
        stages.append(("raw-spin", ping_spin))
        rtt: dict[str, list[float]] = {name: [] for name, _ in stages}
        slot_s = 0.1 / len(stages)
        print(
            f"bench_udp_path: {args.rounds} samples per stage at 10 Hz "
            f"({args.rounds * 0.1:.0f} s) ...",
            file=sys.stderr,
        )
        t0 = time.perf_counter() + 0.2
        for k in range(args.rounds):
            for j, (name, ping) in enumerate(stages):
                delay = t0 + k * 0.1 + j * slot_s - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                rtt[name].append(ping())
    finally:
        stop.set()
        for peer in peers:
            peer.stop()
    stats = {}
    for name, values in rtt.items():
        s = stats[name] = _rtt_stats(values)  # p50, p99, max, mean, samples (answered)
        s["p90"] = float(np.nanpercentile(values, 90))
        s["sent"] = len(values)
    floor = stats["raw"]["p50"]
    prev = None
    for name, s in stats.items():
        s["ratio_to_raw_p50"] = s["p50"] / floor
        # the chain raw -> transport -> codec -> models; cold models and programs stand alone
        chained = prev is not None and name not in alone
        s["stage_cost_p50_us"] = s["p50"] - stats[prev]["p50"] if chained else None
        if name not in alone:
            prev = name
    if args.json:
        print(json.dumps({"rate_hz": 10, "rounds": args.rounds, "stages": stats}))
    else:
        print(f"{'stage':12s} {'p50':>7s} {'p90':>7s} {'p99':>7s}  {'x raw':>6s}  {'+stage':>7s}")
        for name, s in stats.items():
            extra = "" if s["stage_cost_p50_us"] is None else f"{s['stage_cost_p50_us']:+7.0f}"
            print(
                f"{name:12s} {s['p50']:7.0f} {s['p90']:7.0f} {s['p99']:7.0f}  "
                f"{s['ratio_to_raw_p50']:6.2f}  {extra}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
