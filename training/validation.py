"""Validation records for choosing a training method: never the test sets.

Four records of US EPA cycles (the training set's cycles, never WLTC) driven through the plant
with a current sensor of its own (seed 7): charge-depleting from SOC 0.8 and charge-sustaining
at 0.45, 0.60 and 0.75, each from a 25 °C pack. A method is judged by the closed-loop MSPE over
them, over several training seeds.

  python -m training.validation --out data/validation                 # write the records
  python -m training.validation --out data/validation --model layout1 --model layout2
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from nodes.dataset import load_csv, write_csv
from nodes.evaluator.offline import evaluate
from nodes.plant.datasets import Profile, Segment, simulate_profile

__all__ = ["VALIDATION_PROFILES", "SENSOR_SEED", "write_validation_records", "main"]

SENSOR_SEED = 7
VALIDATION_PROFILES: dict[str, Profile] = {
    "val_cd": Profile(
        "val_cd", 0.80, (Segment("us06", "cd"), Segment("udds", "cd"), Segment("hwfet", "cd"))
    ),
    "val_cs": Profile("val_cs", 0.60, (Segment("hwfet", "cs", 0.60), Segment("udds", "cs", 0.60))),
    "val_cs45": Profile(
        "val_cs45",
        0.45,
        (Segment("udds", "cs", 0.45), Segment("us06", "cs", 0.45), Segment("hwfet", "cs", 0.45)),
    ),
    "val_cs75": Profile(
        "val_cs75",
        0.75,
        (Segment("hwfet", "cs", 0.75), Segment("us06", "cs", 0.75), Segment("udds", "cs", 0.75)),
    ),
}

log = logging.getLogger(__name__)


def write_validation_records(out_dir: Path) -> dict[str, Path]:
    """Write the records (``<name>.csv``) to ``out_dir``; existing files are kept."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, profile in VALIDATION_PROFILES.items():
        path = out_dir / f"{name}.csv"
        if not path.exists():
            cols = simulate_profile(profile, seed=SENSOR_SEED)
            if cols["flags"].any():
                raise RuntimeError(f"validation record {name} hits a pack limit")
            write_csv(path, cols)
            log.info("wrote %s (%d samples)", path, cols["soc"].size)
        paths[name] = path
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m training.validation",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("--out", type=Path, required=True, help="folder of the records")
    parser.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="SPEC",
        help="estimator to score (artifact path, layout1, layout2, coulomb, ekf); repeatable",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        paths = write_validation_records(args.out)
        scores = {
            spec: {name: evaluate(spec, load_csv(path))["mspe"] for name, path in paths.items()}
            for spec in args.model
        }
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(scores))
    elif scores:
        print(f"{'model':24s}" + "".join(f"{n:>11s}" for n in paths) + "       mean")
        for spec, row in scores.items():
            vals = list(row.values())
            print(
                f"{spec:24s}"
                + "".join(f"{v:11.2e}" for v in vals)
                + f"{sum(vals) / len(vals):11.2e}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
