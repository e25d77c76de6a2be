"""Standard drive cycles shipped with the plant (1 Hz speed traces) and their resampling.

Files in ``data/`` are copied unchanged from the resources of NREL FASTSim 2.1.5 (Apache-2.0);
the cycles themselves are public regulatory data: UDDS, HWFET and US06 (US EPA), WLTC class 3a
and 3b (UNECE GTR 15). Columns ``cycSecs`` [s], ``cycMps`` [m/s], ``cycGrade`` [-],
``cycRoadType``; the WLTC files start with a UTF-8 byte-order mark and use CRLF line ends.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from nodes import paths

CYCLE_NAMES = ("udds", "hwfet", "us06", "wltc_3a", "wltc_3b")


@dataclass(frozen=True, eq=False)
class DriveCycle:
    """A speed trace: ``time_s``, ``speed_mps``, ``grade`` (rise/run), shape (n,) each."""

    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    grade: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])


@cache
def load_cycle(name: str) -> DriveCycle:
    """One of :data:`CYCLE_NAMES` from the shipped files; ValueError naming an unknown cycle."""
    if name not in CYCLE_NAMES:
        raise ValueError(f"unknown drive cycle {name!r}; known: {', '.join(CYCLE_NAMES)}")
    # utf-8-sig drops the BOM of the WLTC files; splitlines() copes with CRLF
    text = paths.cycle_file(name).read_text("utf-8-sig")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    header = [h.strip() for h in lines[0].split(",")]
    try:
        cols = [header.index(c) for c in ("cycSecs", "cycMps", "cycGrade")]
    except ValueError:
        raise ValueError(f"cycle file {name}.csv lacks cycSecs/cycMps/cycGrade: {header}") from None
    data = np.array([[float(row.split(",")[c]) for c in cols] for row in lines[1:]])
    t, v, g = data.T
    for arr in (t, v, g):
        arr.setflags(write=False)
    return DriveCycle(name, t, v, g)


def resample(cycle: DriveCycle, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed [m/s], acceleration [m/s^2] and grade at the ends of samples of ``dt_s``.

    Sample k covers (k dt, (k+1) dt] of the cycle; speed is linear between the 1 Hz points, so the
    acceleration is the slope of the segment that holds the sample (constant within one second).
    Returns arrays of shape (round(duration / dt),).
    """
    if not (dt_s > 0):
        raise ValueError(f"dt_s={dt_s!r} must be positive")
    n = int(round(cycle.duration_s / dt_s))
    t = cycle.time_s[0] + dt_s * np.arange(1, n + 1)
    speed = np.interp(t, cycle.time_s, cycle.speed_mps)
    seg = np.clip(
        np.searchsorted(cycle.time_s, t - 0.5 * dt_s, side="right") - 1, 0, len(cycle.time_s) - 2
    )
    accel = np.diff(cycle.speed_mps)[seg] / np.diff(cycle.time_s)[seg]
    grade = np.interp(t, cycle.time_s, cycle.grade)
    return speed, accel, grade
