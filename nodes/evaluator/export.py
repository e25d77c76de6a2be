"""Write a run's rerun recordings as automotive measurement files: MDF4, CSV or Parquet.

RUN is a run folder (recordings/<run>) or a run name under ./recordings. Every recording
<layout>_<dataset>.rrd becomes one file <layout>_<dataset>.mf4 (ASAM MDF 4.10, the format of
CANape and INCA, written with asammdf), .csv (its metadata in <layout>_<dataset>.csv.json) or
.parquet, in --out (default: RUN itself); the files written are printed.

One row per sample: time_s [s] (the MDF master channel), seq, then every series of the
recording named after its entity path with "/" -> "_" (soc_reference, soc_sim, soc_hil [-,
fraction], error_hil_abs_pct [%], pack_current_A [A], ...). A series without a value at a
sample (a lost HIL estimate) holds NaN there, and in MDF4 the sample's invalidation bit is set.
The run's metadata (layout, dataset, level, moving-average window, the recording's summary.json
rows, the run's keys) goes into the file: the MDF4 header and an embedded soc_hil.json, the
CSV's sidecar JSON, the Parquet schema metadata. MDF4 needs asammdf (the [report] extra).

  soc-hil export recordings/RUN --format mf4
  soc-hil export recordings/RUN --format parquet --out /tmp/parquet
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from nodes.errors import UserError

log = logging.getLogger(__name__)

FORMATS = ("mf4", "csv", "parquet")
#: the time base: plant time of each sample [s] (the MDF master channel)
TIME = "time_s"
#: the sample number (the recording's ``seq`` timeline)
SEQ = "seq"
#: the unit written for SOC fractions (the recorder's "fraction")
FRACTION_UNIT = "-"
#: the metadata's key in Parquet schema metadata, and the MDF4 attachment's name
META_KEY = "soc_hil"
MDF_ATTACHMENT = "soc_hil.json"
EXPORT_FORMAT = "soc-hil export 1"


def channel_name(entity: str) -> str:
    """The channel (column) name of a rerun entity: ``soc/hil`` -> ``soc_hil``."""
    return entity.strip("/").replace("/", "_")


@dataclass(frozen=True)
class Channel:
    """One column of an exported table: name, unit, rerun entity (None for time_s and seq)."""

    name: str
    unit: str
    entity: str | None
    description: str

    @property
    def comment(self) -> str:
        """The MDF channel comment: what it is and where it came from."""
        where = f"rerun entity /{self.entity}" if self.entity else f"rerun timeline {self.name}"
        return f"{self.description}; {where}"


@dataclass(frozen=True)
class Table:
    """A recording as columns on one sample grid: ``columns[name]`` has shape (n,) for every
    channel; ``time_s`` float64 [s], ``seq`` int64, the series float64 (NaN = no value)."""

    channels: tuple[Channel, ...]
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.columns[SEQ].size)


def _series_channel(entity: str, level: str) -> Channel:
    from nodes.evaluator.recorder import SERIES

    s = SERIES.get(entity)
    if s is None:
        return Channel(channel_name(entity), "", entity, entity)
    unit = FRACTION_UNIT if s.unit == "fraction" else s.unit
    desc = s.description
    if level == "cell" and entity.startswith("pack/"):
        desc = desc.replace("pack", "cell")  # a cell run's pack/* hold the cell's values
    return Channel(channel_name(entity), unit, entity, desc)


def recording_table(
    columns: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], level: str = "pack"
) -> Table:
    """The table of a recording (pure): ``columns`` as from ``recorder.read_columns``
    (entity -> (seq int64, time_s float64 [s], values float64), each shape (k,)).

    The grid is the union of every series' seq numbers, in order; ``time_s`` of a sample is
    its recorded time (the same in every series holding it). Every entity of ``recorder.SERIES``
    becomes a column (all NaN if the recording lacks it), in that order, then any other entity.
    Raises ValueError when a sample has no time or two series disagree on it.
    """
    from nodes.evaluator.recorder import SERIES

    entities = list(SERIES) + sorted(e for e in columns if e not in SERIES)
    present = [columns[e] for e in entities if e in columns]
    seqs = [np.asarray(c[0], dtype=np.int64) for c in present]
    grid = np.unique(np.concatenate(seqs)) if seqs else np.empty(0, dtype=np.int64)
    time_s = np.full(grid.size, np.nan)
    out: dict[str, np.ndarray] = {TIME: time_s, SEQ: grid}
    channels = [
        Channel(TIME, "s", None, "plant time of the sample"),
        Channel(SEQ, "", None, "sample number of the run, from 0"),
    ]
    for entity in entities:
        channels.append(_series_channel(entity, level))
        col = np.full(grid.size, np.nan)
        if entity in columns:
            seq, t, values = columns[entity]
            idx = np.searchsorted(grid, np.asarray(seq, dtype=np.int64))
            col[idx] = np.asarray(values, dtype=np.float64)
            t = np.asarray(t, dtype=np.float64)
            have = time_s[idx]
            clash = np.isfinite(have) & np.isfinite(t) & (have != t)
            if clash.any():
                bad = int(np.asarray(seq)[clash][0])
                raise ValueError(f"series {entity} has another time_s at seq {bad}")
            fill = np.isnan(have)
            time_s[idx[fill]] = t[fill]
        out[channel_name(entity)] = col
    if np.isnan(time_s).any():
        bad = int(grid[np.flatnonzero(np.isnan(time_s))[0]])
        raise ValueError(f"sample seq {bad} has no time_s")
    return Table(tuple(channels), out)


def _jsonable(value: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def run_metadata(
    rrd: Path, table: Table, props: dict, info: dict, rows: list, level: str
) -> dict[str, Any]:
    """The metadata of one exported recording (a JSON object, the same in every format).

    ``props``: the recording's properties (layout, dataset, ma_window); ``info``: the top-level
    keys of summary.json; ``rows``: its rows (``SummaryRow``), of which the last "sim" and the
    last "hil" of this layout x dataset are kept; when the recording names its run
    (``run_id``) and a "hil" row has it, that row and the "sim" row before it.
    """
    from nodes.evaluator.summary import norm_dataset, norm_layout

    layout = str(props.get("layout", rrd.stem))
    dataset = str(props.get("dataset", ""))
    key = (norm_layout(layout), norm_dataset(dataset))
    modes: dict[str, dict] = {}
    run_id = props.get("run_id")
    for row in rows:
        if row.key != key:
            continue
        if row.mode == "hil" and run_id is not None and row.run_id == run_id:
            modes["hil"] = row.to_dict()
            break  # this recording's run: its sim row came just before it
        modes[row.mode] = row.to_dict()
    return _jsonable(
        {
            "format": EXPORT_FORMAT,
            "source": rrd.name,
            "layout": layout,
            "dataset": dataset,
            "level": level,
            "ma_window": props.get("ma_window"),
            "recording_start_utc": _utc(props.get("start_time_ns")),
            "samples": len(table),
            "sim": modes.get("sim"),
            "hil": modes.get("hil"),
            "run": info,
            "channels": [
                {"name": c.name, "unit": c.unit, "entity": c.entity, "description": c.description}
                for c in table.channels
            ],
        }
    )


def _utc(ns: Any) -> str | None:
    """ISO 8601 UTC time of ``ns`` nanoseconds since the Unix epoch (None: unknown)."""
    if not isinstance(ns, int):
        return None
    t = datetime.fromtimestamp(ns // 1_000_000_000, tz=UTC)
    return t.replace(microsecond=ns % 1_000_000_000 // 1000).isoformat()


def _atomic(path: Path, write: Callable[[Path], Path | None]) -> Path:
    """Write ``path`` through a temporary file of the same folder and suffix, then rename."""
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        written = Path(write(tmp) or tmp)
        os.replace(written, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _prop(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))


def _flat(d: dict | None) -> dict[str, str]:
    """A metadata row as MDF header properties: scalars as text, one level of dicts flattened."""
    out: dict[str, str] = {}
    for k, v in (d or {}).items():
        if isinstance(v, dict) and all(not isinstance(x, dict | list) for x in v.values()):
            out.update({f"{k}_{kk}": _prop(vv) for kk, vv in v.items()})
        else:
            out[k] = _prop(v)
    return out


def _header_comment(meta: dict) -> str:
    """The MDF4 header comment (``<HDcomment>`` XML): a line of text and the common-properties
    trees ``recording``, ``sim``, ``hil`` and ``run`` of ``meta`` (values as text)."""
    import xml.etree.ElementTree as ET

    root = ET.Element("HDcomment")
    ET.SubElement(root, "TX").text = (
        f"soc-hil recording {meta['source']}: {meta['layout']} {meta['dataset']} "
        f"({meta['level']} level); all metadata in the attachment {MDF_ATTACHMENT}"
    )
    common = ET.SubElement(root, "common_properties")
    recording = {k: meta[k] for k in ("source", "layout", "dataset", "level", "ma_window")}
    trees = {"recording": recording | {"samples": meta["samples"]}}
    trees |= {k: meta[k] for k in ("sim", "hil", "run") if meta[k]}
    for name, values in trees.items():
        tree = ET.SubElement(common, "tree", name=name)
        for key, value in _flat(values).items():
            ET.SubElement(tree, "e", name=key).text = value
    return ET.tostring(root, encoding="unicode")


def write_mf4(table: Table, meta: dict, path: Path) -> Path:
    """Write ``table`` as MDF 4.10 (one channel group, master ``time_s`` [s]).

    Float channels get an invalidation bit per sample, set where the value is NaN. The header
    holds the metadata: its text names the recording, its common properties the trees
    ``recording``, ``sim``, ``hil`` and ``run`` (values as text, JSON for non-strings), and
    the full ``meta`` is embedded as the attachment ``soc_hil.json``.
    """
    from asammdf import MDF, Signal

    t = table.columns[TIME]
    signals = []
    for ch in table.channels[1:]:
        values = table.columns[ch.name]
        invalid = np.isnan(values) if values.dtype.kind == "f" else None
        signals.append(
            Signal(
                values,
                t,
                unit=ch.unit,
                name=ch.name,
                comment=ch.comment,
                invalidation_bits=invalid if invalid is not None and invalid.any() else None,
                master_metadata=(TIME, 1),  # 1: time synchronisation, unit s
            )
        )
    title = f"{meta['layout']} {meta['dataset']}".strip()

    def write(tmp: Path) -> Path:
        with MDF(version="4.10") as mdf:
            mdf.header.comment = _header_comment(meta)
            mdf.header.project = "soc-hil"
            mdf.header.subject = title
            if meta.get("recording_start_utc"):  # else asammdf's default: now
                mdf.header.start_time = datetime.fromisoformat(meta["recording_start_utc"])
            mdf.append(signals, acq_name=title, comment=f"soc-hil recording {meta['source']}")
            mdf.groups[-1].channels[0].comment = table.channels[0].comment
            mdf.attach(
                json.dumps(meta, indent=1).encode(),
                file_name=MDF_ATTACHMENT,
                comment="soc-hil run metadata",
                mime="application/json",
            )
            return Path(mdf.save(tmp, overwrite=True))

    return _atomic(path, write)


def _csv_cells(values: np.ndarray) -> list[str]:
    if values.dtype.kind in "iu":
        return [str(v) for v in values.tolist()]
    return ["NaN" if v != v else repr(v) for v in values.tolist()]


def write_csv(table: Table, meta: dict, path: Path) -> list[Path]:
    """Write ``table`` as CSV (header row of channel names; floats as Python's shortest repr,
    ``NaN`` where absent) and ``meta`` as the sidecar ``<path>.json``: [csv, sidecar]."""
    names = [c.name for c in table.channels]
    cols = [_csv_cells(table.columns[n]) for n in names]

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(names)
            w.writerows(zip(*cols, strict=True))

    def write_meta(tmp: Path) -> None:
        tmp.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")

    sidecar = path.with_name(path.name + ".json")
    return [_atomic(path, write), _atomic(sidecar, write_meta)]


def write_parquet(table: Table, meta: dict, path: Path) -> Path:
    """Write ``table`` as Parquet: one column per channel (NaN where absent), each field's
    metadata ``unit``/``entity``/``description``, ``meta`` as JSON under the schema key
    ``soc_hil``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    fields = [
        pa.field(
            c.name,
            pa.from_numpy_dtype(table.columns[c.name].dtype),
            nullable=False,
            metadata={"unit": c.unit, "entity": c.entity or "", "description": c.description},
        )
        for c in table.channels
    ]
    schema = pa.schema(fields, metadata={META_KEY: json.dumps(meta)})
    arrow = pa.table([pa.array(table.columns[c.name]) for c in table.channels], schema=schema)
    return _atomic(path, lambda tmp: pq.write_table(arrow, tmp))


