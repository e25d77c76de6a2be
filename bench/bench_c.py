"""The generated C estimator against the Python runtime: step cost and memory.

For each model (layout1, layout2, lg_hg2_layout1, lg_hg2_layout2, coulomb): ``soc-hil export-c``
into a temporary folder, build, then

- ``c_ns``: the C step [ns], best of 20 passes over the inputs (libm tanh; target < 500 ns);
- ``c_fast_ns``: the same with the fast tanh (``soc_hil_estimator_fast``);
- ``python_ns``: ``NarxEstimator.step`` / ``CoulombEstimator.step`` over the same inputs [ns],
  best of 3 passes; ``speedup`` = python_ns / c_ns;
- ``flash_B`` (constant data + code) and ``ram_B`` (one state).

Inputs: ``--data CSV`` (default: data/test_a.csv when present, else the program's synthetic
drive-like series). Usage: ``python bench/bench_c.py [--data CSV] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("layout1", "layout2", "lg_hg2_layout1", "lg_hg2_layout2", "coulomb")


def python_ns(spec: str, data: Path | None, level: str, repeat: int = 3) -> float:
    """Best time of one Python step [ns] over ``data`` (a dataset CSV), or 20,000 synthetic
    samples."""
    import numpy as np

    from nodes.dataset import load_csv, sample_dt_s
    from nodes.estimator import make_estimator

    if data is not None:
        ds = load_csv(data)
        rows = list(
            zip(
                ds.current_A.tolist(),
                ds.voltage_V.tolist(),
                ds.temperature_C.tolist(),
                sample_dt_s(ds.time_s).tolist(),
                strict=True,
            )
        )
    else:
        k = np.arange(20_000)
        i = 40.0 * np.sin(1e-3 * k)
        v = 51.2 - 0.01 * i
        rows = list(zip(i.tolist(), v.tolist(), [25.0] * k.size, [0.1] * k.size, strict=True))
    est = make_estimator(spec, level=level)
    best = float("inf")
    for _ in range(repeat):
        est.reset(0.7)
        step = est.step
        t0 = time.perf_counter()
        for r in rows:
            step(*r)
        best = min(best, time.perf_counter() - t0)
    return 1e9 * best / len(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=None, help="dataset CSV of the inputs")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from nodes.estimator.export_c import bench, build, build_estimator, find_cc, write_sources

    cc = find_cc()
    if cc is None:
        print("no C compiler (cc): nothing to measure", file=sys.stderr)
        return 1
    data = args.data
    if data is None and (ROOT / "data" / "test_a.csv").is_file():
        data = ROOT / "data" / "test_a.csv"
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in MODELS:
            est = build_estimator(spec, "pack", None)
            # the pack inputs suit the pack models; cell models get the synthetic cell series
            on = data if est.level == "pack" else None
            d = Path(tmp) / spec
            write_sources(est, d)
            c = bench(build(d, cc), on)
            row = {
                "model": est.model_id,
                "c_ns": c["ns_per_step"],
                "python_ns": python_ns(spec, on, est.level),
                "flash_B": c["const_bytes"],
                "ram_B": c["state_bytes"],
                "inputs": str(on) if on else "synthetic",
            }
            if spec != "coulomb":
                row["c_fast_ns"] = bench(build(d, cc, fast_tanh=True), on)["ns_per_step"]
            row["speedup"] = row["python_ns"] / row["c_ns"]
            results.append(row)
    if args.json:
        print(json.dumps(results))
        return 0
    print(f"{'model':24} {'C ns':>8} {'C fast ns':>10} {'Python ns':>10} {'speedup':>8} "
          f"{'const B':>8} {'RAM B':>7}")  # fmt: skip
    for r in results:
        fast = f"{r['c_fast_ns']:.0f}" if "c_fast_ns" in r else "-"
        print(
            f"{r['model']:24} {r['c_ns']:8.0f} {fast:>10} {r['python_ns']:10.0f} "
            f"{r['speedup']:8.0f} {r['flash_B']:8d} {r['ram_B']:7d}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
