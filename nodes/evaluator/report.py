"""Regenerate a run's report.md and PNG figures from its summary.json and .rrd recordings.

RUN is a run folder (recordings/<run>) or a run name under ./recordings; without RUN the newest
run is used. Nothing is re-run: the report holds the paper's Table 5 replica (simulation vs HIL,
MSPE and MAPE, the paper's values beside), the link counts (received, lost, duplicates, late,
latency), models, git commit, transport and pacing, and per layout x dataset the figures of SOC
and absolute error (paper Figs. 11-14) and of current and voltage with their moving averages
(Figs. 9-10; they need matplotlib, the ``[report]`` extra). ``--update-readme FILE`` also
writes the run's Table 5 into the results block of FILE (the project's README).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nodes.evaluator.summary import SummaryRow, as_float, load_summary, norm_dataset, norm_layout

log = logging.getLogger(__name__)

REPORT_NAME = "report.md"

#: The paper's Table 5 (HIL assessment), SOC errors as fractions (MSPE in fraction²).
#: MAPE is the paper's maximum absolute SOC error (eq. 9). See ../shared/paper-table5.md.
PAPER_TABLE5: dict[tuple[str, str], dict[str, float | None]] = {
    ("layout1", "test_a"): {"mspe": None, "mape": 0.0146},
    ("layout1", "test_b"): {"mspe": None, "mape": 0.0164},
    ("layout2", "test_a"): {"mspe": None, "mape": 0.0142},
    ("layout2", "test_b"): {"mspe": None, "mape": 0.0068},
}

#: the README's results block, between these two lines
README_BEGIN = "<!-- results:begin"
README_END = "<!-- results:end -->"

Key = tuple[str, str]


def _label_layout(layout: str) -> str:
    m = re.fullmatch(r"layout(\d+)", layout)
    return f"layout {m.group(1)}" if m else layout


def _label_dataset(dataset: str) -> str:
    m = re.fullmatch(r"test_([a-z])", dataset)
    return f"test {m.group(1).upper()}" if m else dataset


def fmt_pct(value: Any, digits: int = 2) -> str:
    """A fraction as percent (``0.0146`` -> ``1.46 %``); ``n/a`` when missing."""
    x = as_float(value)
    return "n/a" if x is None else f"{100.0 * x:.{digits}f} %"


def fmt_mspe(value: Any) -> str:
    """MSPE (fraction squared) in scientific notation; ``n/a`` when missing."""
    x = as_float(value)
    return "n/a" if x is None else f"{x:.2e}"


def fmt_int(value: Any) -> str:
    x = as_float(value)
    return "n/a" if x is None else f"{round(x):,}"


def fmt_ms(value: Any) -> str:
    """A duration with 3 significant digits (whole numbers from 100 up); ``n/a`` when missing."""
    x = as_float(value)
    if x is None:
        return "n/a"
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def _table(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    align = align or "l" * len(header)
    marks = {"l": "---", "r": "---:", "c": ":---:"}
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(marks[a] for a in align) + "|",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


@dataclass
class ReportInput:
    """What a report is made of: the summary, the recordings and the figures drawn."""

    run_dir: Path
    info: dict
    grouped: dict[Key, dict[str, SummaryRow]]
    recordings: dict[Key, tuple[Path, dict]] = field(default_factory=dict)
    figs: dict[Key, list[tuple[str, str]]] = field(default_factory=dict)
    figures_note: str | None = None
    #: runs in summary.json that a later run of the same layout x dataset hides in the tables
    earlier_runs: int = 0

    @property
    def keys(self) -> list[Key]:
        return sorted(set(self.grouped) | set(self.recordings))


def group_rows(rows: list[SummaryRow]) -> dict[Key, dict[str, SummaryRow]]:
    """(layout, dataset) -> mode ("sim"/"hil") -> row (the last one of each wins)."""
    out: dict[Key, dict[str, SummaryRow]] = {}
    for row in rows:
        out.setdefault(row.key, {})[row.mode] = row
    return out


def _recordings(run_dir: Path) -> dict[tuple[str, str], tuple[Path, dict]]:
    """(layout, dataset) -> (.rrd file, its properties); keys from the properties or the name.
    Of several recordings of one key (runs repeated in one folder) the newest, as the rows."""
    from nodes.evaluator.recorder import read_properties

    out: dict[tuple[str, str], tuple[Path, dict]] = {}
    for path in sorted(Path(run_dir).glob("*.rrd"), key=lambda p: (p.stat().st_mtime, p.name)):
        try:
            props = read_properties(path)
        except Exception as exc:  # a damaged file must not stop the report
            log.warning("cannot read %s: %s", path, exc)
            props = {}
        if "layout" in props and "dataset" in props:
            key = (norm_layout(props["layout"]), norm_dataset(props["dataset"]))
        else:
            layout, _, dataset = path.stem.partition("_")
            key = (norm_layout(layout), norm_dataset(dataset))
        out[key] = (path, props)
    return out


def _metrics_from_recording(cols: dict, estimate: str) -> dict | None:
    """soc_metrics of ``soc/<estimate>`` against the reference, over the samples both have."""
    from nodes.metrics import soc_metrics

    if "soc/reference" not in cols or f"soc/{estimate}" not in cols:
        return None
    ref_seq, _, ref = cols["soc/reference"]
    est_seq, _, est = cols[f"soc/{estimate}"]
    common, i_ref, i_est = np.intersect1d(
        ref_seq, est_seq, assume_unique=False, return_indices=True
    )
    if common.size == 0:
        return None
    return soc_metrics(ref[i_ref], est[i_est])


def have_matplotlib() -> bool:
    """Whether the figures can be drawn (matplotlib, the ``[report]`` extra, is installed)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _draw_figures(rep: ReportInput) -> None:
    """Figures per recording; metrics missing from the summary are taken from the recording."""
    from nodes.evaluator.recorder import DEFAULT_MA_WINDOW, read_columns

    draw = have_matplotlib()
    if not draw:
        rep.figures_note = (
            "Figures need matplotlib: `pip install 'soc-hil[report]'`, then `soc-hil report RUN`."
        )
    for key in sorted(rep.recordings):
        path, props = rep.recordings[key]
        try:
            cols = read_columns(path)
        except Exception as exc:
            log.warning("cannot read %s: %s", path, exc)
            continue
        if draw:
            from nodes.evaluator import figures

            series = {e: (c[1], c[2]) for e, c in cols.items()}
            title = f"{_label_layout(key[0])}, {_label_dataset(key[1])}"
            stem = f"{key[0]}_{key[1]}"
            soc_png = figures.soc_figure(series, rep.run_dir / f"fig_soc_{stem}.png", title=title)
            sig_png = figures.signals_figure(
                series,
                rep.run_dir / f"fig_signals_{stem}.png",
                title=title,
                ma_window=int(props.get("ma_window", DEFAULT_MA_WINDOW)),
            )
            rep.figs[key] = [
                (f"SOC and absolute error, {title}", soc_png.name),
                (f"current and voltage with moving averages, {title}", sig_png.name),
            ]
        for mode in ("sim", "hil"):
            row = rep.grouped.setdefault(key, {}).get(mode)
            if row is None or row.mape is None:
                m = _metrics_from_recording(cols, mode)
                if m is not None:
                    base = row or SummaryRow(key[0], key[1], mode)
                    rep.grouped[key][mode] = base.with_metrics(m, from_recording=True)


