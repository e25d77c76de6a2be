"""The shipped estimators of the measured LG 18650HG2 cell: selection, training, held-out table.

Data: Kollmeyer, P., Vidal, C., Naguib, M., Skells, M.: "LG 18650HG2 Li-ion Battery Data and
Example Deep Neural Network xEV SOC Estimator Script", Mendeley Data, doi:10.17632/cp3473x7xv.3,
McMaster University.

    python -m training.lg_hg2 select --data ../shared/data/lg_hg2     # LOCO, 30-50 min a layout
    python -m training.lg_hg2 train --data ../shared/data/lg_hg2      # the shipped models
    python -m training.lg_hg2 table --data ../shared/data/lg_hg2      # held-out results

The split is the plant's (``nodes.plant.identify``): the training files are FIT_CYCLES (25 °C
UDDS, LA92, Mixed1; 10 °C UDDS, HWFET), the held-out files HELD_OUT (25 °C US06, Mixed2; 10 °C
US06). ``select`` scores every candidate of :data:`CANDIDATES` by leave-one-cycle-out over the
training files only: train on four, run closed loop on the fifth with a current-sensor offset
of +30 mA and of −30 mA, and average the RMSE over folds and signs (the max |error| is
reported beside it). The held-out files are never read by ``select`` or ``train``.
``train`` trains each layout with its selected candidate (``selection.json``) on all five
files and writes ``nodes/estimator/models/lg_hg2_layout{1,2}.json``. ``table`` scores the
shipped models, coulomb counting (nominal 3 Ah) and the EKF on the held-out files with offsets
of −30, 0 and +30 mA, and the recovery from a start 0.1 off, into ``docs/results/lg_hg2.json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from nodes.dataset import Dataset, load_csv, with_current_error  # noqa: E402
from nodes.plant.identify import FIT_CYCLES, HELD_OUT  # noqa: E402

log = logging.getLogger(__name__)

#: offsets of the selection and the targets [A] (cell level)
OFFSETS_A = (0.03, -0.03)
#: offsets of the held-out table [A]
TABLE_OFFSETS_A = (-0.03, 0.0, 0.03)
#: current-sensor gains of the held-out table (no offset)
TABLE_GAINS = (0.99, 1.01)
#: candidate settings per layout: loop time constant [s] and replayed records
CANDIDATES = tuple(
    {"loop_tau_s": tau, "synthetic": n}
    for tau in (300.0, 600.0, 1200.0, 2400.0)
    for n in (0, 10, 30)
)
MODELS_DIR = Path(__file__).resolve().parent.parent / "nodes" / "estimator" / "models"
RESULTS_DIR = Path(__file__).resolve().parent.parent / "docs" / "results"


def cycle_path(data_dir: Path, stem: str) -> Path:
    """The drive-cycle file of ``stem`` (e.g. "551_US06") under ``data_dir/drive_cycles``."""
    hits = sorted((Path(data_dir) / "drive_cycles").glob(f"*/{stem}_processed.csv"))
    if len(hits) != 1:
        raise FileNotFoundError(
            f"{stem}: expected one drive-cycle file in {data_dir}, found {hits}"
        )
    return hits[0]


def fit_stems() -> list[str]:
    return [s for stems in FIT_CYCLES.values() for s in stems]


def held_out_stems() -> list[str]:
    return [s for stems in HELD_OUT.values() for s in stems]


def train_layout(layout: int, dss: list[Dataset], cand: dict, seed: int = 0, progress=False):
    """A cell-level model of ``layout`` trained on ``dss`` with candidate ``cand``."""
    from nodes.estimator.narx import layout_architecture
    from training.measured import MeasuredConfig, train_measured
    from training.train import TrainConfig

    arch = layout_architecture(layout, temperature=True)
    cfg = TrainConfig(seed=seed, loop_tau_s=cand["loop_tau_s"], progress=progress)
    return train_measured(arch, dss, cfg, MeasuredConfig(synthetic=cand["synthetic"]))


def closed_loop_errors(
    est, ds: Dataset, offsets_A, initial_soc: float | None = None, gain: float = 1.0
) -> list:
    """[{offset_A, rmse, mape}] of estimator ``est`` (a spec or an object) over ``ds``, the
    current read as ``gain × I + offset``."""
    from nodes.evaluator.offline import evaluate

    out = []
    for off in offsets_A:
        res = evaluate(est, with_current_error(ds, off, gain), initial_soc)
        out.append({"offset_A": off, "rmse": res["rmse"], "mape": res["mape"]})
    return out


def select(data_dir: Path, out: Path, layouts=(1, 2)) -> dict:
    from nodes.estimator.narx import NarxEstimator

    stems = fit_stems()
    dss = {s: load_csv(cycle_path(data_dir, s)) for s in stems}
    result: dict = {"files": stems, "offsets_A": list(OFFSETS_A), "layouts": {}}
    old = json.loads(out.read_text()) if out.exists() else {}
    same = old.get("files") == stems and old.get("offsets_A") == list(OFFSETS_A)
    for layout in layouts:
        rows = []
        done = (
            old.get("layouts", {}).get(f"layout{layout}", {}).get("candidates", []) if same else []
        )
        for cand in CANDIDATES:
            kept = [r for r in done if all(r[k] == v for k, v in cand.items())]
            if kept:  # a selection run stopped half-way resumes where it was
                rows.append(kept[0])
                continue
            t0 = time.perf_counter()
            folds = {}
            for held in stems:
                model = train_layout(layout, [dss[s] for s in stems if s != held], cand)
                folds[held] = closed_loop_errors(NarxEstimator(model), dss[held], OFFSETS_A)
                log.info("layout%d %s fold %s: %s", layout, cand, held, folds[held])
            rmse = float(np.mean([e["rmse"] for f in folds.values() for e in f]))
            mape = float(np.max([e["mape"] for f in folds.values() for e in f]))
            rows.append(
                {
                    **cand,
                    "mean_rmse": rmse,
                    "max_mape": mape,
                    "folds": folds,
                    "seconds": round(time.perf_counter() - t0, 1),
                }
            )
            log.info("layout%d %s: mean RMSE %.4f, max %.4f", layout, cand, rmse, mape)
            best = min(rows, key=lambda r: r["mean_rmse"])
            result["layouts"][f"layout{layout}"] = {
                "candidates": rows,
                "selected": {k: best[k] for k in CANDIDATES[0]},
            }
            _write_selection(out, result)  # after every candidate: a stopped run resumes
    return result


def _write_selection(out: Path, result: dict) -> None:
    """Write the selection, keeping the other layouts' (layouts may be selected apart)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        old = json.loads(out.read_text())
        if old.get("files") == result["files"]:
            result["layouts"] = {**old.get("layouts", {}), **result["layouts"]}
    out.write_text(json.dumps(result, indent=1) + "\n")


