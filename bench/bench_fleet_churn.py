"""10,000 rigs coming and going through one fleet estimator: does anything grow?

Starts ``soc-hil estimator --rig 'churn-*'`` and plays waves of rigs with a stock zenoh client:
each wave starts W rigs, sends each S measurements at 10 Hz, then ends half of them with a run
end and leaves the other half silent (freed by the idle timeout). Prints one JSON line per wave
(the estimator's RSS [MB], rigs known, answered) and a summary: RSS after the first wave and at
the end, and the estimator's own counters. Target: memory follows the rigs alive at once, not
the rigs ever seen.

    python bench/bench_fleet_churn.py                # 20 waves x 500 rigs = 10,000 rigs
    python bench/bench_fleet_churn.py --waves 4 --wave-rigs 200
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from codec import Decoder, Estimate, Measurement, RunControl, encode  # noqa: E402
from nodes.transport import free_tcp_ports  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--waves", type=int, default=20)
    ap.add_argument("--wave-rigs", type=int, default=500)
    ap.add_argument("--samples", type=int, default=20, help="measurements per rig (10 Hz)")
    ap.add_argument("--idle-timeout-s", type=float, default=2.0)
    args = ap.parse_args()
    port = free_tcp_ports(["est"])["est"]
    ep = f"tcp/127.0.0.1:{port}"
    ready = Path(tempfile.mkdtemp()) / "ready"
    est = subprocess.Popen(
        [sys.executable, "-m", "nodes.cli", "-v", "estimator", "--rig", "churn-*", "--no-state",
         "--idle-timeout-s", str(args.idle_timeout_s), "--listen", ep, "--ready-file", str(ready)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    while not ready.exists():
        if est.poll() is not None:
            raise SystemExit(est.stderr.read())
        time.sleep(0.05)
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    session = zenoh.open(conf)
    answered = [0]
    lock = threading.Lock()
    dec = Decoder(Estimate)

    def on_est(sample) -> None:
        dec.decode(sample.payload.to_bytes())
        with lock:
            answered[0] += 1

    sub = session.declare_subscriber("soc-hil/churn-$*/estimator/estimate", on_est)
    block = zenoh.CongestionControl.BLOCK
    time.sleep(0.5)
    lines = []
    for wave in range(args.waves):
        rigs = [f"churn-{wave:03d}-{i:04d}" for i in range(args.wave_rigs)]
        for r in rigs:
            run = RunControl(0, "start", f"run-{r}", "churn", args.samples, 0.1, 0.5)
            session.put(f"soc-hil/{r}/plant/run", encode(run), congestion_control=block)
        for k in range(args.samples):
            t0 = time.monotonic()
            for r in rigs:
                m = Measurement(k, k * 0.1, 10.0, 50.0, 25.0)
                session.put(f"soc-hil/{r}/plant/measurement", encode(m), congestion_control=block)
            time.sleep(max(0.0, 0.1 - (time.monotonic() - t0)))
        for r in rigs[: len(rigs) // 2]:  # the other half falls silent: the idle timeout
            end = RunControl(1, "end", f"run-{r}", "churn", args.samples, 0.1, 0.5)
            session.put(f"soc-hil/{r}/plant/run", encode(end), congestion_control=block)
        time.sleep(args.idle_timeout_s + 1.5)
        with lock:
            line = {
                "wave": wave,
                "rigs_seen": (wave + 1) * args.wave_rigs,
                "answered": answered[0],
                "estimator_rss_mb": round(rss_mb(est.pid), 2),
            }
        lines.append(line)
        print(json.dumps(line), flush=True)
    sub.undeclare()
    session.close()
    est.send_signal(signal.SIGTERM)
    _, err = est.communicate(timeout=30)
    stats = json.loads(err.split("estimator done: ", 1)[1].split(" transport ")[0])
    summary = {
        "rigs": args.waves * args.wave_rigs,
        "expected_answers": args.waves * args.wave_rigs * args.samples,
        "answered": lines[-1]["answered"],
        "rss_after_first_wave_mb": lines[0]["estimator_rss_mb"],
        "rss_last_mb": lines[-1]["estimator_rss_mb"],
        "rss_max_mb": max(x["estimator_rss_mb"] for x in lines),
        "growth_after_first_wave_mb": round(
            lines[-1]["estimator_rss_mb"] - lines[0]["estimator_rss_mb"], 2
        ),
        "estimator": {k: stats[k] for k in ("runs_started", "runs_ended", "expired", "rigs")},
    }
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
