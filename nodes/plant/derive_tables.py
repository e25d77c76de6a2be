"""Reading the LG 18650HG2 characterisation tests (C/20 discharge, HPPC): the pieces the
identifications share (``nodes.plant.identify`` for the plant, ``training.identify_ekf`` for
the EKF).

Data: Kollmeyer, P., Vidal, C., Naguib, M., Skells, M.: "LG 18650HG2 Li-ion Battery Data and
Example Deep Neural Network xEV SOC Estimator Script", Mendeley Data, doi:10.17632/cp3473x7xv.3,
McMaster University.

``python -m nodes.plant.derive_tables --data DIR --out OUTDIR`` is kept as the old name of
``python -m nodes.plant.identify``: it writes ``OUTDIR/cell_model.json``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from nodes.plant.cell_model import GAS_CONSTANT_J_PER_MOL_K, KELVIN

log = logging.getLogger(__name__)

#: folder name -> temperature [degC]
TEMPERATURE_DIRS = {
    "n20degC": -20.0,
    "n10degC": -10.0,
    "0degC": 0.0,
    "10degC": 10.0,
    "25degC": 25.0,
    "40degC": 40.0,
}
CITATION = (
    "Kollmeyer, P., Vidal, C., Naguib, M., Skells, M.: LG 18650HG2 Li-ion Battery Data and "
    "Example Deep Neural Network xEV SOC Estimator Script, Mendeley Data, "
    "doi:10.17632/cp3473x7xv.3, McMaster University"
)


def _load(path: Path) -> dict[str, np.ndarray]:
    """Columns time_s, voltage_V, current_A (positive = discharge), capacity_Ah of a parsed file."""
    raw = np.genfromtxt(path, delimiter=",", skip_header=1, usecols=(2, 3, 4, 6))
    if raw.ndim != 2 or raw.shape[0] < 10:
        raise ValueError(f"too few rows in {path}")
    # The files count discharge as negative current; the project counts it positive.
    return {
        "time_s": raw[:, 0],
        "voltage_V": raw[:, 1],
        "current_A": -raw[:, 2],
        "capacity_Ah": raw[:, 3],
    }


def _one(folder: Path, pattern: str) -> Path:
    hits = sorted(folder.glob(pattern))
    if not hits:
        raise FileNotFoundError(f"no {pattern} in {folder}")
    return hits[0]


def hppc_pulses(d: dict[str, np.ndarray], capacity_Ah: float) -> np.ndarray:
    """Per discharge pulse: rows (soc, r0_ohm, r1_ohm, tau1_s), shape (n, 4)."""
    t, v, i, q = d["time_s"], d["voltage_V"], d["current_A"], d["capacity_Ah"]
    starts = np.flatnonzero((np.abs(i[:-1]) < 1e-3) & (i[1:] > 0.5))
    taus = np.geomspace(0.5, 80.0, 120)
    rows = []
    for k in starts:
        end = k + 1
        while end + 1 < len(i) and i[end + 1] > 0.5:
            end += 1
        if end + 1 >= len(i) or abs(i[end + 1]) > 1e-3:
            continue
        step_A = i[k + 1] - i[k]
        r0 = (v[k] - v[k + 1]) / step_A
        pulse_s = t[end] - t[k]
        current_A = float(np.mean(i[k + 1 : end + 1]))
        # relaxation: from the first rest sample while the cell rests, up to 40 s
        j = end + 1
        stop = j
        while stop + 1 < len(i) and abs(i[stop + 1]) < 1e-3 and t[stop + 1] - t[j] <= 40.0:
            stop += 1
        tr = t[j : stop + 1] - t[j]
        vr = v[j : stop + 1]
        if len(tr) < 20 or not (0.0 < r0 < 1.0) or pulse_s < 1.0:
            continue
        best = None
        for tau in taus:
            a_mat = np.column_stack([np.ones_like(tr), -np.exp(-tr / tau)])
            coef, *_ = np.linalg.lstsq(a_mat, vr, rcond=None)
            err = float(np.sum((a_mat @ coef - vr) ** 2))
            if best is None or err < best[0]:
                best = (err, tau, coef[1])
        _, tau1, b = best
        r1 = b / (current_A * (1.0 - np.exp(-pulse_s / tau1)))
        soc = 1.0 + q[k] / capacity_Ah
        if r1 > 0 and taus[0] < tau1 < taus[-1]:
            rows.append((soc, r0, r1, tau1))
    if not rows:
        raise ValueError("no usable HPPC discharge pulses found")
    return np.asarray(rows)


def _levels(pulses: np.ndarray) -> np.ndarray:
    """Combine pulses at one SOC level (consecutive, within 0.03 SOC) by the median."""
    order = np.argsort(pulses[:, 0])[::-1]
    p = pulses[order]
    groups: list[list[np.ndarray]] = [[p[0]]]
    for row in p[1:]:
        if abs(row[0] - groups[-1][0][0]) < 0.03:
            groups[-1].append(row)
        else:
            groups.append([row])
    out = np.array([np.median(np.asarray(g), axis=0) for g in groups])
    return out[np.argsort(out[:, 0])]


def fit_arrhenius(temperature_C: np.ndarray, r0_ohm: np.ndarray) -> tuple[float, float]:
    """(Ea [J/mol], ln A) of ln R0 = ln A + Ea / (R T)."""
    x = 1.0 / (np.asarray(temperature_C) + KELVIN)
    slope, intercept = np.polyfit(x, np.log(r0_ohm), 1)
    return float(slope * GAS_CONSTANT_J_PER_MOL_K), float(intercept)


def characterisation_tests(data_dir: Path):
    """Per test temperature, ascending: (temperature [degC], C/20 capacity [Ah], C/20 columns,
    HPPC columns) from ``data_dir/characterization/<T>/``; missing folders are skipped."""
    char = Path(data_dir) / "characterization"
    if not char.is_dir():
        raise FileNotFoundError(f"no characterization/ folder in {data_dir}")
    for name, temp in sorted(TEMPERATURE_DIRS.items(), key=lambda kv: kv[1]):
        folder = char / name
        if not folder.is_dir():
            log.warning("skipping missing temperature folder %s", folder)
            continue
        c20 = _load(_one(folder, "*C20DisCh_parsed.csv"))
        capacity_Ah = float(-c20["capacity_Ah"][int(np.argmin(c20["voltage_V"]))])
        yield temp, capacity_Ah, c20, _load(_one(folder, "*HPPC_parsed.csv"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m nodes.plant.derive_tables",
        description="identify the plant's cell model (old name)",
    )
    p.add_argument("--data", type=Path, required=True, help="LG HG2 folder")
    p.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).parent / "data",
        help="folder of cell_model.json (default: the package's own, whose shipped file the "
        "identification reproduces byte for byte)",
    )
    args = p.parse_args(argv)
    from nodes.plant import identify

    if not args.data.is_dir():
        p.error(f"bad --data {str(args.data)!r}: not a folder")
    args.out.mkdir(parents=True, exist_ok=True)
    return identify.main(["--data", str(args.data), "--out", str(args.out / "cell_model.json")])


if __name__ == "__main__":
    sys.exit(main())