def _level(props: dict) -> str:
    """The recording's level ("pack"/"cell"): its ``level`` property ("pack" if it has none)."""
    return str(props["level"]) if props.get("level") in ("pack", "cell") else "pack"


def export_recording(
    rrd: Path,
    fmt: str,
    out_dir: Path | None = None,
    *,
    info: dict | None = None,
    rows: list | None = None,
) -> list[Path]:
    """Export one ``.rrd`` as ``fmt`` ("mf4", "csv" or "parquet") into ``out_dir`` (default:
    beside it); the files written. ``info``/``rows``: summary.json's top-level keys and rows
    (``SummaryRow``; default: read from the recording's folder)."""
    from nodes.evaluator.recorder import read_columns, read_properties
    from nodes.evaluator.summary import load_summary

    if fmt not in FORMATS:
        raise ValueError(f"bad format {fmt!r}: expected one of {', '.join(FORMATS)}")
    rrd = Path(rrd)
    if info is None or rows is None:
        loaded_info, loaded_rows = load_summary(rrd.parent)
        info = loaded_info if info is None else info
        rows = loaded_rows if rows is None else rows
    try:
        props = read_properties(rrd)
        level = _level(props)
        columns = read_columns(rrd)
    except RuntimeError as exc:  # rerun's reader on a damaged or truncated file
        raise ValueError(str(exc)) from exc
    table = recording_table(columns, level)
    meta = run_metadata(rrd, table, props, info, rows, level)
    out_dir = Path(out_dir) if out_dir is not None else rrd.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{rrd.stem}.{fmt}"
    if fmt == "mf4":
        written = [write_mf4(table, meta, target)]
    elif fmt == "csv":
        written = write_csv(table, meta, target)
    else:
        written = [write_parquet(table, meta, target)]
    log.info("exported %s (%d samples): %s", rrd, len(table), ", ".join(map(str, written)))
    return written


