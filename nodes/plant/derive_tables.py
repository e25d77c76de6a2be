"""Derive the cell tables OCV(SOC, T), R0(SOC, T), R1/tau1(SOC, T) from the LG 18650HG2 raw files.

Data: Kollmeyer, P., Vidal, C., Naguib, M., Skells, M.: "LG 18650HG2 Li-ion Battery Data and
Example Deep Neural Network xEV SOC Estimator Script", Mendeley Data, doi:10.17632/cp3473x7xv.3,
McMaster University.

Usage::

    python -m nodes.plant.derive_tables --data /work/shared/data/lg_hg2 --out nodes/plant/data

Method (per temperature, cell level, positive current = discharge):

* C/20 discharge -> pseudo-OCV: the discharge branch of ``*_C20DisCh_parsed.csv`` is mapped to
  SOC = 1 - discharged_Ah / Q_T (Q_T = C/20 capacity at that temperature) and corrected for the
  small IR drop, OCV = V + I * (R0 + R1) with the HPPC values below; then resampled on a 0.01 SOC
  grid and made strictly increasing in SOC.
* HPPC discharge pulses -> R0 = dV / dI over the first 0.1 s sample after the current step;
  the 40 s relaxation after each pulse -> one RC pair, V(t) = a - b exp(-t / tau1) fitted by a
  grid over tau1 with linear least squares for a, b; R1 = b / (I (1 - exp(-t_pulse / tau1))).
  Pulses at one SOC level are combined by the median.
* Arrhenius: ln(mean R0 over SOC 0.2..0.9) = ln A + Ea / (R T), least squares over all
  temperatures.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

GAS_CONSTANT_J_PER_MOL_K = 8.314462618
KELVIN = 273.15
#: folder name -> temperature [degC]
TEMPERATURE_DIRS = {
    "n20degC": -20.0,
    "n10degC": -10.0,
    "0degC": 0.0,
    "10degC": 10.0,
    "25degC": 25.0,
    "40degC": 40.0,
}
SOC_GRID = np.round(np.linspace(0.0, 1.0, 101), 10)
#: strict monotonicity of OCV: minimum rise per 0.01 SOC step [V]
OCV_MIN_STEP_V = 1e-4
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


def c20_ocv(d: dict[str, np.ndarray], r_total) -> tuple[np.ndarray, float]:
    """Pseudo-OCV on SOC_GRID from the C/20 discharge branch, and its capacity [Ah]."""
    v, i, q = d["voltage_V"], d["current_A"], d["capacity_Ah"]
    k_end = int(np.argmin(v))
    capacity_Ah = float(-q[k_end])
    mask = np.zeros(len(v), bool)
    mask[: k_end + 1] = i[: k_end + 1] > 0.05
    soc = 1.0 + q[mask] / capacity_Ah
    ocv = v[mask] + i[mask] * r_total(soc)
    order = np.argsort(soc)
    grid_ocv = np.interp(SOC_GRID, soc[order], ocv[order])
    return make_monotonic(grid_ocv), capacity_Ah


def make_monotonic(ocv: np.ndarray) -> np.ndarray:
    """Strictly increasing along the (ascending) SOC grid: running max plus a minimum step."""
    out = np.array(ocv, float)
    for j in range(1, len(out)):
        out[j] = max(out[j], out[j - 1] + OCV_MIN_STEP_V)
    return out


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


def derive(data_dir: Path) -> dict:
    """All cell tables from the LG HG2 folder (which holds ``characterization/<T>/``)."""
    char = Path(data_dir) / "characterization"
    temps, ocv_rows, r0_rows, r1_rows, tau_rows, caps, levels_out = [], [], [], [], [], [], {}
    for temp, capacity_Ah, c20, hppc in characterisation_tests(data_dir):
        lv = _levels(hppc_pulses(hppc, capacity_Ah))
        r0 = np.interp(SOC_GRID, lv[:, 0], lv[:, 1])
        r1 = np.interp(SOC_GRID, lv[:, 0], lv[:, 2])
        tau = np.interp(SOC_GRID, lv[:, 0], lv[:, 3])
        r_total = lv[:, 1] + lv[:, 2]
        ocv, capacity_Ah = c20_ocv(c20, lambda s, lv=lv, r=r_total: np.interp(s, lv[:, 0], r))
        log.info("T=%s degC: Q=%.3f Ah, %d HPPC levels", temp, capacity_Ah, len(lv))
        temps.append(temp)
        ocv_rows.append(ocv)
        r0_rows.append(r0)
        r1_rows.append(r1)
        tau_rows.append(tau)
        caps.append(capacity_Ah)
        levels_out[str(temp)] = np.round(lv, 6).tolist()
    if len(temps) < 2:
        raise ValueError(f"need at least two temperatures in {char}, found {temps}")
    temps_a = np.asarray(temps)
    r0_a = np.asarray(r0_rows)
    band = (SOC_GRID >= 0.2) & (SOC_GRID <= 0.9)
    ea, ln_a = fit_arrhenius(temps_a, r0_a[:, band].mean(axis=1))
    ref = temps.index(25.0) if 25.0 in temps else len(temps) // 2
    return {
        "source": CITATION,
        "method": "nodes/plant/derive_tables.py",
        "level": "cell (LG 18650HG2); scale to the pack with nodes.plant.pack",
        "soc_grid": SOC_GRID.tolist(),
        "temperature_grid_C": temps,
        "capacity_Ah": caps,
        "reference_capacity_Ah": caps[ref],
        "ocv_V": np.round(ocv_rows, 6).tolist(),
        "r0_ohm": np.round(r0_a, 7).tolist(),
        "r1_ohm": np.round(r1_rows, 7).tolist(),
        "tau1_s": np.round(tau_rows, 4).tolist(),
        "activation_energy_J_per_mol": round(ea, 1),
        "arrhenius_ln_prefactor": ln_a,
        "r0_mean_soc_0p2_0p9_ohm": np.round(r0_a[:, band].mean(axis=1), 7).tolist(),
        "hppc_levels_soc_r0_r1_tau1": levels_out,
    }


def write(tables: dict, out_dir: Path) -> list[Path]:
    """Write ``cell_tables.json`` and a long-format ``cell_tables.csv`` to out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / "cell_tables.json"
    js.write_text(json.dumps(tables, indent=1) + "\n")
    cs = out_dir / "cell_tables.csv"
    with cs.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["temperature_C", "soc", "ocv_V", "r0_ohm", "r1_ohm", "tau1_s"])
        for ti, temp in enumerate(tables["temperature_grid_C"]):
            for si, soc in enumerate(tables["soc_grid"]):
                w.writerow(
                    [
                        temp,
                        soc,
                        tables["ocv_V"][ti][si],
                        tables["r0_ohm"][ti][si],
                        tables["r1_ohm"][ti][si],
                        tables["tau1_s"][ti][si],
                    ]
                )
    return [js, cs]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="LG HG2 folder (has characterization/)")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "data")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    tables = derive(args.data)
    for path in write(tables, args.out):
        print(path)
    print(f"Ea = {tables['activation_energy_J_per_mol'] / 1000:.1f} kJ/mol")
    return 0


if __name__ == "__main__":
    sys.exit(main())
