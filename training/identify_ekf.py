"""Identify the EKF's own cell model from the LG 18650HG2 characterisation tests.

Data: Kollmeyer, P., Vidal, C., Naguib, M., Skells, M.: "LG 18650HG2 Li-ion Battery Data and
Example Deep Neural Network xEV SOC Estimator Script", Mendeley Data, doi:10.17632/cp3473x7xv.3,
McMaster University.

    python -m training.identify_ekf --data ../shared/data/lg_hg2 \
        --out nodes/estimator/models/ekf_cell.json

The EKF does not see the plant's tables. What its model knows, per test temperature:

* OCV(SOC): the cell voltage at the end of each one-hour rest of the HPPC test (about a dozen
  points from full to empty), SOC = 1 − discharged Ah / the C/20 capacity at that temperature.
  The EKF interpolates linearly between the points (the plant uses the C/20 pseudo-OCV on a
  0.01 grid: another test and another resolution).
* R0, R1, τ1: one value per temperature, the median over the HPPC pulse levels at SOC 0.2–0.9
  (the plant's tables vary with SOC).
* Between temperatures linear (OCV) and linear in ln R (resistances); beyond the tested range
  R0 and R1 follow an Arrhenius fit of these R0 values, τ1 is held.

Scaled to the paper's pack at equal I/Q: OCV × 14, R × 14 · Q_cell(25 °C) / 25 Ah.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from nodes.plant.derive_tables import (
    CITATION,
    _levels,
    characterisation_tests,
    fit_arrhenius,
    hppc_pulses,
)

log = logging.getLogger(__name__)

N_SERIES = 14
PACK_CAPACITY_AH = 25.0
#: rests at least this long count as relaxed to OCV [s] (the HPPC test rests one hour per level)
MIN_REST_S = 3000.0
SOC_BAND = (0.2, 0.9)


def rest_ocv(d: dict[str, np.ndarray], capacity_Ah: float) -> np.ndarray:
    """(soc, ocv_V) rows, ascending SOC, at the end of every long rest and at the start."""
    t, v, i, q = d["time_s"], d["voltage_V"], d["current_A"], d["capacity_Ah"]
    resting = np.abs(i) < 1e-3
    rows = [(1.0 + q[0] / capacity_Ah, v[0])] if resting[0] else []
    k = 0
    n = len(i)
    while k < n:
        if not resting[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and resting[j + 1]:
            j += 1
        if t[j] - t[k] >= MIN_REST_S:
            rows.append((1.0 + q[j] / capacity_Ah, v[j]))
        k = j + 1
    pts = np.asarray(rows)
    pts = pts[np.argsort(pts[:, 0])]
    # one point per SOC level, OCV strictly increasing (an EKF needs dOCV/dSOC > 0)
    keep = [0]
    for r in range(1, len(pts)):
        if pts[r, 0] - pts[keep[-1], 0] > 0.005 and pts[r, 1] > pts[keep[-1], 1]:
            keep.append(r)
    return np.clip(pts[keep], [0.0, 0.0], [1.0, np.inf])


def identify(data_dir: Path) -> dict:
    """The EKF's pack-level parameters from ``data_dir/characterization/<T>/``."""
    temps, ocv, r0, r1, tau1, caps = [], [], [], [], [], []
    for temp, capacity_Ah, _c20, hppc in characterisation_tests(data_dir):
        lv = _levels(hppc_pulses(hppc, capacity_Ah))
        band = (lv[:, 0] >= SOC_BAND[0]) & (lv[:, 0] <= SOC_BAND[1])
        temps.append(temp)
        caps.append(capacity_Ah)
        ocv.append(rest_ocv(hppc, capacity_Ah))
        r0.append(float(np.median(lv[band, 1])))
        r1.append(float(np.median(lv[band, 2])))
        tau1.append(float(np.median(lv[band, 3])))
        log.info("T=%g degC: %d OCV points, R0=%.1f mOhm", temp, len(ocv[-1]), 1e3 * r0[-1])
    if 25.0 not in temps:
        raise ValueError(f"need the 25 degC tests in {data_dir} for the pack scaling")
    q_ref = caps[temps.index(25.0)]
    r_scale = N_SERIES * q_ref / PACK_CAPACITY_AH
    ea, _ = fit_arrhenius(np.asarray(temps), np.asarray(r0))
    return {
        "source": CITATION,
        "method": "training/identify_ekf.py",
        "level": f"pack: {N_SERIES} cells in series, {PACK_CAPACITY_AH:g} Ah, equal I/Q",
        "n_series": N_SERIES,
        "capacity_Ah": PACK_CAPACITY_AH,
        "cell_reference_capacity_Ah": round(q_ref, 5),
        "temperatures_C": temps,
        "ocv_soc": [np.round(p[:, 0], 5).tolist() for p in ocv],
        "ocv_V": [np.round(N_SERIES * p[:, 1], 5).tolist() for p in ocv],
        "r0_ohm": [round(r * r_scale, 7) for r in r0],
        "r1_ohm": [round(r * r_scale, 7) for r in r1],
        "tau1_s": [round(t, 3) for t in tau1],
        "activation_energy_J_per_mol": round(ea, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="LG HG2 folder (has characterization/)")
    p.add_argument("--out", type=Path, required=True, help="parameter file to write (.json)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    params = identify(args.data)
    args.out.write_text(json.dumps(params, indent=1) + "\n")
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
