"""The paper's HIL experiment on this machine, in one command.

Generates (or reuses) test A and test B in --data-dir, starts the evaluator, an estimator per
layout and a plant per dataset as separate OS processes connected over Zenoh on loopback (or raw
UDP with --transport udp), runs both shipped NARX layouts on both datasets (lockstep by default),
lets the evaluator rerun the same estimators offline, and prints the paper's Table 5
(simulation vs HIL, MSPE and MAPE, the paper's figures beside ours). Writes
./recordings/<run>/summary.json (8 rows: 2 layouts x 2 datasets x sim/hil), the rerun
recordings, report.md and figures (with matplotlib), with --mf4 each recording as MDF4 too; peer
logs go to ./recordings/<run>/logs/.

Measured files run the same way, at cell level: --datasets names files of --data-dir (NAME.csv,
or the one NAME*.csv below it), e.g. the LG HG2 drive cycles with a cell-level model. Every
estimator must be of the files' level (checked before anything starts; --scale-to moves the
files by the I/Q rule); the current-sensor flags go to the plants.

Examples:
  soc-hil demo
  soc-hil demo --transport udp
  soc-hil demo --pace 50x --layouts layout2 --datasets test_b
  soc-hil demo --data-dir ../shared/data/lg_hg2 --datasets 551_US06 567_US06 \
      --layouts lg_hg2_layout2 --current-offset-A 0.03
  soc-hil export-c --model layout2 --out build/c_layout2
  soc-hil demo --transport udp --layouts layout2 \
      --estimator-program layout2=build/c_layout2/soc_hil_estimator
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from nodes import paths
from nodes.argtypes import int_at_least, pace
from nodes.datainput import add_data_args, read_data, warn_coverage
from nodes.errors import UserError
from nodes.evaluator.report import text_table5, write_report
from nodes.evaluator.summary import load_summary, write_summary
from nodes.launcher import LocalRig, Peer
from nodes.runtime import Pace

log = logging.getLogger(__name__)

DATASETS = ("test_a", "test_b")
LAYOUTS = ("layout1", "layout2")


class _term_as_interrupt:
    """While alive, SIGTERM raises KeyboardInterrupt in the main thread (as Ctrl-C does);
    `restore` puts the previous handler back. Off the main thread it does nothing."""

    def __init__(self) -> None:
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._raise)

    @staticmethod
    def _raise(*_: object) -> None:
        raise KeyboardInterrupt

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
            self._previous = None


def _plant_entry(layout: str, dataset: str, stats_path: Path, **extra) -> dict:
    """summary.json's ``plant`` entry of one run: its plant's ``--stats-json``, named."""
    return {"layout": layout, "dataset": dataset, **json.loads(stats_path.read_text()), **extra}


def find_dataset(data_dir: Path, name: str) -> Path:
    """``data_dir/NAME.csv``, else the one ``NAME*.csv`` anywhere below ``data_dir`` (measured
    files such as ``drive_cycles/25degC/551_US06_processed.csv``); the first path if neither."""
    direct = data_dir / f"{name}.csv"
    if direct.exists() or not data_dir.is_dir():
        return direct
    hits = sorted(data_dir.rglob(f"{name}*.csv"))
    if len(hits) > 1:
        raise UserError(
            f"bad --datasets entry {name!r}: {len(hits)} files match in {data_dir} "
            f"({', '.join(str(h.relative_to(data_dir)) for h in hits[:4])}"
            f"{', ...' if len(hits) > 4 else ''}); name one"
        )
    return hits[0] if hits else direct


def ensure_datasets(data_dir: Path, names: tuple[str, ...], seed: int) -> dict[str, Path]:
    """Paths of the named datasets, generated with `seed` if any is missing."""
    from nodes.plant.datasets import DATASET_NAMES, generate

    files = {n: find_dataset(data_dir, n) for n in names}
    missing = [n for n, p in files.items() if not p.exists()]
    unknown = [n for n in missing if n not in DATASET_NAMES]
    if unknown:
        raise UserError(
            f"dataset {unknown[0]!r} not found at {files[unknown[0]]} (generated "
            f"datasets are {', '.join(DATASET_NAMES)})"
        )
    if missing:
        # only into a folder of its own: never among a user's (e.g. measured) files
        ours = not data_dir.exists() or (data_dir / "datasets.json").exists()
        if not ours and data_dir.is_dir() and not any(data_dir.rglob("*.csv")):
            ours = True
        if not ours:
            raise UserError(
                f"dataset {missing[0]!r} not found in {data_dir}, which holds other files: "
                f"the generated datasets go to a new or empty folder or one of `soc-hil "
                f"datasets` (run `soc-hil datasets --out DIR` and pass --data-dir DIR)"
            )
        print(f"generating datasets in {data_dir} (seed {seed}) ...", file=sys.stderr)
        generate(data_dir, seed=seed)
    return files


def git_commit() -> str | None:
    """The short commit of the checkout this package runs from (None when installed)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--transport", choices=("zenoh", "udp"), default="zenoh")
    parser.add_argument(
        "--pace",
        type=pace,
        default=Pace.parse("lockstep"),
        help="lockstep (default) | realtime (10 Hz: a test runs ~40 min) | Nx",
    )
    parser.add_argument(
        "--data-dir",
        default=None,
        metavar="DIR",
        help="where test_a.csv / test_b.csv are (generated if missing; default: ./data), or "
        "a folder of measured files",
    )
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="dataset seed if generated")
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="run folder (default: ./recordings/<date-time>)"
    )
    parser.add_argument(
        "--layouts",
        nargs="+",
        default=list(LAYOUTS),
        metavar="MODEL",
        help="estimators to run (default: layout1 layout2; also lg_hg2_layout1, lg_hg2_layout2, "
        "coulomb, ekf, or artifact paths)",
    )
    parser.add_argument(
        "--datasets",
        nargs="+",
        default=list(DATASETS),
        metavar="NAME",
        help="datasets of --data-dir to run (default: test_a test_b; measured: e.g. 551_US06)",
    )
    parser.add_argument(
        "--limit",
        type=int_at_least(2),
        default=None,
        metavar="N",
        help="send only the first N samples of each dataset",
    )
    parser.add_argument("--no-record", action="store_true", help="no rerun recordings")
    parser.add_argument(
        "--mf4",
        action="store_true",
        help="the evaluator also writes each recording as <layout>_<dataset>.mf4 (MDF4, asammdf)",
    )
    parser.add_argument(
        "--estimator-program",
        action="append",
        default=[],
        metavar="MODEL=PROGRAM",
        help="--transport udp: run PROGRAM (a soc_hil_estimator built by soc-hil export-c "
        "--model MODEL) as the estimator of MODEL instead of soc-hil estimator (repeatable)",
    )
    parser.add_argument("--no-report", action="store_true", help="no report.md / figures")
    parser.add_argument(
        "--low-latency",
        action="store_true",
        help="run the peers with --low-latency (PM QoS; needs root)",
    )
    add_data_args(parser)


