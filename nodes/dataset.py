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

Every file is checked the same way (a dataset CSV too; its time is kept as written):

* one header row of comma-separated names (quoted names allowed); blank lines are skipped, every
  other row has as many fields as the header and a number in each column read, at least 2 rows;
* the reference may start a hair above 1 (a measured one is coulomb-counted from a full charge,
  e.g. 1.0026): values within :data:`SOC_SLACK` of 0..1 are clipped into it, values further out
  are an error naming the row; a generic file without a ``soc`` column has a NaN reference and
  :func:`require_reference` refuses the file for anything that scores against it;
* time steps are kept as read (measured: 0.5–1.1 s, irregular; a measured file's time counts
  from its first row); a step that is not positive, or a gap longer than
  :data:`MAX_STEP_FACTOR` nominal periods, is an error naming the row;
* current, voltage and temperature must lie in :data:`PHYSICAL_RANGES` (the wire's ranges; a
  temperature of -999 is a logger's placeholder, not a reading);
* a reference SOC that moves against the charge the current says flowed (it rises while the
  current discharges) is an error: the current's sign is the other way round (for a generic
  file, ``--current-sign`` says so);
* a non-finite value is an error naming the column and the row (a dataset CSV's other columns,
  such as ``speed_mps``, are kept as read);
* errors show the values in the file's own unit.

In a measured file (the last two formats) the measured current is also ``current_true_A`` (the
reference was counted from it).

:func:`to_level` moves a file between the cell and the 48 V pack at equal I/Q, and
:func:`with_current_error` adds a current-sensor offset and gain error to what the estimator sees.
"""

from __future__ import annotations

import csv
import io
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
#: what a measurement may be [SI units], the wire's ranges (docs/protocol.md): a file outside
#: them could not be sent, and a temperature below absolute zero is a logger's placeholder
PHYSICAL_RANGES = {
    "current": (-10_000.0, 10_000.0, "A"),
    "voltage": (0.0, 1000.0, "V"),
    "temperature": (-273.15, 1000.0, "°C"),
}
#: a reference SOC that moves by more than this, against the charge the current says flowed,
#: means the current's sign is the other way round
SIGN_CHECK_MIN_SOC_SPAN = 0.05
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
    error. Raises ``FileNotFoundError`` for a missing file and ``ValueError`` (one line, naming
    the file and the column or row) for anything else wrong: not a regular file, not UTF-8 text,
    a header only or a single data row, a row with another number of fields than the header, a
    cell that is not a number, and the checks of every format (module docstring).
    """
    path = Path(path)
    if current_sign is not None and current_sign not in CURRENT_SIGNS:
        raise ValueError(
            f"current sign must be one of {', '.join(CURRENT_SIGNS)}, got {current_sign!r}"
        )
    header, body = _read_text(path)
    lg = [c for c in LG_HG2_COLUMNS if c in header]
    if lg == list(LG_HG2_COLUMNS[:-1]):
        raise ValueError(
            f"{path}: an LG HG2 file without its reference column {LG_HG2_COLUMNS[-1]!r} (a "
            "characterisation test?): soc-hil reads the drive cycles, whose SOC [-] it scores "
            "against"
        )
    if all(c in header for c in LG_HG2_COLUMNS):
        fixed = "a measured LG HG2 file"
        generic = None
    else:
        found = _generic_columns(path, header)
        generic = found if all(q in found for q in GENERIC_REQUIRED) else None
        fixed = None if generic else "a dataset CSV"
    if fixed and current_sign is not None:
        raise ValueError(
            f"{path} is {fixed}, whose current sign is fixed by its format: "
            "a current sign applies to generic measured CSVs only"
        )
    if fixed == "a measured LG HG2 file":
        return _load_lg_hg2(path, header, body)
    if generic is not None:
        return _load_generic(path, header, body, generic, current_sign or CURRENT_SIGNS[0])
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
    twice = sorted({h for h in header if h in COLUMNS and header.count(h) > 1})
    if twice:
        raise ValueError(f"{path}: column(s) {', '.join(twice)} given more than once")
    data = _numbers(path, header, body, list(range(len(header))))
    cols = {h: np.ascontiguousarray(data[:, k]) for k, h in enumerate(header)}
    _check(path, {c: (c, cols[c]) for c in REQUIRED_COLUMNS}, "time_s", "soc", "s", 1.0)
    names = {"current": "current_A", "voltage": "voltage_V", "temperature": "temperature_C"}
    _check_physical(path, names, cols["current_A"], cols["voltage_V"], cols["temperature_C"])
    _check_physical(path, {"current": "current_true_A"}, cols["current_true_A"])
    cols["soc"] = np.clip(cols["soc"], 0.0, 1.0)
    _check_sign(path, cols["time_s"], cols["current_true_A"], cols["soc"], None)
    extra = {h: v for h, v in cols.items() if h not in REQUIRED_COLUMNS}
    return Dataset(path.stem, *(cols[c] for c in REQUIRED_COLUMNS), extra=extra)


