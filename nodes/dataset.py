"""The one dataset type of soc-hil: a run's series as arrays, and its CSV form.

Row k holds the state at ``time_s[k]``, after the current of row k flowed for one step from the
state of row k − 1. ``current_A`` is what the current sensor reports (positive = discharge),
``current_true_A`` the pack current, ``soc`` the reference (fraction 0..1).

One sample-period rule for everything (plant pacing, the run's start message, the offline
runner, training): the step of sample k is ``time_s[k] − time_s[k−1]``; the first sample, and
the nominal period, take the median of the steps (:func:`sample_period_s`).

numpy only: the plant writes these files, the evaluator and training read them.

Two file formats are read (:func:`load_csv` tells them apart by the header):

* the dataset CSV that ``soc-hil datasets`` writes (:data:`COLUMNS`, pack level);
* measured LG 18650HG2 drive cycles as parsed by the public redistribution of the McMaster data
  (``Time [s], Voltage [V], Current [A], Temperature [degC], ..., SOC [-]``, cell level): the
  current is flipped to positive = discharge; ``Temperature [degC]`` is the cell temperature;
  ``SOC [-]`` is the reference. That reference is coulomb-counted from a full charge and starts a
  hair above 1 (e.g. 1.0026): values within :data:`SOC_SLACK` of 0..1 are clipped into it, values
  further out are an error. The measured current is also ``current_true_A`` (the reference was
  counted from it). Time steps are kept as measured (0.5–1.1 s); a step that is not positive is
  an error naming the row.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

__all__ = [
    "COLUMNS",
    "REQUIRED_COLUMNS",
    "Dataset",
    "load_csv",
    "require_pack_level",
    "sample_dt_s",
    "sample_period_s",
    "write_csv",
]

COLUMNS = (
    "time_s",
    "current_A",
    "current_true_A",
    "voltage_V",
    "temperature_C",
    "soc",
    "speed_mps",
    "mode",
)
REQUIRED_COLUMNS = COLUMNS[:6]
#: columns that identify a measured LG 18650HG2 drive-cycle file
LG_HG2_COLUMNS = ("Time [s]", "Voltage [V]", "Current [A]", "Temperature [degC]", "SOC [-]")
#: how far outside 0..1 a measured reference SOC may be and still be clipped into it
SOC_SLACK = 0.01
_FORMATS = ("{:.1f}", "{:.3f}", "{:.6f}", "{:.5f}", "{:.4f}", "{:.12f}", "{:.3f}", "{:d}")


def sample_period_s(time_s) -> float:
    """Nominal sample period [s] of a time axis, shape (n,), n ≥ 2: the median step."""
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if t.size < 2:
        raise ValueError(f"time_s needs at least 2 samples to know the sample period, got {t.size}")
    return float(np.median(np.diff(t)))


def sample_dt_s(time_s) -> np.ndarray:
    """Per-sample step [s], shape (n,): the differences, the first one the median period."""
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    dt = np.empty_like(t)
    dt[0] = sample_period_s(t)
    dt[1:] = np.diff(t)
    return dt


@dataclass(frozen=True, eq=False)
class Dataset:
    """A dataset or a run as numpy arrays of shape (n,); ``extra`` holds other columns."""

    name: str
    time_s: np.ndarray
    current_A: np.ndarray
    current_true_A: np.ndarray
    voltage_V: np.ndarray
    temperature_C: np.ndarray
    soc: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    #: "pack" (the 48 V pack of the datasets) or "cell" (one measured cell)
    level: str = "pack"

    @property
    def n(self) -> int:
        return int(self.time_s.size)

    @property
    def sample_period_s(self) -> float:
        """Nominal sample period [s] (:func:`sample_period_s`)."""
        return sample_period_s(self.time_s)

    def initial_soc(self, capacity_Ah: float = 25.0) -> float:
        """SOC one sample period before ``time_s[0]``, before the first row's current flowed."""
        return float(
            self.soc[0] + self.current_true_A[0] * self.sample_period_s / (3600.0 * capacity_Ah)
        )

    def head(self, limit: int | None) -> Dataset:
        """The first ``limit`` samples (all of them for ``None``)."""
        if limit is None:
            return self
        sl = slice(None, int(limit))
        cols = {c: getattr(self, c)[sl] for c in REQUIRED_COLUMNS}
        return replace(self, **cols, extra={k: v[sl] for k, v in self.extra.items()})


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> Path:
    """Write the dataset columns (:data:`COLUMNS`) as CSV with a header row."""
    fmt = ",".join(_FORMATS)
    cols = [columns[c].tolist() for c in COLUMNS]
    lines = [",".join(COLUMNS)]
    lines.extend(fmt.format(*row) for row in zip(*cols, strict=True))
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def load_csv(path) -> Dataset:
    """Read a dataset CSV (header row with at least :data:`REQUIRED_COLUMNS`).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file and the
    column for a missing column, no rows or a non-finite value.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset not found: {path}")
    with path.open(encoding="utf-8-sig") as fh:
        header = [h.strip() for h in fh.readline().split(",")]
    if all(c in header for c in LG_HG2_COLUMNS):
        return _load_lg_hg2(path, header)
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ValueError(
            f"{path}: neither a dataset CSV (missing column(s) {', '.join(missing)}) nor a "
            f"measured LG HG2 file (needs {', '.join(LG_HG2_COLUMNS)})"
        )
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.shape[0] == 0:
        raise ValueError(f"{path}: no data rows")
    cols = {h: np.ascontiguousarray(data[:, k]) for k, h in enumerate(header)}
    for c in REQUIRED_COLUMNS:
        if not np.all(np.isfinite(cols[c])):
            raise ValueError(f"{path}: non-finite value in column {c}")
    extra = {h: v for h, v in cols.items() if h not in REQUIRED_COLUMNS}
    return Dataset(path.stem, *(cols[c] for c in REQUIRED_COLUMNS), extra=extra)


def _load_lg_hg2(path: Path, header: list[str]) -> Dataset:
    """A measured LG 18650HG2 drive-cycle file as a cell-level :class:`Dataset`."""
    idx = [header.index(c) for c in LG_HG2_COLUMNS]
    data = np.genfromtxt(
        path, delimiter=",", skip_header=1, usecols=idx, ndmin=2, encoding="utf-8-sig"
    )
    if data.shape[0] < 2:
        raise ValueError(f"{path}: fewer than 2 data rows")
    t, v, i, temp, soc = (np.ascontiguousarray(data[:, k]) for k in range(5))
    for name, col in zip(LG_HG2_COLUMNS, (t, v, i, temp, soc), strict=True):
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            raise ValueError(f"{path}: non-finite {name} in data row {bad[0] + 1}")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise ValueError(
            f"{path}: time does not increase at data row {bad[0] + 2} "
            f"({t[bad[0]]!r} s -> {t[bad[0] + 1]!r} s)"
        )
    out = np.flatnonzero((soc < -SOC_SLACK) | (soc > 1.0 + SOC_SLACK))
    if out.size:
        raise ValueError(
            f"{path}: reference SOC [-] {soc[out[0]]!r} at data row {out[0] + 1} is outside "
            f"0..1 by more than {SOC_SLACK}"
        )
    current = -i  # the files count discharge as negative
    return Dataset(
        path.stem, t, current, current.copy(), v, temp, np.clip(soc, 0.0, 1.0), level="cell"
    )


def require_pack_level(ds: Dataset, what: str) -> Dataset:
    """``ds`` if it is pack level; ``ValueError`` naming the file otherwise (a cell-level file
    fed to the 48 V pack's models or rig would give a silently wrong answer)."""
    if ds.level != "pack":
        raise ValueError(
            f"{ds.name} is a {ds.level}-level measured file, and {what} works at the level of "
            "the 48 V pack (its models and its plant); compare the plant with it by "
            "soc-hil validate-plant"
        )
    return ds
