"""Write C99 of an estimator, build it, and measure its step cost and memory.

Writes into DIR: ``soc_estimator.h`` and ``soc_estimator.c`` (the estimator: weights and scaling
as ``static const`` data, a fixed-size state struct, ``soc_est_reset(state, soc0)`` and
``soc_est_step(state, current_A, voltage_V, temperature_C, dt_s) -> soc``; no heap, no global
state, libm only), the program's sources (``main.c``, ``wire.c``, ``wire.h``) and a
``Makefile``. Unless --no-build, it builds ``DIR/soc_hil_estimator`` with the system C compiler
and prints the step cost [ns] and the memory the estimator needs (flash for the constant data
and the code, RAM for one state). For a NARX it also builds ``DIR/soc_hil_estimator_fast``
(``make soc_hil_estimator_fast``: tanh through exp instead of libm's, about twice as fast and
within a few 1e-16 of it) and prints its step cost too.

The program:
  DIR/soc_hil_estimator --replay data/test_a.csv          one SOC per row (%.17g)
  DIR/soc_hil_estimator --udp-port-base 47100              the estimator peer over raw UDP
  DIR/soc_hil_estimator --bench                            step cost and memory (JSON)

The numbers follow the Python runtime operation by operation (within 3.1e-15 over test A and B;
docs/estimators.md, "Generated C"). --model takes a NARX artifact (shipped name or path) or
coulomb (with --level and --capacity-Ah); the EKF has no C generator.

--bench-data reads any file `soc-hil evaluate --data` reads (dataset CSV, measured LG HG2 drive
cycle, generic measured CSV), checked before anything is written: it must be of the model's
level (a cell model steps over a cell file), or be moved there with --scale-to.

Examples:
  soc-hil export-c --model layout2 --out build/c_layout2
  soc-hil export-c --model lg_hg2_layout1 --out build/c_cell1 --bench-data my_cycle.csv
  soc-hil export-c --model coulomb --level cell --capacity-Ah 3.0 --out build/c_coulomb
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
from pathlib import Path

from nodes.argtypes import existing_file, positive_float
from nodes.datainput import add_data_args
from nodes.errors import UserError

log = logging.getLogger(__name__)

LEVELS = ("pack", "cell")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        required=True,
        metavar="SPEC",
        help="layout1 | layout2 | lg_hg2_layout1 | lg_hg2_layout2 | PATH of a NARX artifact | "
        "coulomb",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    parser.add_argument(
        "--level",
        choices=LEVELS,
        default=None,
        help="coulomb only: pack (25 Ah nominal) or cell (3 Ah nominal) (default pack; a NARX "
        "artifact has its own level)",
    )
    parser.add_argument(
        "--capacity-Ah",
        type=positive_float,
        default=None,
        metavar="Q",
        help="coulomb only: the capacity it counts with [Ah] (default: the level's nominal)",
    )
    parser.add_argument("--no-build", action="store_true", help="write the sources only")
    parser.add_argument(
        "--cc", default=None, metavar="CC", help="C compiler (default: $CC, else cc)"
    )
    parser.add_argument(
        "--bench-data",
        type=existing_file,
        default=None,
        metavar="CSV",
        help="step over this file's inputs for the step cost: a dataset CSV or a measured file "
        "(LG HG2 or generic measured CSV) of the model's level (default: synthetic inputs)",
    )
    add_data_args(parser, sensor=False)
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")


def build_estimator(spec: str, level: str, capacity_Ah: float | None):
    """The Python estimator to generate C for (``UserError`` naming a bad --model)."""
    from nodes.estimator import make_estimator
    from nodes.estimator.coulomb import CoulombEstimator

    if spec == "coulomb":
        return CoulombEstimator(capacity_Ah, level=level)
    if capacity_Ah is not None:
        raise UserError(f"--capacity-Ah {capacity_Ah:g} applies to --model coulomb only")
    if spec == "ekf":
        raise UserError("bad --model 'ekf': there is no C generator for the EKF")
    try:
        return make_estimator(spec)
    except (ValueError, FileNotFoundError) as exc:
        raise UserError(f"bad --model {spec!r}: {exc}") from None


def write_sources(est, out_dir: Path) -> list[Path]:
    """Write the generated estimator, the program's sources and the Makefile into ``out_dir``."""
    from nodes.estimator.codegen import generate, static_files

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in {**generate(est), **static_files()}.items():
        path = out_dir / name
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
        written.append(path)
    return written


def find_cc(cc: str | None = None) -> str | None:
    """The C compiler to use: ``cc``, else $CC, else ``cc`` on the PATH (None: none found)."""
    name = cc or os.environ.get("CC") or "cc"
    return shutil.which(name)


def build(out_dir: Path, cc: str, fast_tanh: bool = False) -> Path:
    """Compile ``out_dir/soc_hil_estimator`` (``..._fast`` with the fast tanh) with the
    Makefile's command, so make is optional."""
    from nodes.estimator.codegen import CFLAGS, PROGRAM, SOURCES

    name = PROGRAM + ("_fast" if fast_tanh else "")
    flags = [*CFLAGS.split(), *(["-DSOC_EST_FAST_TANH"] if fast_tanh else [])]
    cmd = [cc, *flags, "-o", name, *SOURCES, "-lm"]
    proc = subprocess.run(cmd, cwd=out_dir, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        why = proc.stderr.strip() or f"exit status {proc.returncode}, no message"
        raise UserError(f"building {out_dir / name} failed ({' '.join(cmd)}): {why}")
    if proc.stderr.strip():
        log.warning("compiler warnings:\n%s", proc.stderr)
    return out_dir / name


def code_bytes(out_dir: Path, cc: str) -> int | None:
    """Machine code of the estimator alone (``.text`` of soc_estimator.o) [bytes], if ``size``
    is installed."""
    from nodes.estimator.codegen import CFLAGS

    size = shutil.which("size")
    if size is None:
        return None
    obj = "soc_estimator.o"
    proc = subprocess.run(
        [cc, *CFLAGS.split(), "-c", "-o", obj, "soc_estimator.c"],
        cwd=out_dir,
        capture_output=True,
        check=False,
    )
    if proc.returncode != 0:
        return None
    out = subprocess.run([size, "-A", obj], cwd=out_dir, capture_output=True, text=True)
    (out_dir / obj).unlink(missing_ok=True)
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0] == ".text" and parts[1].isdigit():
            return int(parts[1])
    return None