def write_report(run_dir: Path) -> Path:
    """Write ``run_dir/report.md`` and its PNG figures from summary.json and the .rrd files.

    Missing figures of the summary are shown as ``n/a``; a layout x dataset without a summary
    row gets its metrics from the recording itself. Returns the path of report.md.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no run folder {run_dir}")
    info, rows = load_summary(run_dir)
    grouped = group_rows(rows)
    hil_rows = sum(r.mode == "hil" for r in rows)
    rep = ReportInput(run_dir, info, grouped, _recordings(run_dir))
    rep.earlier_runs = hil_rows - sum("hil" in modes for modes in grouped.values())
    if not rep.grouped and not rep.recordings:
        raise FileNotFoundError(
            f"nothing to report in {run_dir}: no summary.json and no .rrd files"
        )
    _draw_figures(rep)
    out = run_dir / REPORT_NAME
    out.write_text(render(rep), encoding="utf-8")
    log.info("report written: %s", out)
    return out


def render(rep: ReportInput) -> str:
    """report.md as text, section by section."""
    name = rep.info.get("run") or rep.run_dir.resolve().name
    lines: list[str] = [f"# soc-hil run `{name}`", ""]
    if rep.earlier_runs:
        lines += [
            f"The tables show the last run of each layout × dataset; {rep.earlier_runs} "
            "earlier run(s) of the same layout × dataset are in summary.json and keep their "
            "recordings (listed at the end).",
            "",
        ]
    for (layout, dataset), modes in sorted(rep.grouped.items()):
        hil = modes.get("hil")
        if hil is not None and hil.aborted:
            lines += [
                f"**{_label_layout(layout)} on {_label_dataset(dataset)} did not complete**: "
                f"{hil.abort_reason or 'aborted'}; its figures are of the samples it has.",
                "",
            ]
    for section in (
        _run_section,
        _table5_section,
        _accuracy_section,
        _link_section,
        _plant_section,
        _models_section,
        _figures_section,
        _recordings_section,
    ):
        lines += section(rep)
    return "\n".join(lines)


def _run_section(rep: ReportInput) -> list[str]:
    info = rep.info
    transports = sorted(
        {r.transport for g in rep.grouped.values() for r in g.values() if r.transport}
    )
    if info.get("transport") and not transports:
        transports = [str(info["transport"])]
    rows = [
        ["git commit", f"`{info['git_commit']}`" if info.get("git_commit") else "n/a"],
        ["transport", ", ".join(transports) or "n/a"],
        ["pacing", str(info.get("pace") or "n/a")],
    ]
    shown = ("run", "git_commit", "pace", "models", "transport", "plant", "datasets")
    rows += [
        [str(k), str(v)]
        for k, v in info.items()
        if k not in shown and not isinstance(v, dict | list)
    ]
    datasets = info.get("datasets")
    if isinstance(datasets, dict):
        rows += [
            [f"dataset {_label_dataset(norm_dataset(name))}", f"`{where}`"]
            for name, where in datasets.items()
        ]
    return [_table(["run", "value"], rows), ""]


def _table5_section(rep: ReportInput) -> list[str]:
    rows = []
    for key in rep.keys:
        sim = rep.grouped.get(key, {}).get("sim")
        hil = rep.grouped.get(key, {}).get("hil")
        paper = PAPER_TABLE5.get(key, {})
        rows.append(
            [
                _label_layout(key[0]),
                _label_dataset(key[1]),
                fmt_mspe(sim and sim.mspe),
                fmt_mspe(hil and hil.mspe),
                fmt_mspe(paper.get("mspe")),
                fmt_pct(sim and sim.mape),
                fmt_pct(hil and hil.mape),
                fmt_pct(paper.get("mape")),
                identical_text(hil, "yes", "no"),
            ]
        )
    header = [
        "layout",
        "dataset",
        "MSPE sim",
        "MSPE HIL",
        "MSPE paper",
        "MAPE sim",
        "MAPE HIL",
        "MAPE paper",
        "HIL = sim bit for bit",
    ]
    out = [
        "## Table 5: simulation vs HIL",
        "",
        _table(header, rows, "llrrrrrrc"),
        "",
        "MSPE = mean squared SOC error (SOC as a fraction, paper eq. 8); MAPE = maximum absolute "
        "SOC error (paper eq. 9). Paper values: its Table 5; n/a where not available.",
        "",
    ]
    if any(r.from_recording for g in rep.grouped.values() for r in g.values()):
        out += ["Entries missing from summary.json were computed from the recordings.", ""]
    return out


def _accuracy_section(rep: ReportInput) -> list[str]:
    rows = []
    for key in rep.keys:
        for mode in ("sim", "hil"):
            e = rep.grouped.get(key, {}).get(mode)
            if e:
                rows.append(
                    [
                        _label_layout(key[0]),
                        _label_dataset(key[1]),
                        mode.upper() if mode == "hil" else mode,
                        fmt_pct(e.rmse, 3),
                        fmt_pct(e.mae, 3),
                        fmt_int(e.samples),
                    ]
                )
    header = ["layout", "dataset", "mode", "RMSE", "MAE", "samples"]
    return ["### Other accuracy figures", "", _table(header, rows, "lllrrr"), ""]


def _link_section(rep: ReportInput) -> list[str]:
    rows = []
    for key in rep.keys:
        e = rep.grouped.get(key, {}).get("hil")
        if not e:
            continue
        lat = e.latency_ms
        rows.append(
            [
                _label_layout(key[0]),
                _label_dataset(key[1]),
                str(e.transport or "n/a"),
                fmt_int(e.samples),
                fmt_int(e.received),
                fmt_int(e.lost),
                fmt_int(e.duplicates),
                fmt_int(e.late),
                fmt_ms(lat.get("p50")),
                fmt_ms(lat.get("p99")),
                fmt_ms(lat.get("max")),
                fmt_ms(e.compute_us_p50),
            ]
        )
    out = ["## Link: loss, duplicates, deadline misses, latency", ""]
    if not rows:
        return out + ["No HIL runs in summary.json.", ""]
    header = [
        "layout",
        "dataset",
        "transport",
        "samples",
        "received",
        "lost",
        "duplicates",
        "late",
        "latency p50 [ms]",
        "p99 [ms]",
        "max [ms]",
        "compute p50 [µs]",
    ]
    return out + [
        _table(header, rows, "lllrrrrrrrrr"),
        "",
        "late = estimates later than one sample period (deadline misses, realtime pacing); "
        "latency = per-sample delay of the HIL estimate as the evaluator measures it.",
        "",
    ]


def _models_section(rep: ReportInput) -> list[str]:
    out = ["## Models", ""]
    models = rep.info.get("models")
    model_ids = sorted({r.model for g in rep.grouped.values() for r in g.values() if r.model})
    if isinstance(models, dict) and models:
        out += [f"- **{name}**: {_inline(value)}" for name, value in models.items()]
    elif isinstance(models, list) and models:
        out += [f"- {_inline(v)}" for v in models]
    elif not model_ids:
        out.append("- n/a")
    if model_ids:
        out += [
            "",
            "Artifact ids answering the HIL runs: " + ", ".join(f"`{m}`" for m in model_ids),
        ]
    return [*out, ""]


def _figures_section(rep: ReportInput) -> list[str]:
    out = ["## Figures", ""]
    if rep.figures_note:
        out += [rep.figures_note, ""]
    elif not rep.figs:
        out += ["No recordings in this run.", ""]
    for key in sorted(rep.figs):
        out += [f"### {_label_layout(key[0])}, {_label_dataset(key[1])}", ""]
        for caption, name in rep.figs[key]:
            # a file name with spaces or parentheses is a link target only in <...>
            target = f"<{name}>" if any(c in name for c in " ()") else name
            out += [f"![{caption}]({target})", ""]
    return out


def _recordings_section(rep: ReportInput) -> list[str]:
    out = ["## Recordings", ""]
    files = sorted(rep.run_dir.glob("*.rrd"))  # every one: earlier runs' too
    if not files:
        return out + ["None.", ""]
    for p in files:
        out.append(f"- `{p.name}` ({p.stat().st_size / 1e6:.1f} MB)")
    d = shlex.quote(str(rep.run_dir.resolve()))
    return out + ["", f"Open them with `soc-hil view {d}` or `rerun {d}/*.rrd`.", ""]


def _plant_section(rep: ReportInput) -> list[str]:
    """The plant peers' own counts (sent, resent, throughput, round trip), if in the summary."""
    plant = rep.info.get("plant")
    if not isinstance(plant, list) or not any(isinstance(p, dict) for p in plant):
        return []
    rows = []
    for p in plant:
        if not isinstance(p, dict):
            continue
        rtt = p.get("rtt_us") if isinstance(p.get("rtt_us"), dict) else {}
        rows.append(
            [
                _label_layout(norm_layout(p.get("layout", "?"))),
                _label_dataset(norm_dataset(p.get("dataset", "?")))
                + (" (stopped)" if p.get("stopped") else ""),
                str(p.get("pace", "n/a")),
                fmt_int(p.get("sent")),
                fmt_int(p.get("resent")),
                fmt_int(p.get("answered")),
                fmt_ms(p.get("wall_s")),
                fmt_int(p.get("samples_per_s")),
                fmt_ms(rtt.get("p50")),
                fmt_ms(rtt.get("p99")),
            ]
        )
    header = [
        "layout",
        "dataset",
        "pace",
        "sent",
        "resent",
        "answered",
        "wall [s]",
        "samples/s",
        "RTT p50 [µs]",
        "RTT p99 [µs]",
    ]
    return ["### Plant side", "", _table(header, rows, "lllrrrrrrr"), ""]