def _read_text(path: Path) -> tuple[list[str], str]:
    """(header names, the text after the header row with ``\\n`` line ends) of a CSV file;
    ``FileNotFoundError`` if it is missing, ``ValueError`` if it is no UTF-8 text file."""
    if not path.exists():
        raise FileNotFoundError(f"dataset not found: {path}")
    if path.is_dir():
        raise ValueError(f"{path} is a folder, not a data file")
    if not path.is_file():
        raise ValueError(f"{path} is not a regular file (a data file is a CSV text file)")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: not a UTF-8 text file (byte 0x{raw[exc.start]:02x} at offset {exc.start}): "
            "a data file is a CSV text file"
        ) from None
    if "\x00" in text:
        raise ValueError(
            f"{path}: not a text file (it holds NUL bytes): a data file is a CSV text file"
        )
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    line, _, body = text.partition("\n")
    if not line.strip():
        raise ValueError(f"{path}: no header row (the file is empty or starts with a blank line)")
    header = [h.strip() for h in next(csv.reader([line], skipinitialspace=True))]
    if len(header) == 1:
        for sep, name in ((";", "semicolons"), ("\t", "tabs")):
            if sep in line:
                raise ValueError(
                    f"{path}: the header is separated by {name}: soc-hil reads comma-separated "
                    "files"
                )
    if body and not body.endswith("\n"):
        body += "\n"
    return header, body


def _numbers(path: Path, header: list[str], body: str, usecols: list[int]) -> np.ndarray:
    """The numbers of columns ``usecols`` of the data rows of ``body``, shape (rows,
    len(usecols)). Blank lines are skipped; a data row is numbered from 1 after the header.
    ``ValueError`` naming the file and the row: fewer than 2 rows, a row with another number of
    fields than the header, a cell that is empty or not a number."""
    buf = np.frombuffer(body.encode("utf-8"), dtype=np.uint8)
    ends = np.flatnonzero(buf == 10)
    starts = np.empty_like(ends)
    starts[:1] = 0
    starts[1:] = ends[:-1] + 1
    commas = np.flatnonzero(buf == 44)
    fields = np.searchsorted(commas, ends) - np.searchsorted(commas, starts) + 1
    # a line without a comma may be blank: skipped (a file's last lines often are)
    blank = np.zeros(ends.size, dtype=bool)
    for k in np.flatnonzero(fields == 1):
        blank[k] = not buf[starts[k] : ends[k]].tobytes().strip()
    if blank.any():  # drop them: the rows numpy reads are the rows counted here
        body = buf[~np.repeat(blank, ends - starts + 1)].tobytes().decode("utf-8")
        starts, ends, fields = starts[~blank], ends[~blank], fields[~blank]
    n = int(ends.size)
    if n < 2:
        raise ValueError(
            f"{path}: {'no data rows (a header only)' if n == 0 else 'only 1 data row'}: "
            "soc-hil needs at least 2 rows (the sample period is the median step)"
        )
    ncols = len(header)
    for k in np.flatnonzero(fields != ncols):
        line = buf[starts[k] : ends[k]].tobytes().decode("utf-8")
        got = len(next(csv.reader([line]))) if '"' in line else int(fields[k])
        if got != ncols:  # (a quoted cell may hold a comma)
            raise ValueError(
                f"{path}: data row {k + 1} has {got} field(s), the header has {ncols}: "
                f"{_cut(line)!r}"
            )
    try:
        return np.loadtxt(
            io.StringIO(body),
            delimiter=",",
            usecols=usecols,
            ndmin=2,
            quotechar='"',
            comments=None,
            dtype=np.float64,
        )
    except ValueError as exc:
        raise ValueError(_not_a_number(path, header, body, usecols, exc)) from None