def check_level(spec: str, level: str | None, est) -> None:
    """``UserError`` for a --level that is not the estimator's: a NARX artifact has its own."""
    if level is not None and spec != "coulomb" and level != est.level:
        raise UserError(
            f"--level {level} does not go with --model {spec}: it applies to --model coulomb "
            f"only; {est.model_id} is a {est.level}-level artifact"
        )


def read_bench_data(args: argparse.Namespace, est):
    """The --bench-data file read as ``soc-hil evaluate --data`` reads it, at ``est``'s level
    (``UserError`` naming --bench-data otherwise); None without --bench-data."""
    from nodes.datainput import read_data

    if args.bench_data is None:
        given = [
            f"{flag} {value}"
            for flag, value in (
                ("--current-sign", args.current_sign),
                ("--scale-to", args.scale_to),
            )
            if value is not None
        ]
        if getattr(args, "_given_cell_capacity_Ah", None):
            given.append(f"--cell-capacity-Ah {args.cell_capacity_Ah:g}")
        if given:
            raise UserError(f"{given[0]} applies to --bench-data only")
        return None
    if args.no_build:
        raise UserError("--bench-data does not go with --no-build: nothing is built to step")
    return read_data(
        args,
        f"model {est.model_id}",
        level=est.level,
        path=args.bench_data,
        flag="--bench-data",
        reference=False,
    )


def write_bench_csv(ds, path: Path) -> Path:
    """``ds``'s inputs as the program's --bench reads them (time_s, dt_s, current_A, voltage_V,
    temperature_C; floats as their shortest round-trip repr)."""
    from nodes.dataset import sample_dt_s

    cols = [ds.time_s, sample_dt_s(ds.time_s), ds.current_A, ds.voltage_V, ds.temperature_C]
    rows = zip(*(c.tolist() for c in cols), strict=True)
    text = "time_s,dt_s,current_A,voltage_V,temperature_C\n" + "".join(
        ",".join(map(repr, r)) + "\n" for r in rows
    )
    path.write_text(text, encoding="utf-8")
    return path


def bench(program: Path, data: Path | None = None, repeat: int = 20) -> dict:
    """Run ``program --bench``: ns_per_step (best of ``repeat`` passes), state_bytes,
    const_bytes, steps."""
    cmd = [str(program), "--bench", *([str(data)] if data else []), "--repeat", str(repeat)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=300)
    if proc.returncode != 0:
        raise UserError(f"{' '.join(cmd)} failed: {proc.stderr.strip()}")
    return json.loads(proc.stdout)


def run(args: argparse.Namespace) -> int:
    est = build_estimator(args.model, args.level or "pack", args.capacity_Ah)
    check_level(args.model, args.level, est)
    bench_ds = read_bench_data(args, est)
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"bad --out {str(out_dir)!r}: not a folder")
    cc = None if args.no_build else find_cc(args.cc)
    if cc is None and not args.no_build:  # before anything is written
        raise UserError(
            f"no C compiler {args.cc or os.environ.get('CC') or 'cc'!r} found: install one, "
            "pass --cc, or --no-build to write the sources only"
        )
    write_sources(est, out_dir)
    result: dict = {"model": est.model_id, "level": est.level, "out": str(out_dir)}
    if cc is not None:
        program = build(out_dir, cc)
        result["program"] = str(program)
        data = None
        if bench_ds is not None:  # the inputs as the program reads them, removed afterwards
            data = write_bench_csv(bench_ds, out_dir.resolve() / ".bench_data.csv")
        try:
            result.update(bench(program, data))
            result["code_bytes"] = code_bytes(out_dir, cc)
            if "narx" in (out_dir / "soc_estimator.h").read_text():
                fast = build(out_dir, cc, fast_tanh=True)
                result["program_fast"] = str(fast)
                result["ns_per_step_fast"] = bench(fast, data)["ns_per_step"]
        finally:
            if data is not None:
                data.unlink(missing_ok=True)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"wrote {out_dir}/: soc_estimator.h soc_estimator.c main.c wire.c wire.h Makefile")
    print(f"model     {est.model_id} ({est.level} level)")
    if not args.no_build:
        code = result["code_bytes"]
        print(f"program   {result['program']}")
        print(
            f"step      {result['ns_per_step']:.1f} ns "
            f"(best of {result['repeat']} passes over {result['steps']} samples)"
        )
        if "ns_per_step_fast" in result:
            print(
                f"step      {result['ns_per_step_fast']:.1f} ns with the fast tanh "
                f"({result['program_fast']}, within a few 1e-16 of libm's)"
            )
        print(
            f"memory    flash {result['const_bytes']} B constant data"
            + (f" + {code} B code" if code is not None else "")
            + f", RAM {result['state_bytes']} B per state"
        )
    return 0
