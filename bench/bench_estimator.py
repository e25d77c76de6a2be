"""Estimator benchmark: closed-loop step cost of every estimator and training time.

Prints one JSON object. Targets: a NARX closed-loop step < 20 µs; training both layouts
(the shipped settings) < 120 s together on the 2-core reference machine.

  python bench/bench_estimator.py            # step cost only (a few seconds)
  python bench/bench_estimator.py --train    # also time `soc-hil train` for both layouts
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def step_cost_us(spec: str, n: int = 20000, repeats: int = 5) -> dict:
    """Median and best µs per ``step`` over ``repeats`` runs of ``n`` steps."""
    from nodes.estimator import make_estimator

    rng = np.random.default_rng(0)
    cur = np.clip(np.cumsum(rng.normal(0.0, 2.0, n)), -90.0, 90.0).tolist()
    volt = (52.0 - 0.03 * np.asarray(cur)).tolist()
    est = make_estimator(spec)
    runs = []
    for _ in range(repeats + 1):  # the first run warms up caches and is dropped
        est.reset(0.6)
        step = est.step
        t0 = time.perf_counter()
        for i, v in zip(cur, volt, strict=True):
            step(i, v, 25.0, 0.1)
        runs.append((time.perf_counter() - t0) / n * 1e6)
    runs = runs[1:]
    return {"median_us": round(float(np.median(runs)), 2), "best_us": round(min(runs), 2)}


def train_seconds(data: Path) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for layout in (1, 2):
            t0 = time.perf_counter()
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "nodes.cli",
                    "train",
                    "--layout",
                    str(layout),
                    "--data",
                    str(data),
                    "--out",
                    f"{tmp}/l{layout}.json",
                    "--no-progress",
                ],
                check=True,
                capture_output=True,
                cwd=ROOT,
            )
            out[f"layout{layout}_s"] = round(time.perf_counter() - t0, 1)
    out["total_s"] = round(sum(out.values()), 1)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", action="store_true", help="also time the training of both layouts")
    ap.add_argument(
        "--data",
        type=Path,
        default=ROOT / "data" / "train.csv",
        help="training CSV for --train (default data/train.csv)",
    )
    args = ap.parse_args()
    res: dict = {"step": {s: step_cost_us(s) for s in ("layout1", "layout2", "coulomb", "ekf")}}
    res["step_target_us"] = 20.0
    if args.train:
        if not args.data.exists():
            raise SystemExit(f"{args.data} not found: run `soc-hil datasets --out data` first")
        res["train"] = train_seconds(args.data)
        res["train_target_s"] = 120.0
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
