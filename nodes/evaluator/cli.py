"""Run an SOC estimator offline ("simulation") over a dataset and print its accuracy.

Metrics as the paper defines them: MSPE = mean squared error (eq. 8), MAPE = maximum absolute
error (eq. 9), plus RMSE and MAE; SOC as a fraction. The estimator starts from --initial-soc
(default: the dataset's first reference SOC); with a wrong start, the time until the estimate
is within the tolerance of the reference for good is reported too. For a NARX network, the
closed loop linearised along the reference path is reported as well: the time constant with
which it pulls an error back and the offset it settles at.

The data file may be a dataset CSV (pack level), a measured LG HG2 drive cycle or a generic
measured CSV (cell or pack level, see README "Measured data"). The estimator must be of the
file's level: a pack model on a cell file (or the reverse) is an error unless --scale-to moves
the file to the model's level. coulomb and ekf take the file's level (coulomb counts with the
nominal capacity: 25 Ah pack, 3 Ah cell). --current-offset-A / --current-gain perturb the
current the estimator sees, never the reference.

  soc-hil evaluate --model layout2 --data data/test_a.csv
  soc-hil evaluate --model ekf --data data/test_b.csv --initial-soc 0.7 --json
  soc-hil evaluate --model lg_hg2_layout2 --data 551_US06_processed.csv --current-offset-A 0.03
  soc-hil evaluate --model layout2 --data data/test_a.csv --estimates-out layout2_test_a.csv

--estimates-out writes the estimate series with the inputs exactly as the estimator got them
(current with sensor errors, each sample's dt), so any other implementation (the generated C
of `soc-hil export-c`: `soc_hil_estimator --replay FILE.csv`) can be compared with it.
"""

from __future__ import annotations

import argparse
import json

from nodes.argtypes import existing_file, fraction, open_fraction
from nodes.datainput import add_data_args, read_data, warn_coverage
from nodes.errors import UserError
from nodes.runtime import check_output_file


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        required=True,
        metavar="SPEC",
        help="model artifact path, or coulomb | ekf | layout1 | layout2 | lg_hg2_layout1 | "
        "lg_hg2_layout2",
    )
    parser.add_argument(
        "--data",
        type=existing_file,
        required=True,
        metavar="CSV",
        help="dataset CSV (soc-hil datasets) or a measured file (LG HG2 or generic measured CSV)",
    )
    add_data_args(parser)
    parser.add_argument(
        "--initial-soc",
        type=fraction,
        default=None,
        metavar="X",
        help="initial SOC (fraction) the estimator starts from (default: the first reference SOC)",
    )
    parser.add_argument(
        "--tolerance",
        type=open_fraction,
        default=0.02,
        metavar="X",
        help="error band [fraction] of the recovery time (default 0.02)",
    )
    parser.add_argument(
        "--estimates-out",
        default=None,
        metavar="FILE.csv",
        help="also write the estimate series: time_s, dt_s, current_A (as the estimator saw "
        "it), voltage_V, temperature_C, soc (reference), soc_estimate",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (keys mspe, mape, rmse, mae, samples, …)",
    )


def run(args: argparse.Namespace) -> int:
    from nodes.estimator import make_estimator
    from nodes.evaluator.offline import evaluate

    ds = read_data(args, "soc-hil evaluate")
    try:
        est = make_estimator(args.model, level=ds.level)
    except (ValueError, FileNotFoundError) as exc:  # unknown name, bad or missing artifact
        raise UserError(f"bad --model {args.model!r}: {exc}") from None
    if est.level != ds.level:
        ds = read_data(args, f"model {est.model_id}", level=est.level)
    warn_coverage(est, ds)
    if args.estimates_out:  # before the work: a folder that is not there fails at once
        check_output_file(args.estimates_out, f"bad --estimates-out {args.estimates_out!r}")
    # anything raised from here on is not the user's mistake
    res = evaluate(est, ds, args.initial_soc, args.tolerance, keep_series=True)
    soc = res.pop("soc_estimate")
    res["data"] = str(args.data)
    if args.estimates_out:
        try:
            write_estimates(args.estimates_out, ds, soc)
        except OSError as exc:
            raise UserError(f"bad --estimates-out {args.estimates_out!r}: {exc}") from None
        res["estimates_out"] = str(args.estimates_out)
    if args.json:
        print(json.dumps(res, allow_nan=False))
        return 0
    rec = res["recovery_s"]
    print(f"model     {res['model']} ({res['model_id']})")
    print(
        f"data      {res['data']} ({res['samples']} samples), initial SOC "
        f"{res['initial_soc']:.4f} (error {res['initial_error']:+.4f})"
    )
    print(f"MSPE      {res['mspe']:.3e}")
    print(f"MAPE      {100 * res['mape']:.3f} %  (max |error|)")
    print(f"RMSE      {100 * res['rmse']:.3f} %")
    print(f"MAE       {100 * res['mae']:.3f} %")
    print(
        f"recovery  {'never' if rec is None else f'{rec:.1f} s'} "
        f"(|error| ≤ {100 * res['tolerance']:g} % for good)"
    )
    if "loop_time_constant_s" in res:
        tau, offset = res["loop_time_constant_s"], res["loop_settling_offset"]
        print(
            f"loop      time constant {'n/a' if tau is None else f'{tau:.0f} s'}, settles at "
            f"{'n/a' if offset is None else f'{100 * offset:+.3f} %'} "
            "(linearised along the reference)"
        )
    return 0


#: columns of ``--estimates-out`` (what the generated C's ``--replay`` reads)
ESTIMATES_COLUMNS = (
    "time_s",
    "dt_s",
    "current_A",
    "voltage_V",
    "temperature_C",
    "soc",
    "soc_estimate",
)


def write_estimates(path, ds, soc_estimate) -> None:
    """Write the estimate series of ``ds`` as CSV (:data:`ESTIMATES_COLUMNS`), atomically.

    ``current_A`` is what the estimator saw (sensor errors included), ``dt_s`` the step it was
    given (``sample_dt_s``), ``soc`` the reference; floats as Python's shortest round-trip repr,
    so another implementation replaying the file gets the same inputs bit for bit.
    """
    import os
    from pathlib import Path

    import numpy as np

    from nodes.dataset import sample_dt_s

    est = np.asarray(soc_estimate, dtype=np.float64).reshape(-1)
    if est.size != ds.n:
        raise ValueError(f"{est.size} estimates for {ds.n} samples")
    cols = [
        ds.time_s,
        sample_dt_s(ds.time_s),
        ds.current_A,
        ds.voltage_V,
        ds.temperature_C,
        ds.soc,
        est,
    ]
    rows = zip(*(c.tolist() for c in cols), strict=True)
    lines = "".join(",".join(map(repr, r)) + "\n" for r in rows)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(",".join(ESTIMATES_COLUMNS) + "\n" + lines)
    os.replace(tmp, path)
