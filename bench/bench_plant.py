"""Plant speed: pack steps per second (one-step API and whole-series path), dataset generation.

- ``step_per_s``: ``PackModel.step(current_A, dt_s)`` called per sample (the plant peer's path);
- ``simulate_per_s``: ``PackModel.simulate(current_A, dt_s)`` over a whole series;
- ``closed_loop_per_s``: the dataset loop (energy management + BMS limits + pack step);
- ``generate_s``: ``soc-hil datasets`` for all three datasets incl. CSV writing (target < 5 s);
- ``validate_s``: ``soc-hil validate-plant`` on an 8,000-sample measured-like cell file, reading
  the CSV included, no figure (target < 2 s).

Best of ``--repeat`` runs each. Usage: ``python bench/bench_plant.py [--samples N] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nodes.plant.datasets import DATASET_NAMES, PROFILES, generate, simulate_profile
from nodes.plant.pack import PackModel, default_pack_params


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _validate_8000() -> None:
    """Write an 8,000-sample cell file in the measured LG HG2 layout and validate the plant."""
    from nodes.dataset import load_csv
    from nodes.plant.validate import validate_plant

    rng = np.random.default_rng(1)
    n = 8000
    t = np.cumsum(rng.uniform(0.5, 1.1, n)) - 0.5
    i = -np.clip(np.cumsum(rng.normal(0, 0.3, n)), -8, 8)  # the files: discharge < 0
    soc = np.clip(1.0 + np.cumsum(i * np.gradient(t)) / (3600 * 2.78), 0, 1)
    rows = [
        "Timestamp,Time [min],Time [s],Voltage [V],Current [A],Temperature [degC],"
        "Capacity [Ah],Time_diff,Cumulative_Capacity_Ah,SOC [-],Rounded_Time"
    ]
    rows += [
        f"x,{tk / 60:.6f},{tk:.3f},{3.3 + 0.8 * sk:.5f},{ik:.5f},24.0,0,0,0,{sk:.9f},0"
        for tk, ik, sk in zip(t.tolist(), i.tolist(), soc.tolist(), strict=True)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cycle.csv"
        path.write_text("\n".join(rows) + "\n")
        validate_plant(load_csv(path))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=75_320)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    params = default_pack_params()
    rng = np.random.default_rng(0)
    current = np.clip(np.cumsum(rng.normal(0, 3, args.samples)), -95, 95) * 0.3 + 5.0
    cur_list = current.tolist()

    def one_step():
        pack = PackModel(params, 0.6)
        step = pack.step
        for i in cur_list:
            step(i, 0.1)

    def series():
        PackModel(params, 0.6).simulate(current, 0.1)

    t_step = best_of(args.repeat, one_step)
    t_series = best_of(args.repeat, series)
    t_loop = best_of(args.repeat, lambda: simulate_profile(PROFILES["train"], 0))
    n_loop = 75_320
    with tempfile.TemporaryDirectory() as tmp:
        t_gen = best_of(args.repeat, lambda: generate(Path(tmp), seed=0, progress=False))
    total = sum(simulate_profile(PROFILES[n], 0)["time_s"].size for n in DATASET_NAMES)
    t_val = best_of(args.repeat, _validate_8000)
    out = {
        "samples": args.samples,
        "step_per_s": args.samples / t_step,
        "step_us": 1e6 * t_step / args.samples,
        "simulate_per_s": args.samples / t_series,
        "simulate_us": 1e6 * t_series / args.samples,
        "closed_loop_per_s": n_loop / t_loop,
        "generate_s": t_gen,
        "generate_samples": total,
        "generate_target_s": 5.0,
        "validate_s": t_val,
        "validate_target_s": 2.0,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"PackModel.step      : {out['step_per_s']:>12,.0f} steps/s ({out['step_us']:.2f} us)"
        )
        print(
            f"PackModel.simulate  : {out['simulate_per_s']:>12,.0f} steps/s "
            f"({out['simulate_us']:.2f} us)"
        )
        print(f"closed loop (EMS)   : {out['closed_loop_per_s']:>12,.0f} steps/s")
        print(
            f"generate 3 datasets : {t_gen:.2f} s for {total:,} samples "
            f"(target < 5 s: {'ok' if t_gen < 5 else 'MISSED'})"
        )
        print(
            f"validate-plant      : {t_val:.2f} s for 8,000 samples "
            f"(target < 2 s: {'ok' if t_val < 2 else 'MISSED'})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
