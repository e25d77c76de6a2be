"""Train a NARX SOC estimator (the paper's layout 1 or 2) with Levenberg-Marquardt.

Reads a dataset CSV (``soc-hil datasets``), trains and writes a model artifact (JSON, readable
without torch; see nodes/estimator/artifact.py). Deterministic for a given --seed.
The shipped pack models are reproduced by:

  soc-hil train --layout 1 --data data/train.csv --loop-tau-s 1000 --out layout1.json
  soc-hil train --layout 2 --data data/train.csv --out layout2.json

(bit for bit on the CPU kind they were trained on; elsewhere BLAS rounds otherwise and the
weights differ: docs/estimators.md, "Reproducing the shipped models").

Measured files of one cell (LG HG2 or generic measured CSV; several of them) train a cell-level
model (training/measured.py: the structured method, the current dt-weighted, plus --synthetic
replays of the files' currents through the identified cell model). The shipped cell models come
from python -m training.lg_hg2 (leave-one-cycle-out selection, then this command).

The artifact records the command that made it, with every option that shaped the model and
the data files by name: run it from their folder, adding --out FILE.
"""

from __future__ import annotations

import os

# One BLAS thread: reproducible sums and a fair share of a small shared machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from nodes import paths  # noqa: E402
from nodes.argtypes import finite_float, int_at_least  # noqa: E402
from nodes.errors import UserError  # noqa: E402
from nodes.runtime import check_output_file  # noqa: E402

log = logging.getLogger(__name__)