def _inline(value: Any) -> str:
    if isinstance(value, dict | list):
        return "`" + json.dumps(value, sort_keys=True) + "`"
    return f"`{value}`"


def identical_text(hil: SummaryRow | None, yes: str, no: str) -> str:
    """Whether HIL equals the simulation bit for bit; when not, with the largest difference
    (e.g. ``no (2e-15)``: another implementation of the same model, like the generated C)."""
    ident = hil.identical_to_sim if hil else None
    if ident is None:
        return "n/a"
    if ident or hil.max_abs_diff_to_sim is None:
        return yes if ident else no
    return f"{no} ({hil.max_abs_diff_to_sim:.0e})"


def text_table5(rows: list[SummaryRow]) -> str:
    """The paper's Table 5 as fixed-width text (the demo prints it; the README shows it)."""
    by = {(r.key, r.mode): r for r in rows}
    wl = max([8, *(len(r.key[0]) for r in rows)])  # measured files have long names
    wd = max([8, *(len(r.key[1]) for r in rows)])
    head = (
        f"{'layout':{wl}} {'dataset':{wd}} {'sim MSPE':>10} {'sim MAPE':>9} {'HIL MSPE':>10} "
        f"{'HIL MAPE':>9} {'paper MAPE':>10}  {'identical':13}  lost  late  latency p50/p99 ms"
    )
    lines = [head, "-" * len(head)]
    empty = SummaryRow("", "", "")
    for key in sorted({r.key for r in rows}):
        sim, hil = by.get((key, "sim"), empty), by.get((key, "hil"), empty)
        paper = PAPER_TABLE5.get(key, {})
        p50, p99 = hil.latency_ms.get("p50"), hil.latency_ms.get("p99")
        lat_text = f"{p50:.3f}/{p99:.3f}" if p50 is not None and p99 is not None else "-"
        lost = "-" if hil.lost is None else hil.lost
        late = "-" if hil.late is None else hil.late
        lines.append(
            f"{key[0]:{wl}} {key[1]:{wd}} {fmt_mspe(sim.mspe):>10} {fmt_pct(sim.mape):>9}"
            f" {fmt_mspe(hil.mspe):>10} {fmt_pct(hil.mape):>9}"
            f" {fmt_pct(paper.get('mape')):>10}  {identical_text(hil, 'True', 'False'):13}"
            f" {lost:>5} {late:>5}  {lat_text}"
        )
    return "\n".join(lines)