def train_shipped(data_dir: Path, selection: Path, layouts=(1, 2), out_dir: Path = MODELS_DIR):
    """Train each layout with its selected candidate on all training files, by ``soc-hil train``
    (so the artifact records the command); returns the artifact paths."""
    from nodes.cli import main as cli

    sel = json.loads(Path(selection).read_text())["layouts"]
    files = [str(cycle_path(data_dir, s)) for s in fit_stems()]
    out = []
    for layout in layouts:
        cand = sel[f"layout{layout}"]["selected"]
        path = Path(out_dir) / f"lg_hg2_layout{layout}.json"
        argv = ["train", "--layout", str(layout), "--data", *files, "--out", str(path)]
        argv += ["--loop-tau-s", f"{cand['loop_tau_s']:g}", "--synthetic", str(cand["synthetic"])]
        if cli(argv) != 0:
            raise RuntimeError(f"soc-hil {' '.join(argv)} failed")
        out.append(path)
    return out


#: the estimators of the held-out table
TABLE_MODELS = ("lg_hg2_layout1", "lg_hg2_layout2", "coulomb", "ekf")
#: targets per temperature: (RMSE, max |error|) [fraction], with ±30 mA offsets
TARGETS = {25.0: (0.01, 0.02), 10.0: (0.015, 0.025)}
#: the wrong start of the recovery column [fraction of SOC]
WRONG_START = 0.1


