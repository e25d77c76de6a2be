"""The rows of ``summary.json``: one typed row shared by the evaluator, the report and the demo.

Format (see docs/protocol.md): ``{"runs": [row, ...], ...run-level keys}``; a row scores one
estimator on one dataset, either offline (``mode="sim"``) or networked (``mode="hil"``). SOC
errors are fractions (MSPE in fraction²), latencies in ms.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

__all__ = ["SummaryRow", "as_float", "load_summary", "norm_dataset", "norm_layout", "write_summary"]

_HIL_ONLY = ("run_id", "model", "compute_us_p50", "max_abs_diff_to_sim")


def norm_layout(name: Any) -> str:
    """``"Layout 1"``, ``"layout_1"``, ``1`` -> ``"layout1"``; other names lower-cased."""
    s = str(name).strip().lower()
    m = re.fullmatch(r"(?:layout)?[\s_-]*(\d+)", s)
    return f"layout{m.group(1)}" if m else s.split(":", 1)[0]


def norm_dataset(name: Any) -> str:
    """``"test A"``, ``"test_a"``, ``"A"`` -> ``"test_a"``; other names lower-cased."""
    s = str(name).strip().lower()
    m = re.fullmatch(r"(?:test)?[\s_-]*([ab])", s)
    return f"test_{m.group(1)}" if m else s


def as_float(value: Any) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _int(value: Any) -> int | None:
    x = as_float(value)
    return None if x is None else int(x)


def _latency(value: Any) -> dict[str, float | None]:
    d = value if isinstance(value, dict) else {}
    return {k: as_float(d.get(k)) for k in ("p50", "p99", "max")}


@dataclass
class SummaryRow:
    """One ``summary.json`` row. Missing figures are ``None`` (shown as n/a)."""

    layout: str
    dataset: str
    mode: str  # "sim" | "hil"
    transport: str | None = None
    mspe: float | None = None
    mape: float | None = None
    rmse: float | None = None
    mae: float | None = None
    samples: int | None = None
    received: int | None = None
    lost: int | None = None
    duplicates: int | None = None
    late: int | None = None
    latency_ms: dict[str, float | None] = field(default_factory=lambda: _latency(None))
    identical_to_sim: bool | None = None
    run_id: str | None = None
    model: str | None = None
    compute_us_p50: float | None = None
    #: largest |HIL − simulation| over the estimates received (0.0 when identical); shows how
    #: close an estimator of another implementation (e.g. generated C) comes to the reference
    max_abs_diff_to_sim: float | None = None
    #: "pack" or "cell": what the run's data is of (the run message's level)
    level: str = "pack"
    #: the run did not complete: its plant went, or was stopped (``abort_reason`` says how)
    aborted: bool = False
    abort_reason: str | None = None
    #: filled in by the report from a recording, never written to summary.json
    from_recording: bool = field(default=False, compare=False)

    @property
    def key(self) -> tuple[str, str]:
        """(layout, dataset), normalised."""
        return norm_layout(self.layout), norm_dataset(self.dataset)

    def to_dict(self) -> dict:
        """The row as written to summary.json (HIL-only keys only on HIL rows)."""
        d = asdict(self)
        d.pop("from_recording")
        if self.mode != "hil":
            for k in _HIL_ONLY:
                d.pop(k)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SummaryRow:
        """A row from a summary.json entry; wrong or missing values become ``None``."""
        ident = d.get("identical_to_sim")
        return cls(
            layout=str(d.get("layout", "?")),
            dataset=str(d.get("dataset", "?")),
            mode=str(d.get("mode", "hil")).lower(),
            transport=None if d.get("transport") is None else str(d["transport"]),
            mspe=as_float(d.get("mspe")),
            mape=as_float(d.get("mape")),
            rmse=as_float(d.get("rmse")),
            mae=as_float(d.get("mae")),
            samples=_int(d.get("samples")),
            received=_int(d.get("received")),
            lost=_int(d.get("lost")),
            duplicates=_int(d.get("duplicates")),
            late=_int(d.get("late")),
            latency_ms=_latency(d.get("latency_ms")),
            identical_to_sim=ident if isinstance(ident, bool) else None,
            run_id=None if d.get("run_id") is None else str(d["run_id"]),
            model=None if d.get("model") is None else str(d["model"]),
            compute_us_p50=as_float(d.get("compute_us_p50")),
            max_abs_diff_to_sim=as_float(d.get("max_abs_diff_to_sim")),
            level="cell" if d.get("level") == "cell" else "pack",
            aborted=d.get("aborted") is True,
            abort_reason=None if d.get("abort_reason") is None else str(d["abort_reason"]),
        )

    def with_metrics(self, metrics: dict, **changes) -> SummaryRow:
        """A copy with the SOC metrics of ``nodes.metrics.soc_metrics`` (and other changes)."""
        picked = {k: metrics[k] for k in ("mspe", "mape", "rmse", "mae", "samples")}
        return replace(self, **{**picked, **changes})


def load_summary(run_dir: Path) -> tuple[dict, list[SummaryRow]]:
    """(run-level keys, rows) of ``run_dir/summary.json``; ``({}, [])`` if there is none.

    Raises ``ValueError`` naming the file when it is not a JSON object.
    """
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return {}, []
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"bad summary {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"bad summary {path}: expected a JSON object, got {type(data).__name__}")
    runs = data.pop("runs", [])
    rows = (
        [SummaryRow.from_dict(r) for r in runs if isinstance(r, dict)]
        if isinstance(runs, list)
        else []
    )
    return data, rows


def write_summary(run_dir: Path, rows: list[SummaryRow], info: dict | None = None) -> Path:
    """Write ``run_dir/summary.json`` atomically: a reader never sees half a summary."""
    path = Path(run_dir) / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    body = {"runs": [r.to_dict() for r in rows], **(info or {})}
    tmp.write_text(json.dumps(body, indent=2) + "\n")
    tmp.replace(path)
    return path
