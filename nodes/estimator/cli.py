"""Run an SOC estimator offline ("simulation") over a dataset and print its accuracy.

Metrics as the paper defines them: MSPE = mean squared error (eq. 8), MAPE = maximum absolute
error (eq. 9), plus RMSE and MAE; SOC as a fraction. The estimator starts from --initial-soc
(default: the dataset's first reference SOC); with a wrong start, the time until the estimate
is within 2 % of the reference for good is reported too. For a NARX network, the closed loop
linearised along the reference path is reported as well: the time constant with which it pulls
an error back and the offset it settles at (see ``nodes.estimator.narx.loop_diagnostics``).

  soc-hil evaluate --model layout2 --data data/test_a.csv
  soc-hil evaluate --model ekf --data data/test_b.csv --initial-soc 0.7 --json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True,
                        help="model artifact path, or coulomb | ekf | layout1 | layout2")
    parser.add_argument("--data", type=Path, required=True, help="dataset CSV")
    parser.add_argument("--initial-soc", type=float, default=None,
                        help="initial SOC (fraction) the estimator starts from "
                             "(default: the first reference SOC)")
    parser.add_argument("--tolerance", type=float, default=0.02,
                        help="error band [fraction] of the recovery time (default 0.02)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (keys mspe, mape, rmse, mae, samples, …)")


def evaluate(spec: str, data: Path, initial_soc: float | None = None,
             tolerance: float = 0.02) -> dict:
    """Metrics of estimator ``spec`` over dataset ``data`` (see the module docstring)."""
    from nodes.estimator import make_estimator, run_offline
    from nodes.estimator.narx import NarxEstimator, loop_diagnostics
    from nodes.evaluator.metrics import recovery_time_s, soc_metrics
    from nodes.plant.datasets import load_csv

    if not Path(data).exists():
        raise FileNotFoundError(f"dataset not found: {data}")
    ds = load_csv(data)
    est = make_estimator(spec)
    soc0 = float(ds.soc[0]) if initial_soc is None else float(initial_soc)
    soc_est = run_offline(est, ds.current_A, ds.voltage_V, ds.temperature_C, ds.time_s, soc0)
    out = soc_metrics(ds.soc, soc_est)
    rec = recovery_time_s(ds.time_s, ds.soc, soc_est, tolerance)
    out.update({
        "model": est.name,
        "model_id": est.model_id,
        "data": str(data),
        "initial_soc": soc0,
        "initial_error": soc0 - float(ds.soc[0]),
        "recovery_s": rec if math.isfinite(rec) else None,
        "tolerance": tolerance,
    })
    if isinstance(est, NarxEstimator):
        out.update(loop_diagnostics(est.model, ds.current_A, ds.voltage_V, ds.temperature_C,
                                    ds.soc, ds.sample_period_s))
    return out


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise ValueError(f"--tolerance must be a positive number, got {args.tolerance}")
    res = evaluate(args.model, args.data, args.initial_soc, args.tolerance)
    if args.json:
        print(json.dumps(res))
        return 0
    rec = res["recovery_s"]
    print(f"model     {res['model']} ({res['model_id']})")
    print(f"data      {res['data']} ({res['samples']} samples), initial SOC "
          f"{res['initial_soc']:.4f} (error {res['initial_error']:+.4f})")
    print(f"MSPE      {res['mspe']:.3e}")
    print(f"MAPE      {100 * res['mape']:.3f} %  (max |error|)")
    print(f"RMSE      {100 * res['rmse']:.3f} %")
    print(f"MAE       {100 * res['mae']:.3f} %")
    print(f"recovery  {'never' if rec is None else f'{rec:.1f} s'} "
          f"(|error| ≤ {100 * res['tolerance']:g} % for good)")
    if "loop_time_constant_s" in res:
        print(f"loop      time constant {res['loop_time_constant_s']:.0f} s, settles at "
              f"{100 * res['loop_settling_offset']:+.3f} % (linearised along the reference)")
    return 0