def readme_block(run_dir: Path, rows: list[SummaryRow], info: dict) -> str:
    """The README's results block (markers included) for a run."""
    what = ", ".join(str(x) for x in (info.get("transport"), info.get("pace")) if x)
    name, commit = info.get("run") or Path(run_dir).name, info.get("git_commit") or "n/a"
    return "\n".join(
        [
            f"{README_BEGIN} (generated by: soc-hil report RUN --update-readme README.md; "
            "do not edit) -->",
            f"Run `{name}` (commit `{commit}`{', ' + what if what else ''}):",
            "",
            "```",
            text_table5(rows),
            "```",
            README_END,
        ]
    )


def replace_marked_block(path: Path, begin_mark: str, end_mark: str, block: str) -> Path:
    """Replace the text of ``path`` from ``begin_mark`` to ``end_mark`` (both included) by
    ``block`` (which carries the marks again); ``ValueError`` when the marks are missing."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    begin, end = text.find(begin_mark), text.find(end_mark)
    if begin < 0 or end < begin:
        raise ValueError(f"{path}: no generated block ({begin_mark} ... {end_mark})")
    path.write_text(text[:begin] + block + text[end + len(end_mark) :], encoding="utf-8")
    return path


def update_readme(readme: Path, run_dir: Path) -> Path:
    """Replace the results block of ``readme`` with ``run_dir``'s Table 5."""
    info, rows = load_summary(run_dir)
    if not rows:
        raise ValueError(f"{run_dir}: no summary rows to put in {readme}")
    return replace_marked_block(readme, README_BEGIN, README_END, readme_block(run_dir, rows, info))


def configure(parser: argparse.ArgumentParser) -> None:
    from nodes.evaluator.view import add_run_args

    add_run_args(parser, "run folder or run name")
    parser.add_argument(
        "--update-readme",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write the run's Table 5 into FILE's results block",
    )


def run(args: argparse.Namespace) -> int:
    from nodes.errors import UserError
    from nodes.evaluator.view import resolve_run

    try:
        target = resolve_run(args.run, args.recordings)
        if target.is_file():
            target = target.parent
        out = write_report(target)
        print(out)
        if args.update_readme is not None:
            print(update_readme(args.update_readme, target))
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    return 0