def _not_a_number(path: Path, header: list[str], body: str, usecols, exc: Exception) -> str:
    """The message naming the first cell of ``usecols`` that numpy could not read."""
    rows = csv.reader(io.StringIO(body))
    for k, row in enumerate(rows, start=1):
        for j in usecols:
            cell = row[j].strip() if j < len(row) else ""
            if not cell:
                return f"{path}: {header[j]} in data row {k} is empty"
            try:
                float(cell)
            except ValueError:
                return f"{path}: {header[j]} in data row {k} is not a number: {_cut(cell)!r}"
    return f"{path}: cannot read the numbers: {str(exc).splitlines()[0]}"


def _cut(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _num(x) -> str:
    """A value of a file as a plain number (the shortest text that reads back the same)."""
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


def _generic_columns(path: Path, header: list[str]) -> dict[str, tuple[int, str, str]]:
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
                f"{path}: column {text!r}: unit {unit!r} unknown, expected one of "
                f"{', '.join(GENERIC_UNITS[q])}"
            )
        if q in found:
            raise ValueError(f"{path}: columns {found[q][2]!r} and {text!r} are both the {q}")
        found[q] = (k, unit, text)
    return found


def _load_generic(
    path: Path,
    header: list[str],
    body: str,
    cols: dict[str, tuple[int, str, str]],
    current_sign: str,
) -> Dataset:
    """A generic measured CSV as a :class:`Dataset` (level from its voltage)."""
    order = [q for q in ("time", "current", "voltage", "temperature", "soc") if q in cols]
    data = _numbers(path, header, body, [cols[q][0] for q in order])
    raw = {q: (cols[q][2], np.ascontiguousarray(data[:, j])) for j, q in enumerate(order)}
    soc_factor = GENERIC_UNITS["soc"][cols["soc"][1]] if "soc" in cols else 1.0
    _check(path, raw, "time", "soc", cols["time"][1], soc_factor)
    series = {}
    for q, (_, x) in raw.items():
        unit = cols[q][1]
        series[q] = x + GENERIC_UNITS[q][unit] if q == "temperature" else x * GENERIC_UNITS[q][unit]
    current = series["current"] * (1.0 if current_sign == CURRENT_SIGNS[0] else -1.0)
    t = series["time"] - series["time"][0]  # time since the first row
    soc = np.clip(series["soc"], 0.0, 1.0) if "soc" in series else np.full(t.size, np.nan)
    level = "cell" if np.max(series["voltage"]) <= CELL_VOLTAGE_MAX_V else "pack"
    v, temp = series["voltage"], series["temperature"]
    names = {q: cols[q][2] for q in ("current", "voltage", "temperature")}
    _check_physical(path, names, current, v, temp)
    if "soc" in series:
        _check_sign(path, t, current, soc, "--current-sign " + _other_sign(current_sign))
    return Dataset(path.stem, t, current, current.copy(), v, temp, soc, level=level)


def _check(
    path: Path,
    cols: dict[str, tuple[str, np.ndarray]],
    time: str,
    soc: str,
    time_unit: str,
    soc_factor: float,
) -> None:
    """The checks every file gets (module docstring), on its columns as read: ``cols`` maps a
    key to (header text, values in the file's unit); ``time`` and ``soc`` are the keys of the
    time and the reference (``soc`` may be missing), ``soc_factor`` turns the reference's unit
    into a fraction. ``ValueError`` naming the file, the column and the row, values in the
    file's own unit."""
    first = {key: np.flatnonzero(~np.isfinite(x))[:1] for key, (_, x) in cols.items()}
    bad = {key: int(k[0]) for key, k in first.items() if k.size}
    if bad:
        key = min(bad, key=bad.get)  # the first row with one, then the first column
        name, x = cols[key]
        raise ValueError(
            f"{path}: non-finite {name} in data row {bad[key] + 1}: {_num(x[bad[key]])}"
        )
    t = cols[time][1]
    steps = np.diff(t)
    down = np.flatnonzero(steps <= 0)
    if down.size:
        k = int(down[0])
        raise ValueError(
            f"{path}: time does not increase at data row {k + 2} "
            f"({_num(t[k])} {time_unit} -> {_num(t[k + 1])} {time_unit})"
        )
    median = float(np.median(steps))
    gaps = np.flatnonzero(steps > MAX_STEP_FACTOR * median)
    if gaps.size:
        k = int(gaps[0])
        raise ValueError(
            f"{path}: a gap of {steps[k]:g} {time_unit} before data row {k + 2} (more than "
            f"{MAX_STEP_FACTOR:g} x the median step of {median:g} {time_unit}): "
            "split the file there"
        )
    if soc in cols:
        name, x = cols[soc]
        frac = x * soc_factor
        out = np.flatnonzero((frac < -SOC_SLACK) | (frac > 1.0 + SOC_SLACK))
        if out.size:
            k = int(out[0])
            raise ValueError(
                f"{path}: reference {name} {_num(x[k])} at data row {k + 1} is outside "
                f"0..{1.0 / soc_factor:g} by more than {SOC_SLACK / soc_factor:g}"
            )