def table(data_dir: Path, out: Path) -> dict:
    """Held-out results (module docstring) as JSON-able rows, written to ``out``."""
    from nodes.evaluator.offline import evaluate

    rows = []
    for temp, stems in HELD_OUT.items():
        for stem in stems:
            ds = load_csv(cycle_path(data_dir, stem))
            for spec in TABLE_MODELS:
                errs = closed_loop_errors(spec, ds, TABLE_OFFSETS_A)
                gains = [
                    {"gain": g, **closed_loop_errors(spec, ds, (0.0,), gain=g)[0]}
                    for g in TABLE_GAINS
                ]
                soc0 = max(float(ds.soc[0]) - WRONG_START, 0.0)
                rec = evaluate(spec, ds, soc0, tolerance=0.02)
                rows.append(
                    {
                        "file": stem,
                        "temperature_C": temp,
                        "model": spec,
                        "model_id": rec["model_id"],
                        "errors": errs,
                        "gain_errors": gains,
                        "recovery_initial_soc": soc0,
                        "recovery_s": rec["recovery_s"],
                    }
                )
                log.info("%s %s: %s, recovery %s s", stem, spec, errs, rec["recovery_s"])
    result = {
        "offsets_A": list(TABLE_OFFSETS_A),
        "gains": list(TABLE_GAINS),
        "rows": rows,
        "verdict": verdict(rows),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    return result


def verdict(rows: list[dict]) -> list[dict]:
    """Per temperature and NARX model: the targets, met or not, with the measured figures."""
    out = []
    for temp, (t_rmse, t_max) in TARGETS.items():
        for spec in TABLE_MODELS[:2]:
            mine = [r for r in rows if r["temperature_C"] == temp and r["model"] == spec]
            if not mine:
                continue
            signed = [e for r in mine for e in r["errors"] if e["offset_A"] != 0.0]
            rmse, mx = max(e["rmse"] for e in signed), max(e["mape"] for e in signed)

            def mean_rmse(model: str, temp: float = temp) -> float:
                es = [
                    e
                    for r in rows
                    if r["temperature_C"] == temp and r["model"] == model
                    for e in r["errors"]
                    if e["offset_A"] != 0.0
                ]
                return float(np.mean([e["rmse"] for e in es]))

            ours = mean_rmse(spec)
            out.append(
                {
                    "temperature_C": temp,
                    "model": spec,
                    "worst_rmse": rmse,
                    "worst_mape": mx,
                    "mean_rmse": ours,
                    "coulomb_mean_rmse": mean_rmse("coulomb"),
                    "ekf_mean_rmse": mean_rmse("ekf"),
                    "met": bool(
                        rmse <= t_rmse
                        and mx <= t_max
                        and ours < mean_rmse("coulomb")
                        and ours < mean_rmse("ekf")
                    ),
                }
            )
    return out


TABLE_BEGIN = "<!-- lg-hg2:begin"
TABLE_END = "<!-- lg-hg2:end -->"


def markdown(result: dict) -> str:
    """The README block: per held-out file, RMSE / max [%] per estimator and offset."""
    offs = result["offsets_A"]
    head = " | ".join(f"{1000 * o:+.0f} mA" for o in offs)
    head += " | " + " | ".join(f"gain {g:g}" for g in result["gains"])
    lines = [
        f"{TABLE_BEGIN} (generated by: python -m training.lg_hg2 table --update-readme "
        "README.md; do not edit) -->",
        "",
        f"| held-out file | T | estimator | {head} | recovery from −0.1 |",
        "|---|---|---|" + "---|" * (len(offs) + len(result["gains"])) + "---|",
    ]
    for r in result["rows"]:
        cells = " | ".join(
            f"{100 * e['rmse']:.2f} / {100 * e['mape']:.2f}" for e in r["errors"] + r["gain_errors"]
        )
        rec = "never" if r["recovery_s"] is None else f"{r['recovery_s']:.0f} s"
        lines.append(
            f"| {r['file']} | {r['temperature_C']:g} °C | {r['model']} | {cells} | {rec} |"
        )
    lines += [
        "",
        "RMSE / max |error| in % of SOC; gain: the current read ×0.99 / ×1.01, no offset. "
        "Targets (±30 mA):",
        "",
    ]
    for v in result["verdict"]:
        t_rmse, t_max = TARGETS[v["temperature_C"]]
        lines.append(
            f"- {v['model']} at {v['temperature_C']:g} °C: worst RMSE {100 * v['worst_rmse']:.2f} %"
            f" (≤ {100 * t_rmse:g}), worst max {100 * v['worst_mape']:.2f} % (≤ {100 * t_max:g});"
            f" mean RMSE {100 * v['mean_rmse']:.2f} % vs coulomb {100 * v['coulomb_mean_rmse']:.2f}"
            f" % and EKF {100 * v['ekf_mean_rmse']:.2f} %: {'met' if v['met'] else 'NOT met'}"
        )
    lines.append(TABLE_END)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("step", choices=("select", "train", "table"))
    p.add_argument("--data", type=Path, required=True, help="LG HG2 folder (has drive_cycles/)")
    p.add_argument("--layouts", type=int, nargs="+", default=[1, 2], choices=(1, 2))
    p.add_argument(
        "--selection",
        type=Path,
        default=RESULTS_DIR / "lg_hg2_selection.json",
        help="selection file (written by select, read by train)",
    )
    p.add_argument(
        "--table",
        type=Path,
        default=RESULTS_DIR / "lg_hg2.json",
        help="held-out results file (written by table)",
    )
    p.add_argument(
        "--update-readme", type=Path, default=None, help="table: also replace the README block"
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.step == "select":
        select(args.data, args.selection, args.layouts)
        print(args.selection)
    elif args.step == "train":
        for path in train_shipped(args.data, args.selection, args.layouts):
            print(path)
    else:
        from nodes.evaluator.report import replace_marked_block

        result = table(args.data, args.table)
        print(markdown(result))
        if args.update_readme:
            replace_marked_block(args.update_readme, TABLE_BEGIN, TABLE_END, markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
