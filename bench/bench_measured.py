"""Measured-cell paths: training both cell layouts, and evaluating an 8,000-sample measured file.

- ``train_s``: ``soc-hil train`` of lg_hg2_layout1 and lg_hg2_layout2 on the five training
  cycles with their selected settings (``python -m training.lg_hg2 train``, into a temporary
  folder; needs ``../shared/data/lg_hg2``; target < 300 s for both);
- ``evaluate_s``: ``soc-hil evaluate`` of each shipped cell model (and coulomb, ekf) on the first
  8,000 rows of a measured LG HG2 file, reading the file included (target < 1 s each).

Usage: ``python bench/bench_measured.py [--data ../shared/data/lg_hg2] [--no-train] [--json]``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "lg_hg2"


def _excerpt(data: Path, out: Path, rows: int = 8000) -> Path:
    src = data / "drive_cycles" / "25degC" / "551_Mixed2_processed.csv"
    lines = src.read_text().splitlines()[: rows + 1]
    out.write_text("\n".join(lines) + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--no-train", action="store_true", help="skip the training benchmark")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from nodes.cli import main as cli

    res: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        f = _excerpt(args.data, tmp / "m8000.csv")
        for model in ("lg_hg2_layout1", "lg_hg2_layout2", "coulomb", "ekf"):
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                rc = cli(["evaluate", "--model", model, "--data", str(f), "--json"])
            res[f"evaluate_s_{model}"] = round(time.perf_counter() - t0, 3)
            assert rc == 0
        if not args.no_train:
            from training.lg_hg2 import RESULTS_DIR, train_shipped

            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                train_shipped(args.data, RESULTS_DIR / "lg_hg2_selection.json", (1, 2), tmp)
            res["train_s_both_layouts"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(res) if args.json else "\n".join(f"{k:32s} {v}" for k, v in res.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