def check_format(fmt: str) -> None:
    """UserError when ``fmt`` needs a package that is not installed (asammdf for mf4)."""
    if fmt == "mf4" and importlib.util.find_spec("asammdf") is None:
        raise UserError("MDF4 needs asammdf: pip install 'soc-hil[report]' (or asammdf)")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="run folder or run name under ./recordings")
    parser.add_argument("--format", required=True, choices=FORMATS, help="file format to write")
    parser.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="where to write (default: RUN)"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace files of the same names in --out (without it, a file there is an error, "
        "nothing is written; in RUN itself a recording's earlier export is always replaced)",
    )


def run(args: argparse.Namespace) -> int:
    from nodes.evaluator.summary import load_summary
    from nodes.evaluator.view import resolve_run

    try:
        run_dir = resolve_run(args.run)
    except FileNotFoundError as exc:
        raise UserError(str(exc)) from None
    if not run_dir.is_dir():
        raise UserError(f"bad RUN {args.run!r}: not a run folder")
    files = sorted(run_dir.glob("*.rrd"))
    if not files:
        raise UserError(f"bad RUN {args.run!r}: no .rrd recordings in {run_dir}")
    check_format(args.format)
    try:
        info, rows = load_summary(run_dir)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    out = args.out
    if out is not None and not args.overwrite and out.resolve() != run_dir.resolve():
        # another folder may hold the exports of another run under the same names
        there = [out / f"{rrd.stem}.{args.format}" for rrd in files]
        clash = [p for p in there if p.exists()]
        if clash:
            raise UserError(
                f"{clash[0]} exists ({len(clash)} of {len(there)} files to write): pass "
                "--overwrite to replace them, or another --out; nothing was written"
            )
    for rrd in files:
        try:
            written = export_recording(rrd, args.format, args.out, info=info, rows=rows)
        except (OSError, ValueError) as exc:
            raise UserError(f"cannot export {rrd}: {exc}") from None
        for path in written:
            print(path)
    return 0
