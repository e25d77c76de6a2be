"""Generate the training and test datasets: DIR/train.csv (7532 s), DIR/test_a.csv
(charge-depleting WLTC 3a), DIR/test_b.csv (charge-sustaining WLTC 3b), 10 Hz, 25 degC ambient,
plus DIR/datasets.json (seed, initial SOC, ranges). Deterministic for a given --seed.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from nodes import paths
from nodes.argtypes import int_at_least


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=paths.data_dir(), help="output folder (default: ./data)"
    )
    parser.add_argument(
        "--seed",
        type=int_at_least(0),
        default=0,
        help="seed of the current-sensor error (default: 0)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from nodes.plant.datasets import generate

    t0 = time.perf_counter()
    written = generate(args.out, seed=args.seed, progress=not args.no_progress)
    for name, path in written.items():
        print(f"{name}: {path}")
    print(f"generated in {time.perf_counter() - t0:.2f} s")
    return 0
