"""The one dataset type of soc-hil: a run's series as arrays, and its CSV form.

Row k holds the state at ``time_s[k]``, after the current of row k flowed for one step from the
state of row k − 1. ``current_A`` is what the current sensor reports (positive = discharge),
``current_true_A`` the pack current, ``soc`` the reference (fraction 0..1).

One sample-period rule for everything (plant pacing, the run's start message, the offline
runner, training): the step of sample k is ``time_s[k] − time_s[k−1]``; the first sample, and
the nominal period, take the median of the steps (:func:`sample_period_s`).

numpy only: the plant writes these files, the evaluator and training read them.

Three file formats are read (:func:`load_csv` tells them apart by the header):

* the dataset CSV that ``soc-hil datasets`` writes (:data:`COLUMNS`, pack level);
* measured LG 18650HG2 drive cycles as parsed by the public redistribution of the McMaster data
  (``Time [s], Voltage [V], Current [A], Temperature [degC], ..., SOC [-]``, cell level): the
  current is flipped to positive = discharge; ``Temperature [degC]`` is the cell temperature;
  ``SOC [-]`` is the reference;
* the generic measured CSV (:data:`GENERIC_UNITS`): columns ``time``, ``current``, ``voltage``,
  ``temperature`` and optionally ``soc``, each with its unit in brackets (``time [s]``,
  ``current [mA]``, ...), any order, other columns ignored. The current's sign is given by the
  caller (``current_sign``, default discharge-positive). The level is the voltage's: a file whose
  voltage never exceeds :data:`CELL_VOLTAGE_MAX_V` is one cell, else a pack.

Measured files (the last two) are checked and handled the same way:

* the reference is coulomb-counted from a full charge and may start a hair above 1 (e.g.
  1.0026): values within :data:`SOC_SLACK` of 0..1 are clipped into it, values further out are
  an error; without a ``soc`` column the reference is NaN and :func:`require_reference` refuses
  the file for anything that scores against it;
* time steps are kept as measured (0.5–1.1 s, irregular; a generic file's time counts from its
  first row); a step that is not positive, or a gap
  longer than :data:`MAX_STEP_FACTOR` nominal periods, is an error naming the row;
* a non-finite value is an error naming the column and the row;
* the measured current is also ``current_true_A`` (the reference was counted from it).

:func:`to_level` moves a file between the cell and the 48 V pack at equal I/Q, and
:func:`with_current_error` adds a current-sensor offset and gain error to what the estimator sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

__all__ = [
    "CELL_CAPACITY_AH",
    "CURRENT_SIGNS",
    "COLUMNS",
    "GENERIC_UNITS",
    "REQUIRED_COLUMNS",
    "Dataset",
    "load_csv",
    "require_level",
    "require_reference",
    "sample_dt_s",
    "to_level",
    "with_current_error",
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
#: a measured step longer than this many nominal (median) periods is a gap: an error
MAX_STEP_FACTOR = 10.0
#: generic measured CSV: quantity -> {unit: factor to the SI unit (temperature: offset to °C)}
GENERIC_UNITS = {
    "time": {"s": 1.0, "ms": 1e-3, "min": 60.0, "h": 3600.0},
    "current": {"A": 1.0, "mA": 1e-3},
    "voltage": {"V": 1.0, "mV": 1e-3},
    "temperature": {"degC": 0.0, "C": 0.0, "°C": 0.0, "K": -273.15},
    "soc": {"-": 1.0, "%": 0.01},
}
GENERIC_REQUIRED = ("time", "current", "voltage", "temperature")
#: ``current_sign`` values: which sign the file gives a discharge
CURRENT_SIGNS = ("discharge-positive", "discharge-negative")
#: highest voltage of a one-cell file [V] (a Li-ion cell stays below; the 48 V pack far above)
CELL_VOLTAGE_MAX_V = 5.0
#: the 48 V pack: cells in series, capacity [Ah]
PACK_N_SERIES = 14
PACK_CAPACITY_AH = 25.0
#: the LG 18650HG2's C/20 capacity at 25 °C [Ah]: the cell capacity of the I/Q rule by default
#: (the shipped plant's too; a test keeps the two equal)
CELL_CAPACITY_AH = 2.78074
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


def load_csv(path, current_sign: str | None = None) -> Dataset:
    """Read a dataset CSV, a measured LG HG2 file or a generic measured CSV (module docstring).

    ``current_sign``: for a generic measured CSV, one of :data:`CURRENT_SIGNS` (default
    discharge-positive); the other two formats fix their sign, and giving one for them is an
    error. Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file and
    the column or row for anything else wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset not found: {path}")
    if current_sign is not None and current_sign not in CURRENT_SIGNS:
        raise ValueError(
            f"current sign must be one of {', '.join(CURRENT_SIGNS)}, got {current_sign!r}"
        )
    with path.open(encoding="utf-8-sig") as fh:
        header = [h.strip() for h in fh.readline().split(",")]
    if all(c in header for c in LG_HG2_COLUMNS):
        fixed = "a measured LG HG2 file"
        generic = None
    else:
        found = _generic_columns(header)
        generic = found if all(q in found for q in GENERIC_REQUIRED) else None
        fixed = None if generic else "a dataset CSV"
    if fixed and current_sign is not None:
        raise ValueError(
            f"{path} is {fixed}, whose current sign is fixed by its format: "
            "a current sign applies to generic measured CSVs only"
        )
    if fixed == "a measured LG HG2 file":
        return _load_lg_hg2(path, header)
    if generic is not None:
        return _load_generic(path, generic, current_sign or CURRENT_SIGNS[0])
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        need = ", ".join(
            f"{q} [{next(iter(GENERIC_UNITS[q]))}]" for q in GENERIC_REQUIRED if q not in found
        )
        raise ValueError(
            f"{path}: not a format soc-hil reads: as a dataset CSV it misses column(s) "
            f"{', '.join(missing)}; as a generic measured CSV it misses {need} (units in "
            f"brackets, soc [-] optional); a measured LG HG2 file has {', '.join(LG_HG2_COLUMNS)}"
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


def _generic_columns(header: list[str]) -> dict[str, tuple[int, str, str]]:
    """{quantity: (column index, unit, header text)} of the generic-format columns of a header
    (a generic measured CSV has all of :data:`GENERIC_REQUIRED`). ``ValueError`` for a quantity
    with a unit soc-hil does not know, or given twice."""
    found: dict[str, tuple[int, str, str]] = {}
    for k, text in enumerate(header):
        name, sep, rest = text.partition("[")
        q = name.strip().lower()
        if q not in GENERIC_UNITS or not sep or not rest.endswith("]"):
            continue
        unit = rest[:-1].strip()
        if unit not in GENERIC_UNITS[q]:
            raise ValueError(
                f"column {text!r}: unit {unit!r} unknown, expected one of "
                f"{', '.join(GENERIC_UNITS[q])}"
            )
        if q in found:
            raise ValueError(f"columns {found[q][2]!r} and {text!r} are both the {q}")
        found[q] = (k, unit, text)
    return found


def _load_generic(path: Path, cols: dict[str, tuple[int, str, str]], current_sign: str) -> Dataset:
    """A generic measured CSV as a :class:`Dataset` (level from its voltage)."""
    order = [q for q in ("time", "current", "voltage", "temperature", "soc") if q in cols]
    data = np.genfromtxt(
        path,
        delimiter=",",
        skip_header=1,
        usecols=[cols[q][0] for q in order],
        ndmin=2,
        encoding="utf-8-sig",
    )
    series = {}
    for j, q in enumerate(order):
        unit = cols[q][1]
        x = np.ascontiguousarray(data[:, j])
        series[q] = x + GENERIC_UNITS[q][unit] if q == "temperature" else x * GENERIC_UNITS[q][unit]
    names = {q: cols[q][2] for q in order}
    current = series["current"] * (1.0 if current_sign == CURRENT_SIGNS[0] else -1.0)
    series["time"] = series["time"] - series["time"][0]  # time since the first row
    soc = series.get("soc")
    return _measured(
        path,
        names,
        series["time"],
        current,
        series["voltage"],
        series["temperature"],
        soc,
        level="cell" if np.nanmax(series["voltage"]) <= CELL_VOLTAGE_MAX_V else "pack",
    )


def _measured(path, names, t, current, v, temp, soc, level: str) -> Dataset:
    """The checks every measured file gets (module docstring); ``names``: header texts."""
    if t.size < 2:
        raise ValueError(f"{path}: fewer than 2 data rows")
    cols = {"time": t, "current": current, "voltage": v, "temperature": temp}
    if soc is not None:
        cols["soc"] = soc
    for q, col in cols.items():
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            raise ValueError(f"{path}: non-finite {names[q]} in data row {bad[0] + 1}")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise ValueError(
            f"{path}: time does not increase at data row {bad[0] + 2} "
            f"({t[bad[0]]!r} s -> {t[bad[0] + 1]!r} s)"
        )
    limit = MAX_STEP_FACTOR * float(np.median(steps))
    bad = np.flatnonzero(steps > limit)
    if bad.size:
        raise ValueError(
            f"{path}: a gap of {steps[bad[0]]:g} s before data row {bad[0] + 2} (more than "
            f"{MAX_STEP_FACTOR:g} x the median step of {limit / MAX_STEP_FACTOR:g} s): "
            "split the file there"
        )
    if soc is None:
        soc = np.full(t.size, np.nan)
    else:
        out = np.flatnonzero((soc < -SOC_SLACK) | (soc > 1.0 + SOC_SLACK))
        if out.size:
            raise ValueError(
                f"{path}: reference {names['soc']} {soc[out[0]]!r} at data row {out[0] + 1} is "
                f"outside 0..1 by more than {SOC_SLACK}"
            )
        soc = np.clip(soc, 0.0, 1.0)
    return Dataset(path.stem, t, current, current.copy(), v, temp, soc, level=level)


def _load_lg_hg2(path: Path, header: list[str]) -> Dataset:
    """A measured LG 18650HG2 drive-cycle file as a cell-level :class:`Dataset`."""
    idx = [header.index(c) for c in LG_HG2_COLUMNS]
    data = np.genfromtxt(
        path, delimiter=",", skip_header=1, usecols=idx, ndmin=2, encoding="utf-8-sig"
    )
    t, v, i, temp, soc = (np.ascontiguousarray(data[:, k]) for k in range(5))
    names = dict(
        zip(("time", "voltage", "current", "temperature", "soc"), LG_HG2_COLUMNS, strict=True)
    )
    # the files count discharge as negative
    return _measured(path, names, t, -i, v, temp, soc, level="cell")


def require_reference(ds: Dataset, what: str) -> Dataset:
    """``ds`` if it has a reference SOC; ``ValueError`` naming the file otherwise."""
    if not np.all(np.isfinite(ds.soc)):
        raise ValueError(f"{ds.name} has no reference SOC column (soc [-]), and {what} needs one")
    return ds


def require_level(ds: Dataset, level: str, what: str) -> Dataset:
    """``ds`` if it is at ``level``; ``ValueError`` naming both levels and the way out."""
    if ds.level != level:
        raise ValueError(
            f"{ds.name} is a {ds.level}-level file and {what} is {level}-level; run it at "
            f"equal I/Q with --scale-to {level} (see --cell-capacity-Ah)"
        )
    return ds


def to_level(ds: Dataset, level: str, cell_capacity_Ah: float = CELL_CAPACITY_AH) -> Dataset:
    """``ds`` at ``level`` ("cell" or "pack") by the I/Q rule: pack current = cell current ×
    25 Ah / ``cell_capacity_Ah``, pack voltage = 14 × cell voltage; SOC, time and temperature
    unchanged. ``ds`` itself when it is at ``level`` already."""
    if level not in ("cell", "pack"):
        raise ValueError(f"level must be 'cell' or 'pack', got {level!r}")
    if not (np.isfinite(cell_capacity_Ah) and cell_capacity_Ah > 0):
        raise ValueError(f"cell capacity must be a positive number of Ah, got {cell_capacity_Ah!r}")
    if ds.level == level:
        return ds
    k_i = PACK_CAPACITY_AH / cell_capacity_Ah
    k_v = float(PACK_N_SERIES)
    if level == "cell":
        k_i, k_v = 1.0 / k_i, 1.0 / k_v
    return replace(
        ds,
        current_A=ds.current_A * k_i,
        current_true_A=ds.current_true_A * k_i,
        voltage_V=ds.voltage_V * k_v,
        level=level,
    )


def with_current_error(ds: Dataset, offset_A: float = 0.0, gain: float = 1.0) -> Dataset:
    """``ds`` with the current the estimator sees read as ``gain × current_A + offset_A``
    (positive offset = more discharge read than flowed); the reference and ``current_true_A``
    are untouched. ``ds`` itself for no error."""
    for name, val in (("current offset", offset_A), ("current gain", gain)):
        if not np.isfinite(val):
            raise ValueError(f"{name} must be a finite number, got {val!r}")
    if not gain > 0:
        raise ValueError(f"current gain must be positive (a factor like 1.01), got {gain!r}")
    if offset_A == 0.0 and gain == 1.0:
        return ds
    return replace(ds, current_A=ds.current_A * gain + offset_A)
