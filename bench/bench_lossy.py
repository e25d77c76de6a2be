"""Lockstep over a lossy UDP link: the adaptive resend timer against a clean link.

Plant, estimator (layout 2) and evaluator as processes on loopback; between plant and
estimator, both ways, the impairing relay of ``nodes.relay`` (seeded). Prints, for a clean
link and for ``--drop`` / ``--duplicate`` (default 5 % / 2 %): the wall time of a
``--samples``-sample lockstep run (default 2,000; target over the lossy link < 10 s), the
resends, the lost samples (0), whether HIL equals the simulation, and the slow-down factor.

Usage: ``python bench/bench_lossy.py [--samples 2000] [--drop 0.05] [--duplicate 0.02]``
(needs data/test_a.csv: ``soc-hil datasets``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lockstep(data: Path, samples: int, drop: float, duplicate: float, tmp: Path) -> dict:
    """One lockstep run through the relays; the plant's statistics and the HIL row."""
    from nodes.launcher import Peer
    from nodes.relay import ImpairingRelay
    from nodes.transport import free_udp_port_base

    base = free_udp_port_base()
    udp = ["--transport", "udp", "--udp-port-base", str(base)]
    out, stats = tmp / f"run-{drop}", tmp / f"plant-{drop}.json"
    kw = {"drop": drop, "duplicate": duplicate}
    with (
        ImpairingRelay(("127.0.0.1", base), seed=1, **kw) as to_est,
        ImpairingRelay(("127.0.0.1", base + 20), seed=2, **kw) as to_plant,
    ):
        ev = Peer("evaluator", ["--out", str(out), "--runs", "1", "--model", "layout2", *udp],
                  log_dir=tmp)  # fmt: skip
        ev.wait_ready()
        est = Peer("estimator", ["--model", "layout2", "--no-state", *udp,
                                 "--udp-peer", f"estimate=127.0.0.1:{to_plant.address[1]}",
                                 "--udp-peer", f"estimate=127.0.0.1:{base + 11}"],
                   log_dir=tmp)  # fmt: skip
        est.wait_ready()
        plant = Peer("plant", ["--data", str(data), "--pace", "lockstep", "--limit", str(samples),
                               "--no-progress", "--stats-json", str(stats), *udp,
                               "--udp-peer", f"measurement=127.0.0.1:{to_est.address[1]}",
                               "--udp-peer", f"measurement=127.0.0.1:{base + 13}"],
                     log_dir=tmp)  # fmt: skip
        try:
            if plant.wait(600) != 0:
                raise SystemExit(f"plant failed: {plant.tail()}")
            ev.wait(120)
        finally:
            est.stop()
            ev.stop()
    hil = next(
        r for r in json.loads((out / "summary.json").read_text())["runs"] if r["mode"] == "hil"
    )
    return {"plant": json.loads(stats.read_text()), "hil": hil}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--drop", type=float, default=0.05)
    p.add_argument("--duplicate", type=float, default=0.02)
    p.add_argument("--data", type=Path, default=ROOT / "data" / "test_a.csv")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if not args.data.is_file():
        print(f"{args.data} not found: run `soc-hil datasets` first", file=sys.stderr)
        return 1
    rows = []
    with tempfile.TemporaryDirectory(prefix="soc-hil-lossy-") as tmp:
        for drop, dup in ((0.0, 0.0), (args.drop, args.duplicate)):
            r = lockstep(args.data, args.samples, drop, dup, Path(tmp))
            rows.append(
                {
                    "drop": drop,
                    "duplicate": dup,
                    "wall_s": r["plant"]["wall_s"],
                    "resent": r["plant"]["resent"],
                    "lost": r["hil"]["lost"],
                    "identical_to_sim": r["hil"]["identical_to_sim"],
                    "rtt_p50_us": r["plant"]["rtt_us"]["p50"],
                }
            )
    rows[1]["slowdown"] = rows[1]["wall_s"] / rows[0]["wall_s"]
    if args.json:
        print(json.dumps(rows))
        return 0
    for r in rows:
        print(
            f"drop {100 * r['drop']:4.1f} %  dup {100 * r['duplicate']:4.1f} %: "
            f"{r['wall_s']:6.2f} s for {args.samples} samples, {r['resent']} resends, "
            f"{r['lost']} lost, HIL = sim: {r['identical_to_sim']}"
            + (f", {r['slowdown']:.1f}x the clean link" if "slowdown" in r else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
