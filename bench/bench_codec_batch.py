"""Cost of the batch wire messages (codec.batch): encode and decode of one tick of N rigs.

Best of ``--repeat`` calls each, for a ``measurement_batch`` (with one run start and one end)
and an ``estimate_batch`` of ``--rows`` rows; prints JSON (milliseconds) and the cost per row
[ns]. Measured on a 2-core VM at 10,000 rows: 0.02-0.3 ms each (docs/fleet.md); a per-row Python
loop would take 5 ms or more.

    python bench/bench_codec_batch.py [--rows 10000] [--repeat 30]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from codec.batch import (  # noqa: E402
    BatchStart,
    EstimateBatch,
    MeasurementBatch,
    decode_estimate_batch,
    decode_measurement_batch,
    encode_batch,
)


def messages(n: int, seed: int = 0) -> tuple[MeasurementBatch, EstimateBatch]:
    """A measurement batch of `n` rigs (one start, one end) and its answer, values seeded."""
    rng = np.random.default_rng(seed)
    slot = np.arange(n, dtype=np.uint32)
    sample = rng.integers(0, 2**40, n, dtype=np.uint64)
    time_s = rng.uniform(0.0, 1e4, n)
    start = BatchStart(
        slot=0, rig="fleet-0000", run_id="run-0", dataset="test_b", samples=75_320,
        sample_period_s=0.1, initial_soc=0.8, level="pack",
    )  # fmt: skip
    m = MeasurementBatch(
        seq=12, slot=slot, sample=sample, time_s=time_s, current_A=rng.normal(5.0, 30.0, n),
        voltage_V=rng.uniform(44.0, 56.0, n), temperature_C=rng.uniform(10.0, 40.0, n),
        starts=(start,), ends=(1,),
    )  # fmt: skip
    e = EstimateBatch(
        seq=12, model="layout2:3f2a9c1e", compute_us=812.5, slot=slot, sample=sample,
        time_s=time_s, soc=rng.uniform(0.0, 1.0, n), dropped=0,
    )  # fmt: skip
    return m, e


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rows", type=int, default=10_000, help="rigs in one tick (default 10000)")
    p.add_argument("--repeat", type=int, default=30, help="best of N calls (default 30)")
    args = p.parse_args(argv)
    if args.rows < 0 or args.repeat < 1:
        p.error(f"bad --rows {args.rows} or --repeat {args.repeat}: expected >= 0 and >= 1")
    m, e = messages(args.rows)
    data_m, data_e = encode_batch(m), encode_batch(e)
    calls = {
        "encode_measurement_batch": lambda: encode_batch(m),
        "decode_measurement_batch": lambda: decode_measurement_batch(data_m),
        "encode_estimate_batch": lambda: encode_batch(e),
        "decode_estimate_batch": lambda: decode_estimate_batch(data_e),
    }
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(args.repeat):
        for name, f in calls.items():
            t0 = time.perf_counter()
            f()
            best[name] = min(best[name], time.perf_counter() - t0)
    out = {
        "rows": args.rows,
        "bytes": {"measurement_batch": len(data_m), "estimate_batch": len(data_e)},
        "best_ms": {k: round(v * 1e3, 4) for k, v in best.items()},
        "ns_per_row": {k: round(v * 1e9 / max(args.rows, 1), 2) for k, v in best.items()},
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