#: TrainConfig fields settable from the command line: (field, flag, type, help)
TRAIN_OPTIONS = (
    (
        "loop_tau_s",
        "--loop-tau-s",
        finite_float,
        "structured: time constant [s] with which the loop pulls an error back (default 300; "
        "recovery from 0.1 off takes about 1.6×)",
    ),
    (
        "filtered_epochs",
        "--filtered-epochs",
        int,
        "structured: LM epochs on the loop-filtered error (default 100; 0 keeps the pointwise fit)",
    ),
    (
        "replay_copies",
        "--replay",
        int,
        "structured: chunks of the training current replayed through the pack model from other "
        "initial SOC and temperature, as extra records (default 6)",
    ),
    (
        "replay_checks",
        "--replay-checks",
        int,
        "structured: fresh replayed chunks in the early stopping (default 3)",
    ),
    (
        "tau_s",
        "--tau-s",
        finite_float,
        "observer: time constant [s] with which a fed-back SOC error near the truth is pulled back "
        "(default 1000)",
    ),
    (
        "band",
        "--band",
        finite_float,
        "observer: |error| [fraction] beyond which the fast pull acts (default 0.01)",
    ),
    (
        "tau_band_s",
        "--tau-band-s",
        finite_float,
        "observer: time constant [s] of the fast pull (default 400)",
    ),
    (
        "feedback_offset",
        "--feedback-offset",
        finite_float,
        "observer: largest fed-back SOC error trained on [fraction] (default 0.15)",
    ),
    (
        "exact_weight",
        "--exact-weight",
        finite_float,
        "observer: weight of the rows fed back the true SOC (default 1)",
    ),
)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--layout",
        type=int,
        choices=(1, 2),
        required=True,
        help="network layout: 1 (I, V, T; 11 neurons) or 2 (I, V, T and the 500-sample "
        "means of I and V, delays 0:1 / 1:2; 6 neurons); --no-temperature drops T",
    )
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        default=[paths.data_dir() / "train.csv"],
        metavar="CSV",
        help="training dataset CSV (default: ./data/train.csv), or one or more measured files of "
        "one cell",
    )
    parser.add_argument(
        "--synthetic",
        type=int_at_least(0),
        default=None,
        metavar="N",
        help="measured files: replays of their currents through the identified cell model that "
        "the voltage-based SOC is also fitted on (default 10)",
    )
    parser.add_argument("--out", type=Path, required=True, help="artifact to write (.json)")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="random seed (default 0)")
    parser.add_argument(
        "--method",
        choices=("structured", "open-loop", "observer", "closed-loop"),
        default="structured",
        help="structured (default): a coulomb-count neuron plus a voltage-based "
        "SOC fitted by LM, pulling with --loop-tau-s; open-loop: the paper's "
        "teacher forcing; observer: matched feedback perturbation; "
        "closed-loop: observer + LM on closed-loop windows",
    )
    parser.add_argument(
        "--no-temperature",
        action="store_true",
        help="inputs as in the paper (I, V) without the cell temperature",
    )
    parser.add_argument(
        "--hidden", type=int_at_least(1), default=None, help="hidden neurons (layout default)"
    )
    parser.add_argument(
        "--epochs",
        type=int_at_least(0),
        default=None,
        help="LM epoch limit (open-loop: 3000; observer and structured's pointwise stage: 300)",
    )
    parser.add_argument(
        "--closed-loop-epochs",
        type=int_at_least(0),
        default=None,
        help="LM epoch limit of the closed-loop stage (default 30)",
    )
    parser.add_argument(
        "--starts",
        type=int_at_least(1),
        default=1,
        help="fits from independent starts; the one with the best closed-loop "
        "validation (training record and fresh temperature-augmented "
        "copies of it) is kept (default 1)",
    )
    for key, flag, kind, text in TRAIN_OPTIONS:
        parser.add_argument(flag, dest=key, type=kind, default=None, help=text)
    parser.add_argument(
        "--augment-rc",
        action="store_true",
        help="temperature-augmented copies also move the RC-branch voltage",
    )
    parser.add_argument(
        "--jacobian",
        choices=("analytic", "torch"),
        default="analytic",
        help="teacher-forced Jacobian: closed form or torch.func (same values)",
    )
    parser.add_argument(
        "--threads",
        type=int_at_least(1),
        default=1,
        help="torch threads (default 1; more threads sum in another order)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    from nodes.datainput import add_data_args

    add_data_args(parser, sensor=False, scale=False)


#: the methods each method-specific flag applies to (the TRAIN_OPTIONS by their help's prefix)
_OBSERVER = ("observer", "closed-loop")
METHOD_FLAGS: dict[str, tuple[str, ...]] = {
    **{
        key: ("structured",) for key, _f, _k, text in TRAIN_OPTIONS if text.startswith("structured")
    },
    **{key: _OBSERVER for key, _f, _k, text in TRAIN_OPTIONS if text.startswith("observer")},
    "closed_loop_epochs": ("closed-loop",),
}


def check_method_flags(args: argparse.Namespace) -> None:
    """``UserError`` naming a flag that --method (or the data) does not use."""
    flags = {key: flag for key, flag, _k, _t in TRAIN_OPTIONS}
    flags["closed_loop_epochs"] = "--closed-loop-epochs"
    for key, methods in METHOD_FLAGS.items():
        value = getattr(args, key)
        if value is not None and args.method not in methods:
            raise UserError(
                f"{flags[key]} {value:g} does not go with --method {args.method}: it applies to "
                f"--method {' and '.join(methods)} only"
            )
    if args.starts != 1 and args.method == "open-loop":
        raise UserError(
            f"--starts {args.starts} does not go with --method open-loop: it fits from one start"
        )
    if args.jacobian != "analytic" and args.method == "structured":
        raise UserError(
            f"--jacobian {args.jacobian} does not go with --method structured: it applies to the "
            "teacher-forced methods (open-loop, observer, closed-loop) only"
        )
    if args.augment_rc and (args.method == "open-loop" or args.no_temperature):
        why = "--method open-loop" if args.method == "open-loop" else "--no-temperature"
        raise UserError(
            f"--augment-rc does not go with {why}: there are no temperature-augmented copies"
        )


def check_out(path: Path) -> None:
    """``UserError`` naming --out if the artifact could not be written there (checked before
    the training, which takes minutes; save_model makes missing folders)."""
    check_output_file(path, f"bad --out {str(path)!r}", make_folders=True)


def train_command(args: argparse.Namespace) -> str:
    """The ``soc-hil train`` command that reproduces the model: every option that shapes it
    (defaults left out; --out, --no-progress and -v do not shape it, so a rerun adds --out;
    the data files by name, as run from their folder)."""
    names = " ".join(p.name for p in args.data)
    cmd = f"soc-hil train --layout {args.layout} --data {names} --seed {args.seed}"
    if args.synthetic is not None:
        cmd += f" --synthetic {args.synthetic}"
    if args.current_sign:
        cmd += f" --current-sign {args.current_sign}"
    if args.method != "structured":
        cmd += f" --method {args.method}"
    if args.no_temperature:
        cmd += " --no-temperature"
    for flag, value in (
        ("--hidden", args.hidden),
        ("--epochs", args.epochs),
        ("--closed-loop-epochs", args.closed_loop_epochs),
    ):
        if value is not None:
            cmd += f" {flag} {value}"
    if args.starts != 1:
        cmd += f" --starts {args.starts}"
    for key, flag, _kind, _text in TRAIN_OPTIONS:
        if getattr(args, key) is not None:
            cmd += f" {flag} {getattr(args, key):g}"
    if args.augment_rc:
        cmd += " --augment-rc"
    if args.jacobian != "analytic":
        cmd += f" --jacobian {args.jacobian}"
    if args.threads != 1:
        cmd += f" --threads {args.threads}"
    return cmd


#: a trained model whose closed-loop max |error| on its own training data exceeds this is warned of
POOR_FIT_MAPE = 0.05


def _non_finite(d, where: str = "") -> str | None:
    """The dotted key of the first non-finite number in nested dicts/lists ``d`` (None: none)."""
    if isinstance(d, dict):
        items = d.items()
    elif isinstance(d, list | tuple):
        items = enumerate(d)
    else:
        return where if isinstance(d, float) and not math.isfinite(d) else None
    for k, v in items:
        found = _non_finite(v, f"{where}.{k}" if where else str(k))
        if found:
            return found
    return None


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from nodes.datainput import read_data
    from nodes.estimator.artifact import save_model
    from nodes.estimator.narx import layout_architecture
    from training.measured import MeasuredConfig, train_measured
    from training.train import Record, TrainConfig, file_sha256, train_narx

    check_method_flags(args)
    check_out(args.out)
    for path in args.data:
        if path.is_dir():
            raise UserError(f"bad --data {str(path)!r}: a folder, not a file")
        if not path.exists():
            raise UserError(
                f"training data not found: {path} (create it with: soc-hil datasets --out data)"
            )
    torch.set_num_threads(args.threads)
    dss = [read_data(args, "soc-hil train", path=path) for path in args.data]
    levels = {d.level for d in dss}
    cell = levels == {"cell"}
    if not cell and len(dss) > 1:
        raise UserError(
            f"bad --data: {len(dss)} files of level(s) {', '.join(sorted(levels))}: several files "
            "train only a cell-level model (measured files of one cell)"
        )
    if args.synthetic is not None and not cell:
        raise UserError("bad --synthetic: it applies to measured cell-level files only")
    if cell:  # the cell path replays the files' currents (--synthetic) and fits from one start
        for flag, given in (
            ("--replay", args.replay_copies is not None),
            ("--replay-checks", args.replay_checks is not None),
            ("--starts", args.starts != 1),
            ("--augment-rc", args.augment_rc),
        ):
            if given:
                raise UserError(
                    f"{flag} does not go with measured cell-level files: it applies to a pack "
                    "dataset (the cell path replays the files' currents with --synthetic)"
                )
    period_s = float(np.median(np.concatenate([np.diff(d.time_s) for d in dss])))
    tau_s = args.loop_tau_s if args.loop_tau_s is not None else TrainConfig.loop_tau_s
    if args.method == "structured" and tau_s < 2 * period_s:
        raise UserError(
            f"bad --loop-tau-s {tau_s:g}: shorter than two sample periods ({period_s:g} s): the "
            "loop would overshoot at every step"
        )
    duration_s = sum(float(d.time_s[-1] - d.time_s[0]) for d in dss)
    if args.method == "structured" and duration_s < tau_s:
        log.warning(
            "the training data span %.0f s, less than the loop time constant of %g s: the "
            "network cannot learn what the loop passes from so little",
            duration_s,
            tau_s,
        )
    ds = dss[0]
    arch = layout_architecture(args.layout, hidden=args.hidden, temperature=not args.no_temperature)
    overrides: dict = {
        "seed": args.seed,
        "method": args.method,
        "jacobian": args.jacobian,
        "progress": not args.no_progress,
        "starts": args.starts,
        "max_attempts": max(3, args.starts),
        "augment_rc": args.augment_rc,
    }
    if args.epochs is not None:
        overrides[
            {"open-loop": "epochs", "structured": "voltage_epochs"}.get(
                args.method, "observer_epochs"
            )
        ] = args.epochs
    if args.closed_loop_epochs is not None:
        overrides["closed_loop_epochs"] = args.closed_loop_epochs
    for key, _flag, _kind, _text in TRAIN_OPTIONS:
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    try:
        cfg = TrainConfig(**overrides)
    except ValueError as exc:  # TrainConfig names the bad field and value
        raise UserError(str(exc)) from None
    t0 = time.perf_counter()
    if cell:
        data_info = {
            "files": [
                {"file": p.name, "sha256": file_sha256(p), "samples": d.n}
                for p, d in zip(args.data, dss, strict=True)
            ]
        }
        mcfg = MeasuredConfig(**({} if args.synthetic is None else {"synthetic": args.synthetic}))
        try:
            model = train_measured(arch, dss, cfg, mcfg, data_info)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        fits = model.training["train_files_closed_loop"].values()
        fit = {k: max(f[k] for f in fits) for k in ("mape", "mspe")}
    else:
        path = args.data[0]
        data_info = {"file": path.name, "sha256": file_sha256(path), "samples": ds.n}
        try:
            model = train_narx(
                arch,
                ds.time_s,
                Record(ds.current_A, ds.voltage_V, ds.temperature_C, ds.soc, ds.current_true_A),
                cfg,
                data_info,
            )
        except ValueError as exc:  # the data's (check_scaling), as on the cell path
            raise UserError(str(exc)) from None
        fit = model.training["train_record_closed_loop"]
    seconds = time.perf_counter() - t0
    if _non_finite(model.training):  # e.g. an empty test share of a tiny file: nothing to trust
        raise UserError(
            f"too little data to train on ({sum(d.n for d in dss)} samples): the fit's "
            f"{_non_finite(model.training)} is not a number"
        )
    if fit["mape"] > POOR_FIT_MAPE:
        log.warning(
            "the model is poor on its own training data (closed-loop max |error| %.1f %%): "
            "check the data and the options before using it",
            100 * fit["mape"],
        )
    model.training.pop("seconds", None)  # keeps the artifact byte-identical across runs
    model.training["command"] = train_command(args)
    save_model(model, args.out)
    print(
        json.dumps(
            {
                "out": str(args.out),
                "model_id": model.model_id,
                "seconds": round(seconds, 1),
                "train_closed_loop_mape": fit["mape"],
                "train_closed_loop_mspe": fit["mspe"],
            }
        )
    )
    return 0