def check_levels(args: argparse.Namespace, files: dict[str, Path]) -> list[str]:
    """The plants' data flags, after checking that every file can be read and every estimator
    runs at its level (``UserError`` naming the file or the model otherwise)."""
    from nodes.estimator import make_estimator

    for path in files.values():
        ds = read_data(args, "soc-hil demo", path=path, flag="--datasets")
        for spec in args.layouts:
            try:
                est = make_estimator(spec, level=ds.level)
            except (ValueError, FileNotFoundError) as exc:
                raise UserError(f"bad --layouts {spec!r}: {exc}") from None
            if est.level != ds.level:
                read_data(args, f"model {est.model_id}", est.level, path=path, flag="--datasets")
            warn_coverage(est, ds)
    flags = []
    if args.current_sign:
        flags += ["--current-sign", args.current_sign]
    if args.scale_to:
        flags += ["--scale-to", args.scale_to, "--cell-capacity-Ah", repr(args.cell_capacity_Ah)]
    if args.current_offset_A:
        flags += ["--current-offset-A", repr(args.current_offset_A)]
    if args.current_gain != 1.0:
        flags += ["--current-gain", repr(args.current_gain)]
    return flags


def estimator_programs(args: argparse.Namespace) -> dict[str, Path]:
    """MODEL -> generated estimator program of --estimator-program, each checked to be built
    from MODEL (``UserError`` naming the bad entry otherwise)."""
    from nodes.estimator import make_estimator

    out: dict[str, Path] = {}
    for item in args.estimator_program:
        model, sep, prog = item.partition("=")
        what = f"bad --estimator-program {item!r}"
        if not sep or not model or not prog:
            raise UserError(f"{what}: expected MODEL=PROGRAM")
        if args.transport != "udp":
            raise UserError(f"{what}: a generated estimator speaks raw UDP: add --transport udp")
        if model not in args.layouts:
            raise UserError(f"{what}: {model} is not one of --layouts {' '.join(args.layouts)}")
        path = Path(prog)
        try:
            proc = subprocess.run(
                [str(path), "--model-id"], capture_output=True, text=True, timeout=10
            )
        except OSError as exc:
            raise UserError(f"{what}: cannot run it: {exc}") from None
        got = proc.stdout.split()[0] if proc.returncode == 0 and proc.stdout.split() else None
        try:
            want = make_estimator(model).model_id
        except (ValueError, FileNotFoundError) as exc:
            raise UserError(f"{what}: {exc}") from None
        if got is None:
            raise UserError(
                f"{what}: `{path} --model-id` names no model: not a program of "
                f"`soc-hil export-c --model {model}`"
            )
        if got != want:
            raise UserError(f"{what}: it is the estimator {got}, not {want}")
        out[model] = path.resolve()
    return out


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    programs = estimator_programs(args)
    run_pace = args.pace
    if args.mf4:
        from nodes.evaluator.export import check_format

        if args.no_record:
            raise UserError("--mf4 exports the rerun recordings: it cannot go with --no-record")
        check_format("mf4")
    data_dir = Path(args.data_dir) if args.data_dir else paths.data_dir()
    for name in args.datasets:
        if "/" in name or not name:
            raise UserError(f"bad --datasets entry {name!r}: a dataset name like test_a")
    files = ensure_datasets(data_dir, tuple(args.datasets), args.seed)
    data_flags = check_levels(args, files)
    out_dir = Path(args.out) if args.out else paths.new_run_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    logs = out_dir / "logs"
    rig = LocalRig(args.transport)
    n_runs = len(args.layouts) * len(files)
    eval_args = ["--out", str(out_dir), "--runs", str(n_runs)]
    for m in args.layouts:
        eval_args += ["--model", m]
    if args.no_record:
        eval_args.append("--no-record")
    if args.mf4:
        eval_args.append("--mf4")
    low = ["--low-latency"] if args.low_latency else []
    eval_args += low
    plant_stats: list[dict] = []
    interrupted = False
    # SIGTERM as Ctrl-C: the peers are stopped in order and the summary completed
    on_term = _term_as_interrupt()
    try:
        evaluator = Peer("evaluator", [*eval_args, *rig.args("evaluator")], log_dir=logs)
        try:
            evaluator.wait_ready()
            for layout in args.layouts:
                if layout in programs:  # the generated C (same UDP options)
                    estimator = Peer(
                        "estimator",
                        rig.args("estimator"),
                        log_dir=logs,
                        program=[str(programs[layout])],
                    )
                else:
                    estimator = Peer(
                        "estimator",
                        ["--model", layout, *low, *rig.args("estimator", fresh_port=True)],
                        log_dir=logs,
                    )
                try:
                    estimator.wait_ready()
                    for name, path in files.items():
                        # a layout given as an artifact path is named by its file
                        tag = Path(layout).stem if os.sep in layout else layout
                        stats_path = logs / f"plant-{tag}-{name}.json"
                        plant_args = [
                            "--data",
                            str(path),
                            "--pace",
                            str(run_pace),
                            "--stats-json",
                            str(stats_path),
                            *data_flags,
                            *low,
                            *rig.args("plant"),
                        ]
                        if args.limit:
                            plant_args += ["--limit", str(args.limit)]
                        print(
                            f"run: {layout} on {name} over {args.transport} ({run_pace})",
                            file=sys.stderr,
                        )
                        plant = Peer("plant", plant_args, log_dir=logs, quiet=False)
                        try:
                            rc = plant.wait()
                        except KeyboardInterrupt:  # the plant ends its run first
                            plant.stop()
                            if stats_path.is_file():  # what it sent before it stopped
                                plant_stats.append(
                                    _plant_entry(layout, name, stats_path, stopped=True)
                                )
                            raise
                        finally:
                            plant.stop()
                        if rc != 0:
                            tail = plant.tail()  # the plant's own error went to the terminal
                            where = f"; see {plant.log_path}:\n{tail}" if tail else " (above)"
                            raise UserError(f"plant failed ({rc}) on {layout}/{name}{where}")
                        plant_stats.append(_plant_entry(layout, name, stats_path))
                finally:
                    estimator.stop()
            rc = evaluator.wait(timeout_s=120)
            if rc != 0:
                raise UserError(f"evaluator failed ({rc}); see {evaluator.log_path}")
        finally:
            evaluator.stop()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        on_term.restore()
    info, rows = load_summary(out_dir)
    info.update(
        run=out_dir.name,
        git_commit=git_commit(),
        pace=str(run_pace),
        transport=args.transport,
        models=list(args.layouts),
        datasets={n: str(p) for n, p in files.items()},
        data_flags=data_flags,
        plant=plant_stats,
    )
    write_summary(out_dir, rows, info)
    if interrupted:
        finished = sum(not p.get("stopped") for p in plant_stats)
        print(
            f"soc-hil demo: interrupted with {finished} of {n_runs} runs finished; "
            f"what ran is in {out_dir} (soc-hil report {out_dir} for its report)",
            file=sys.stderr,
        )
        return 130
    if not args.no_report:
        write_report(out_dir)
    print(text_table5(rows))
    print(f"\nrun folder: {out_dir}\nwall time: {time.perf_counter() - t0:.1f} s")
    return 0