def _check_physical(path: Path, names: dict[str, str], current, voltage=None, temperature=None):
    """``ValueError`` naming the file, column and row of the first value outside
    :data:`PHYSICAL_RANGES` (values in SI units; ``names``: quantity -> header text)."""
    for q, x in (("current", current), ("voltage", voltage), ("temperature", temperature)):
        if x is None:
            continue
        lo, hi, unit = PHYSICAL_RANGES[q]
        out = np.flatnonzero((x < lo) | (x > hi))
        if out.size:
            k = int(out[0])
            why = (
                "below absolute zero (a placeholder for a missing value?)"
                if q == "temperature" and x[k] < lo
                else f"outside {lo:g}..{hi:g} {unit}"
            )
            raise ValueError(
                f"{path}: {names[q]} at data row {k + 1} is {_num(x[k])} {unit}: {why}"
            )


def _other_sign(sign: str) -> str:
    return CURRENT_SIGNS[1 - CURRENT_SIGNS.index(sign)]


def discharged_Ah(time_s, current_A) -> np.ndarray:
    """Charge discharged since the first row [Ah], shape (n,): row k's current over the step
    that ends at it (positive current = discharge)."""
    return np.concatenate([[0.0], np.cumsum(current_A[1:] * np.diff(time_s))]) / 3600.0


def _check_sign(path: Path, time_s, current_A, soc, fix: str | None) -> None:
    """``ValueError`` when the reference SOC moves against the charge the current says flowed
    (it rises with the discharged charge): the current's sign is the other way round. Only a
    reference that moves by more than :data:`SIGN_CHECK_MIN_SOC_SPAN` is judged. ``fix``: the
    flag that flips the sign, if the format has one."""
    fall = soc[0] - soc
    if not np.ptp(fall) > SIGN_CHECK_MIN_SOC_SPAN:
        return
    charge = discharged_Ah(time_s, current_A)
    agree = float(charge @ fall) / (float(np.linalg.norm(charge) * np.linalg.norm(fall)) or 1.0)
    if agree < -0.5:
        how = f"pass {fix}" if fix else "its format fixes the sign: the file is inconsistent"
        raise ValueError(
            f"{path}: the reference SOC rises as the current discharges (and falls as it "
            f"charges): the current's sign is the other way round ({how})"
        )


def _load_lg_hg2(path: Path, header: list[str], body: str) -> Dataset:
    """A measured LG 18650HG2 drive-cycle file as a cell-level :class:`Dataset`."""
    data = _numbers(path, header, body, [header.index(c) for c in LG_HG2_COLUMNS])
    keys = ("time", "voltage", "current", "temperature", "soc")
    raw = {
        q: (c, np.ascontiguousarray(data[:, k]))
        for k, (q, c) in enumerate(zip(keys, LG_HG2_COLUMNS, strict=True))
    }
    _check(path, raw, "time", "soc", "s", 1.0)
    t, v, i, temp, soc = (raw[q][1] for q in keys)
    t = t - t[0]  # time since the first row, as for a generic file (a cut file starts late)
    current = -i  # the files count discharge as negative
    names = {q: raw[q][0] for q in ("current", "voltage", "temperature")}
    _check_physical(path, names, current, v, temp)
    soc = np.clip(soc, 0.0, 1.0)
    _check_sign(path, t, current, soc, None)
    return Dataset(path.stem, t, current, current.copy(), v, temp, soc, level="cell")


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
