"""rerun recordings of a HIL run: one `.rrd` file per (layout, dataset).

Every series is a scalar entity on two timelines, ``seq`` (sample number, a sequence) and
``time_s`` (plant time, a duration). Simulation (offline) and HIL series of the same run share
one recording so that the viewer overlays them; a default blueprint in the file lays them out
like the paper's Figs. 9-14 (SOC on top, absolute errors, current, voltage, temperature, latency).

Data goes in with ``send_columns`` in batches (a per-sample ``log`` costs ~27 us), so a live
run calls :meth:`RunRecorder.log_batch` every fraction of a second and a viewer reading the file
(or connected with ``connect_url``) sees the run advance.

``SOC`` is a fraction 0..1 in every series, as everywhere in the project.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import subprocess
import sys
import threading
import time
import warnings
import weakref
from collections.abc import Container
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

TIMELINE_SEQ = "seq"
TIMELINE_TIME = "time_s"
DEFAULT_MA_WINDOW = 500
#: batches are held back until this many samples are pending ...
DEFAULT_MIN_ROWS = 2000
#: ... or this long after the last send [s]
DEFAULT_MAX_DELAY_S = 0.5
#: close() compacts a file of at least this many sends averaging fewer rows than below
COMPACT_MIN_CHUNKS = 2000
COMPACT_ROWS_PER_CHUNK = 200

#: seq numbers index in-memory buffers: they count from 0 per run, as on the wire
MAX_SEQ = 50_000_000

_REQUIRED = ("time_s", "soc_ref", "current_A", "voltage_V", "temperature_C")
_OPTIONAL = ("soc_hil", "latency_ms", "soc_sim")

# The paper's colours: reference black, simulation red, HIL blue.
BLACK = (0, 0, 0)
RED = (214, 39, 40)
BLUE = (31, 119, 180)
GREY = (150, 150, 150)
GREEN = (44, 160, 44)
PURPLE = (148, 103, 189)


@dataclass(frozen=True)
class Series:
    """One recorded scalar series: its unit, legend label, line colour (RGB 0..255) and width
    [UI points]."""

    unit: str
    label: str
    color: tuple[int, int, int]
    description: str
    width: float = 1.0


#: entity path -> series description. The order is the blueprint's (top to bottom).
SERIES: dict[str, Series] = {
    "soc/reference": Series("fraction", "reference", BLACK, "true SOC of the plant (0..1)"),
    # HIL drawn wide, the simulation thin over it (the viewer draws in entity-name order):
    # where the two are equal, both stay visible
    "soc/sim": Series("fraction", "simulation", RED, "SOC estimated offline (0..1)"),
    "soc/hil": Series(
        "fraction", "HIL", BLUE, "SOC estimated by the networked estimator (0..1)", 4.0
    ),
    "error/sim_abs": Series("fraction", "|ref - sim|", RED, "absolute SOC error, simulation"),
    "error/hil_abs": Series("fraction", "|ref - HIL|", BLUE, "absolute SOC error, HIL"),
    "error/sim_abs_pct": Series("%", "|ref - sim| [%]", RED, "absolute SOC error, simulation, %"),
    "error/hil_abs_pct": Series("%", "|ref - HIL| [%]", BLUE, "absolute SOC error, HIL, %", 4.0),
    "pack/current_A": Series("A", "current", GREY, "measured pack current, + = discharge"),
    "pack/current_ma_A": Series("A", "current (moving avg)", BLACK, "trailing mean of current"),
    "pack/voltage_V": Series("V", "voltage", GREY, "measured pack terminal voltage"),
    "pack/voltage_ma_V": Series("V", "voltage (moving avg)", BLACK, "trailing mean of voltage"),
    "cell/temperature_C": Series("degC", "cell temperature", GREEN, "measured cell temperature"),
    "hil/latency_ms": Series("ms", "latency", PURPLE, "estimate arrival - reference arrival"),
}

#: blueprint rows: (title, origin entity, entities shown)
PANELS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("SOC: reference, simulation, HIL", "/soc", ("soc/reference", "soc/sim", "soc/hil")),
    ("Absolute SOC error [%]", "/error", ("error/sim_abs_pct", "error/hil_abs_pct")),
    ("Pack current [A]", "/pack", ("pack/current_A", "pack/current_ma_A")),
    ("Pack voltage [V]", "/pack", ("pack/voltage_V", "pack/voltage_ma_V")),
    ("Cell temperature [degC]", "/cell", ("cell/temperature_C",)),
    ("HIL latency [ms]", "/hil", ("hil/latency_ms",)),
)


def rrd_path(run_dir: Path, layout: str, dataset: str) -> Path:
    """The recording of (layout, dataset) in a run folder: ``RUN/<layout>_<dataset>.rrd``."""
    return Path(run_dir) / f"{layout}_{dataset}.rrd"


def new_rrd_path(run_dir: Path, layout: str, dataset: str, reserved: Container[Path] = ()) -> Path:
    """The path for a new recording of (layout, dataset): `rrd_path`, or where an earlier run
    of the same layout x dataset left its recording (or `reserved` holds it), the first free
    ``<layout>_<dataset>-2.rrd``, ``-3``, ... A recording is never replaced."""
    path, k = rrd_path(run_dir, layout, dataset), 2
    while path.exists() or path in reserved:
        path, k = Path(run_dir) / f"{layout}_{dataset}-{k}.rrd", k + 1
    return path


#: the window a live recording's plots follow: the latest minute (and as many samples at 10 Hz)
LIVE_WINDOW_S = 60.0
LIVE_WINDOW_SEQ = 600


def default_blueprint(level: str = "pack", finished: bool = False):
    """The blueprint of a recording (paper's figure layout, white plots).

    Live (``finished=False``, saved at the start): the plots follow the latest minute and the
    time panel follows the newest data. Finished (sent again when the recording is closed, so a
    viewer opening the file sees it): every plot shows the whole run on both timelines and the
    time panel is paused. ``level`` "cell" titles the current and voltage panels as the cell's
    (same entities).
    """
    import rerun.blueprint as rrb
    from rerun.blueprint.archetypes import PlotBackground

    # what each plot queries (per timeline) and the x range it shows
    if finished:
        whole = rrb.TimeRangeBoundary.infinite
        ranges = [
            rrb.VisibleTimeRange(TIMELINE_TIME, start=whole(), end=whole()),
            rrb.VisibleTimeRange(TIMELINE_SEQ, start=whole(), end=whole()),
        ]
        x_range = rrb.TimeRange(start=whole(), end=whole())
    else:
        rel = rrb.TimeRangeBoundary.cursor_relative
        ranges = [
            rrb.VisibleTimeRange(TIMELINE_TIME, start=rel(seconds=-LIVE_WINDOW_S), end=rel()),
            rrb.VisibleTimeRange(TIMELINE_SEQ, start=rel(seq=-LIVE_WINDOW_SEQ), end=rel()),
        ]
        x_range = rrb.TimeRange(start=rel(seconds=-LIVE_WINDOW_S), end=rel())

    views = [
        rrb.TimeSeriesView(
            name=title.replace("Pack ", "Cell ") if level == "cell" else title,
            origin=origin,
            contents=[f"/{e}" for e in entities],
            background=PlotBackground(color=[255, 255, 255], show_grid=True),
            plot_legend=rrb.PlotLegend(visible=True),
            time_ranges=ranges,
            axis_x=rrb.TimeAxis(view_range=x_range),
        )
        for title, origin, entities in PANELS
    ]
    # SOC gets the most room, as in the paper's figures.
    shares = [3.0, 2.0, 1.5, 1.5, 1.0, 1.0]
    return rrb.Blueprint(
        rrb.Vertical(*views, row_shares=shares),
        # Live: follow the newest data, so a viewer opened during the run sees it advance.
        rrb.TimePanel(
            state="collapsed",
            timeline=TIMELINE_TIME,
            # finished: at the end of the run, still; live: following the newest data
            play_state="following",
        ),
        collapse_panels=False,
    )


class TrailingMean:
    """Trailing mean over the last ``window`` samples (over all samples so far while fewer).

    Fed batch by batch; every output sample is the plain mean of its own window, so the result
    does not depend on how the series was cut into batches.
    """

    def __init__(self, window: int) -> None:
        if int(window) < 1:
            raise ValueError(f"bad moving-average window {window!r}: expected an integer >= 1")
        self.window = int(window)
        self._tail = np.empty(0, dtype=np.float64)
        self._count = 0

    def update(self, x: np.ndarray) -> np.ndarray:
        """Means for the new samples ``x`` (shape (n,)), same shape."""
        x = np.asarray(x, dtype=np.float64)
        n = x.size
        if n == 0:
            return np.empty(0, dtype=np.float64)
        w = self.window
        buf = np.concatenate([self._tail, x])
        start = self._tail.size  # index of x[0] in buf
        out = np.empty(n, dtype=np.float64)
        # Samples whose window is not yet full: mean over everything seen so far.
        n_short = min(n, max(0, w - 1 - self._count))
        for i in range(n_short):
            out[i] = buf[: start + i + 1].mean()
        if n_short < n:
            first = start + n_short  # buf index of the first full-window sample
            view = np.lib.stride_tricks.sliding_window_view(buf[first - w + 1 :], w)
            out[n_short:] = view.mean(axis=1)
        self._count += n
        self._tail = buf[-(w - 1) :].copy() if w > 1 else np.empty(0, dtype=np.float64)
        return out


def _check_seq(seq: np.ndarray) -> None:
    if seq.size == 0:
        return
    if int(seq.min()) < 0:
        raise ValueError(f"bad `seq`: negative value {int(seq.min())}")
    if int(seq.max()) > MAX_SEQ:
        raise ValueError(f"bad `seq`: {int(seq.max())} > {MAX_SEQ} (seq counts from 0 per run)")


class _SeqBuffer:
    """A float series indexed by ``seq`` that grows on demand; NaN where unknown."""

    def __init__(self) -> None:
        self.values = np.full(1024, np.nan)

    def _ensure(self, max_seq: int) -> None:
        if max_seq >= self.values.size:
            size = max(self.values.size * 2, max_seq + 1)
            grown = np.full(size, np.nan)
            grown[: self.values.size] = self.values
            self.values = grown

    def put(self, seq: np.ndarray, values: np.ndarray) -> None:
        if seq.size:
            self._ensure(int(seq.max()))
            self.values[seq] = values

    def get(self, seq: np.ndarray) -> np.ndarray:
        if seq.size == 0:
            return np.empty(0)
        self._ensure(int(seq.max()))
        return self.values[seq]


_OPEN: weakref.WeakSet[RunRecorder | RecorderProcess] = weakref.WeakSet()


def close_all() -> None:
    """Close every open :class:`RunRecorder` of this process (safe in a signal handler)."""
    for rec in list(_OPEN):
        rec.close()


def _register_exit_hook() -> None:
    # atexit runs hooks last-registered-first: ours must run before rerun's own shutdown hook
    # (registered when rerun is imported), or held-back samples would go to a closed stream.
    atexit.unregister(close_all)
    atexit.register(close_all)


# A normal interpreter exit (sys.exit from a signal handler included) still writes footers.
_register_exit_hook()


def batch_arrays(*, seq, **arrays) -> dict[str, np.ndarray] | None:
    """The arrays of one :meth:`RunRecorder.log_batch` call as float64 copies of shape (n,)
    (``seq`` int64), the ``None`` ones left out; None for an empty batch. ValueError naming
    an array whose length differs from ``seq``'s, or on ``seq`` that is not increasing."""
    seq = np.array(seq, dtype=np.int64).reshape(-1)
    n = seq.size
    a: dict[str, np.ndarray] = {"seq": seq}
    for name, value in arrays.items():
        if name not in _REQUIRED and name not in _OPTIONAL:
            raise TypeError(f"log_batch() got an unexpected keyword argument {name!r}")
        if value is None:
            continue
        # A copy: the batch may be held back while the caller reuses its buffers.
        arr = np.array(value, dtype=np.float64).reshape(-1)
        if arr.size != n:
            raise ValueError(f"bad `{name}`: {arr.size} values for {n} seq numbers")
        a[name] = arr
    if n == 0:
        return None
    _check_seq(seq)
    return a


def sim_arrays(*, seq, time_s, soc_sim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arrays of one :meth:`RunRecorder.log_sim` call: (seq int64, time_s, soc_sim), each
    of shape (n,); ValueError when their lengths differ or ``seq`` is out of 0..MAX_SEQ."""
    seq = np.asarray(seq, dtype=np.int64).reshape(-1)
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    sim = np.asarray(soc_sim, dtype=np.float64).reshape(-1)
    if not (seq.size == t.size == sim.size):
        raise ValueError(
            f"bad `log_sim` arrays: seq {seq.size}, time_s {t.size}, soc_sim {sim.size} values"
        )
    _check_seq(seq)
    return seq, t, sim


class RunRecorder:
    """The recording of one (layout, dataset) run: an explicit ``rr.RecordingStream`` to a file.

    Usage::

        with RunRecorder(rrd_path(run_dir, "layout2", "test_a"), layout="layout2",
                         dataset="test_a") as rec:
            rec.log_batch(seq=..., time_s=..., soc_ref=..., current_A=..., voltage_V=...,
                          temperature_C=..., soc_hil=..., latency_ms=...)
            rec.log_sim(seq=..., time_s=..., soc_sim=...)

    Thread and signal safety: all methods take one re-entrant lock, so calls from several
    threads are serialised. :meth:`close` may be called from a SIGTERM/SIGINT handler (Python
    runs handlers in the main thread between bytecodes): it flushes and finalises the file, and
    every ``log_*`` call after it, including the rest of one it interrupted, is ignored. A
    recorder still open at interpreter exit is closed by an ``atexit`` hook, so a handler that
    just raises ``SystemExit``/``KeyboardInterrupt`` also leaves a verified file.

    Args:
        path: the ``.rrd`` file (parent folders are created).
        layout, dataset: what this recording holds (recording name and properties).
        application_id: rerun application id; all runs share it, and so the blueprint.
        ma_window: moving-average window of current and voltage, in samples.
        connect_url: also stream to a running viewer, e.g. ``rerun+http://127.0.0.1:9876/proxy``
            (an unreachable viewer costs ~11 s at close; the file is complete regardless).
        min_rows, max_delay_s: hold small batches back until this many samples are pending or
            this many seconds passed since the last send (see :meth:`log_batch`).
        level: "pack" or "cell": what the run's data is of (a property of the recording; a
            cell run's ``pack/*`` entities hold the cell's current and voltage).
        footer_at_close: write the file without rerun's footer index while it is open and add
            it at :meth:`close` (by compacting): rerun keeps that index in memory, ~0.4 kB per
            send, which a live recording of hours grows by tens of MB. A process killed before
            ``close`` leaves a file without footer either way (readable, ``verify`` fails).
    """

    def __init__(
        self,
        path: Path,
        *,
        layout: str,
        dataset: str,
        application_id: str = "soc-hil",
        ma_window: int = DEFAULT_MA_WINDOW,
        connect_url: str | None = None,
        min_rows: int = DEFAULT_MIN_ROWS,
        max_delay_s: float = DEFAULT_MAX_DELAY_S,
        level: str = "pack",
        footer_at_close: bool = False,
        run_id: str | None = None,
    ) -> None:
        import rerun as rr

        if int(min_rows) < 1:
            raise ValueError(f"bad min_rows {min_rows!r}: expected an integer >= 1")
        if not max_delay_s >= 0:
            raise ValueError(f"bad max_delay_s {max_delay_s!r}: expected seconds >= 0")

        self._rr = rr
        self.path = Path(path)
        self.layout = str(layout)
        self.dataset = str(dataset)
        self.level = str(level)
        self._footer_at_close = bool(footer_at_close)
        self._lock = threading.RLock()
        self._closed = False
        self._ma_current = TrailingMean(ma_window)
        self._ma_voltage = TrailingMean(ma_window)
        self._ref = _SeqBuffer()
        self._sim = _SeqBuffer()
        self._sim_err_done = np.zeros(1024, dtype=bool)
        self.samples_logged = 0
        self._batch_seq: np.ndarray | None = None
        self._batch_indexes: list | None = None
        self.min_rows = int(min_rows)
        self.max_delay_s = float(max_delay_s)
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_rows = 0
        self._last_send = time.monotonic()
        self._chunks_sent = 0
        self._rows_sent = 0

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = rr.RecordingStream(application_id)
        blueprint = default_blueprint(level)
        footer = not self._footer_at_close
        if connect_url:
            self._rec.set_sinks(
                rr.FileSink(str(self.path), write_footer=footer),
                rr.GrpcSink(connect_url),
                default_blueprint=blueprint,
            )
        else:
            self._rec.save(self.path, default_blueprint=blueprint, write_footer=footer)
        self._rec.send_recording_name(f"{self.layout} {self.dataset}")
        extra = {} if run_id is None else {"run_id": str(run_id)}
        self._rec.send_property(
            "soc_hil",
            rr.AnyValues(
                layout=self.layout,
                dataset=self.dataset,
                ma_window=int(ma_window),
                level=level,
                **extra,
            ),
        )
        for entity, s in SERIES.items():
            self._rec.log(
                entity,
                rr.SeriesLines(colors=[s.color], names=[s.label], widths=[s.width]),
                static=True,
            )
        _OPEN.add(self)
        _register_exit_hook()

    # -- context manager -------------------------------------------------------------------
    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- logging ----------------------------------------------------------------------------
    def _indexes(self, seq: np.ndarray, time_s: np.ndarray) -> list:
        rr = self._rr
        # Round to ns ourselves: rerun truncates float seconds (0.3 s -> 299999999 ns).
        time_ns = np.rint(time_s * 1e9).astype("timedelta64[ns]")
        return [
            rr.TimeColumn(TIMELINE_SEQ, sequence=seq),
            rr.TimeColumn(TIMELINE_TIME, duration=time_ns),
        ]

    def _send(self, entity: str, seq: np.ndarray, time_s: np.ndarray, values: np.ndarray) -> None:
        if self._closed or seq.size == 0:
            return
        # The whole batch's time columns are built once per batch and shared by its series.
        if self._batch_indexes is not None and seq is self._batch_seq:
            indexes = self._batch_indexes
        else:
            indexes = self._indexes(seq, time_s)
        self._rec.send_columns(
            entity, indexes=indexes, columns=self._rr.Scalars.columns(scalars=values)
        )
        self._chunks_sent += 1
        self._rows_sent += seq.size

    def _send_finite(self, entity, seq, time_s, values) -> None:
        ok = np.isfinite(values)
        if ok.all():
            self._send(entity, seq, time_s, values)
        else:
            self._send(entity, seq[ok], time_s[ok], values[ok])

    def _sim_errors(self, seq: np.ndarray, time_s: np.ndarray) -> None:
        """Log |ref - sim| for the given samples where both are known and not logged before."""
        if seq.size == 0:
            return
        top = int(seq.max())
        if top >= self._sim_err_done.size:
            grown = np.zeros(max(top + 1, 2 * self._sim_err_done.size), dtype=bool)
            grown[: self._sim_err_done.size] = self._sim_err_done
            self._sim_err_done = grown
        ref = self._ref.get(seq)
        sim = self._sim.get(seq)
        ok = np.isfinite(ref) & np.isfinite(sim) & ~self._sim_err_done[seq]
        if ok.any():
            self._sim_err_done[seq[ok]] = True
            err = np.abs(ref[ok] - sim[ok])
            self._send("error/sim_abs", seq[ok], time_s[ok], err)
            self._send("error/sim_abs_pct", seq[ok], time_s[ok], 100.0 * err)

    def log_batch(
        self,
        *,
        seq,
        time_s,
        soc_ref,
        current_A,
        voltage_V,
        temperature_C,
        soc_hil=None,
        latency_ms=None,
        soc_sim=None,
    ) -> None:
        """Log one batch of samples, all arrays of shape (n,) in ``seq`` order.

        ``seq`` are the plant's sample numbers (unique, increasing across batches); ``time_s``
        plant time [s]. ``soc_hil``, ``latency_ms``, ``soc_sim`` are optional; NaN entries
        (e.g. a lost estimate) are left out of that series. Absolute errors are logged where
        both the reference and the estimate are known; the sim error also when ``log_sim``
        brings the simulation later. Current and voltage moving averages continue across batches.

        Small batches are held back and sent together once ``min_rows`` samples are pending or
        ``max_delay_s`` passed since the last send (each send costs ~0.3 ms per series and
        ~1 kB of file per series, whatever its length).
        """
        a = batch_arrays(
            seq=seq,
            time_s=time_s,
            soc_ref=soc_ref,
            current_A=current_A,
            voltage_V=voltage_V,
            temperature_C=temperature_C,
            soc_hil=soc_hil,
            latency_ms=latency_ms,
            soc_sim=soc_sim,
        )
        if a is not None:
            self.put_batch(a)

    def put_batch(self, a: dict[str, np.ndarray]) -> None:
        """Log a batch already checked by :func:`batch_arrays`."""
        n = a["seq"].size
        with self._lock:
            if self._closed:
                log.debug("recorder %s closed: batch of %s samples dropped", self.path, n)
                return
            self._pending.append(a)
            self._pending_rows += n
            if (
                self._pending_rows >= self.min_rows
                or time.monotonic() - self._last_send >= self.max_delay_s
            ):
                self._drain()

    def _drain(self) -> None:
        """Send the held-back batches as one."""
        batches, self._pending, self._pending_rows = self._pending, [], 0
        self._last_send = time.monotonic()
        if not batches:
            return
        if len(batches) == 1:
            a = batches[0]
        else:
            a = {}
            for name in ("seq", *_REQUIRED, *_OPTIONAL):
                if all(name not in b for b in batches):
                    continue
                a[name] = np.concatenate(
                    [b[name] if name in b else np.full(b["seq"].size, np.nan) for b in batches]
                )
        seq, t = a["seq"], a["time_s"]
        self._batch_seq = seq
        self._batch_indexes = self._indexes(seq, t)
        try:
            self._log_batch(seq, t, a)
        finally:
            self._batch_seq = self._batch_indexes = None
        self.samples_logged += seq.size

    def _log_batch(self, seq: np.ndarray, t: np.ndarray, a: dict) -> None:
        ref = a["soc_ref"]
        known = np.isfinite(ref)
        self._ref.put(seq[known], ref[known])
        self._send_finite("soc/reference", seq, t, ref)
        if "soc_hil" in a:
            self._send_finite("soc/hil", seq, t, a["soc_hil"])
            err = np.abs(ref - a["soc_hil"])
            self._send_finite("error/hil_abs", seq, t, err)
            self._send_finite("error/hil_abs_pct", seq, t, 100.0 * err)
        if "soc_sim" in a:
            sim = a["soc_sim"]
            known = np.isfinite(sim)
            self._sim.put(seq[known], sim[known])
            self._send_finite("soc/sim", seq, t, sim)
        self._sim_errors(seq, t)
        self._send("pack/current_A", seq, t, a["current_A"])
        self._send("pack/current_ma_A", seq, t, self._ma_current.update(a["current_A"]))
        self._send("pack/voltage_V", seq, t, a["voltage_V"])
        self._send("pack/voltage_ma_V", seq, t, self._ma_voltage.update(a["voltage_V"]))
        self._send("cell/temperature_C", seq, t, a["temperature_C"])
        if "latency_ms" in a:
            self._send_finite("hil/latency_ms", seq, t, a["latency_ms"])

    def log_sim(self, *, seq, time_s, soc_sim) -> None:
        """Log the offline (simulation) SOC, shape (n,); may come all at once, before or after."""
        self.put_sim(*sim_arrays(seq=seq, time_s=time_s, soc_sim=soc_sim))

    def put_sim(self, seq: np.ndarray, t: np.ndarray, sim: np.ndarray) -> None:
        """Log simulation arrays already checked by :func:`sim_arrays`."""
        with self._lock:
            if self._closed:
                log.debug("recorder %s closed: %s sim samples dropped", self.path, seq.size)
                return
            self._drain()
            known = np.isfinite(sim)
            self._sim.put(seq[known], sim[known])
            self._send_finite("soc/sim", seq, t, sim)
            self._sim_errors(seq, t)

    def _flush_stream(self) -> None:
        try:
            self._rec.flush()
        except RuntimeError as exc:  # e.g. the viewer of connect_url never answered
            log.warning("recording %s: flush failed: %s", self.path, exc)

    def flush(self) -> None:
        """Send held-back samples and push everything logged so far to the file (and viewer)."""
        with self._lock:
            if not self._closed:
                self._drain()
                self._flush_stream()

    def close(self, *, compact: bool | None = None) -> None:
        """Send what is held back, flush and finalise the file (``rerun rrd verify`` passes).

        Idempotent. ``compact``: rewrite the file with ``rerun rrd optimize`` into few large
        chunks; ``None`` (default) does so only when many small sends fragmented it (live runs
        at real-time pace), which shrinks such a file ~20x and takes ~1 s.
        """
        with self._lock:
            if self._closed:
                return
            try:
                self._drain()
                # the finished run's blueprint: whole run, paused (see default_blueprint)
                self._rec.send_blueprint(default_blueprint(self.level, finished=True))
            finally:
                self._closed = True
                try:
                    self._flush_stream()
                finally:
                    self._rec.disconnect()
                    _OPEN.discard(self)
            if compact is None:
                compact = self._footer_at_close or (
                    self._chunks_sent >= COMPACT_MIN_CHUNKS
                    and self._rows_sent < COMPACT_ROWS_PER_CHUNK * self._chunks_sent
                )
            if compact and not compact_rrd(self.path) and self._footer_at_close:
                log.warning("recording %s stays without its footer (readable)", self.path)
            log.info("recording written: %s", self.path)


#: how long closing a recording in its own process may take (compaction included) [s]
CHILD_CLOSE_TIMEOUT_S = 400.0


def _serve_recording(conn, kwargs: dict, log_level: int) -> None:
    """The body of a :class:`RecorderProcess`: a :class:`RunRecorder` fed by `conn`.

    Commands are ``("batch", arrays)``, ``("sim", (seq, t, sim))`` and ``("close", compact)``;
    the last is answered with the samples logged once the file is final. Then, on the
    finished file, ``("export", (fmt, info, rows))`` (answered ``("ok", paths)`` or
    ``("error", message)``) until ``("exit", None)``. The parent's end closing (the evaluator
    killed) closes the recording too. Signals to the process group are the parent's to handle:
    it closes this recording in order.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(
        level=log_level, format="%(asctime)s %(name)s[recording] %(levelname)s %(message)s"
    )
    rec = RunRecorder(**kwargs)
    compact = None
    parent = True
    try:
        while True:
            try:
                cmd, arg = conn.recv()
            except (EOFError, OSError):
                log.warning("recording %s: the evaluator went away; closing it", rec.path)
                parent = False
                break
            if cmd == "close":
                compact = arg
                break
            try:
                if cmd == "batch":
                    rec.put_batch(arg)
                elif cmd == "sim":
                    rec.put_sim(*arg)
            except Exception:  # a bug: logged, and the recording goes on
                log.exception("recording %s: %s command failed", rec.path, cmd)
    finally:
        rec.close(compact=compact)
    if not parent:
        return
    with contextlib.suppress(EOFError, OSError):  # the evaluator gone: nothing more to do
        conn.send(rec.samples_logged)
        while True:
            cmd, arg = conn.recv()
            if cmd != "export":
                return
            from nodes.evaluator.export import export_recording

            fmt, info, rows = arg
            try:
                paths = export_recording(rec.path, fmt, info=info, rows=rows)
            except Exception as exc:  # logged where it happened; the evaluator goes on
                log.exception("no %s of %s", fmt, rec.path)
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
            else:
                conn.send(("ok", [str(x) for x in paths]))


class RecorderProcess:
    """A :class:`RunRecorder` in a process of its own, with the same ``log_batch``,
    ``log_sim`` and ``close`` (same arguments; a bad batch raises here, in the caller).

    What rerun keeps in native memory per recording (a few MB that closing does not return)
    goes back to the operating system when the process ends, so an evaluator that records run
    after run for days stays flat. ``close`` waits until the file is final (compacted,
    verified); ``close(hold=True)`` keeps the process for :meth:`export` of the finished file,
    so that reading it back does not load rerun into the caller either. Calls do not wait for
    the recording; a recording process that died is logged once and its later samples
    dropped, and the evaluator goes on scoring. If the evaluator is killed, the recording
    process sees its pipe close and finalises the file itself.
    """

    def __init__(self, path: Path, **kwargs) -> None:
        import multiprocessing

        self.path = Path(path)
        self.samples_logged: int | None = None
        self._closed = False
        self._broken = False
        self._ended = False
        # spawn, never fork: the evaluator runs Zenoh's threads, and rerun its own
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve_recording,
            args=(child, {"path": self.path, **kwargs}, logging.getLogger().getEffectiveLevel()),
            name=f"recording {self.path.name}",
        )
        self._proc.start()
        child.close()
        _OPEN.add(self)
        _register_exit_hook()

    def __enter__(self) -> RecorderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def _send(self, msg: tuple) -> bool:
        if self._broken or self._ended:
            return False
        try:
            self._conn.send(msg)
            return True
        except OSError as exc:
            self._broken = True
            log.error(
                "recording %s: its process is gone (%s, exit code %s): later samples are not "
                "recorded",
                self.path,
                exc,
                self._proc.exitcode,
            )
            return False

    def _reply(self, timeout_s: float):
        try:
            if not self._broken and self._conn.poll(timeout_s):
                return self._conn.recv()
        except (EOFError, OSError):
            self._broken = True
        return None

    def log_batch(self, **arrays) -> None:
        """As :meth:`RunRecorder.log_batch`."""
        a = batch_arrays(**arrays)
        if a is not None and not self._closed:
            self._send(("batch", a))

    def log_sim(self, *, seq, time_s, soc_sim) -> None:
        """As :meth:`RunRecorder.log_sim`."""
        arrays = sim_arrays(seq=seq, time_s=time_s, soc_sim=soc_sim)
        if not self._closed:
            self._send(("sim", arrays))

    def close(
        self,
        *,
        compact: bool | None = None,
        hold: bool = False,
        timeout_s: float = CHILD_CLOSE_TIMEOUT_S,
    ) -> None:
        """Finalise the file (as :meth:`RunRecorder.close`) and end the process, or with
        ``hold`` keep it for :meth:`export`. Idempotent."""
        if self._closed:
            return
        self._closed = True
        _OPEN.discard(self)
        if self._send(("close", compact)):
            self.samples_logged = self._reply(timeout_s)
        if self.samples_logged is None:  # (its RunRecorder logs the file written)
            log.error(
                "recording %s: its process failed (exit code %s)", self.path, self._proc.exitcode
            )
        if not hold or self.samples_logged is None:
            self._end()

    def export(self, fmt: str, *, info: dict, rows: list, timeout_s: float = CHILD_CLOSE_TIMEOUT_S):
        """After ``close(hold=True)``: ``nodes.evaluator.export.export_recording`` of the
        finished file, run in the recording process; the paths written. RuntimeError with the
        reason when it failed. Ends the process."""
        if not self._closed:
            raise RuntimeError(f"recording {self.path} is still open: close(hold=True) first")
        try:
            answer = self._reply(timeout_s) if self._send(("export", (fmt, info, rows))) else None
        finally:
            self._end()
        if answer is None:
            raise RuntimeError(f"the recording process of {self.path} is gone")
        status, value = answer
        if status != "ok":
            raise RuntimeError(value)
        return [Path(x) for x in value]

    def _end(self) -> None:
        if self._ended:
            return
        self._send(("exit", None))
        self._ended = True
        self._conn.close()
        self._proc.join(10.0)
        if self._proc.exitcode is None:
            log.error("recording %s: its process did not end: killing it", self.path)
            self._proc.kill()
            self._proc.join(10.0)


def compact_rrd(path: Path, *, timeout_s: float = 300.0) -> bool:
    """Rewrite ``path`` in place with ``rerun rrd optimize`` (large chunks); False if it failed.

    The original is only replaced by a complete, verified result.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".compact")
    try:
        with tmp.open("wb") as out:
            proc = subprocess.run(
                [str(rerun_cli()), "rrd", "optimize", str(path)],
                stdout=out,
                stderr=subprocess.PIPE,
                timeout=timeout_s,
                check=False,
            )
        if proc.returncode != 0 or tmp.stat().st_size == 0:
            log.warning("compacting %s failed: %s", path, proc.stderr.decode(errors="replace"))
            return False
        ok, output = verify_rrd(tmp, timeout_s=timeout_s)
        if not ok:
            log.warning("compacted %s does not verify: %s", path, output)
            return False
        os.replace(tmp, path)
        return True
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.warning("compacting %s failed: %s", path, exc)
        return False
    finally:
        tmp.unlink(missing_ok=True)


def _chunks(path: Path):
    """The chunks of a recording, read with rerun's reader; its warning about a file without
    footer (a truncated or killed recording, still readable) goes to the log, not stderr."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = RrdReader(Path(path))
    for w in caught:
        log.debug("%s: %s", path, w.message)
    yield from reader.stream()


def read_columns(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """All scalar series of a recording: entity -> (seq int64, time_s float64, values float64).

    Sorted by ``seq``; entities named as in :data:`SERIES` (no leading ``/``); ``time_s`` is
    the recorded nanoseconds / 1e9 (NaN for a series logged without that timeline).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording at {path}")
    parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for chunk in _chunks(path):
        if chunk.is_static or chunk.is_empty:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" not in names or TIMELINE_SEQ not in names:
            continue
        seq = batch.column(TIMELINE_SEQ).to_numpy().astype(np.int64)
        values = batch.column("Scalars:scalars").flatten().to_numpy(zero_copy_only=False)
        if TIMELINE_TIME in names:
            t = batch.column(TIMELINE_TIME).cast("int64").to_numpy() / 1e9
        else:
            t = np.full(seq.size, np.nan)
        entity = chunk.entity_path.lstrip("/")
        parts.setdefault(entity, []).append((seq, t, values.astype(np.float64)))
    out: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for entity, pieces in parts.items():
        seq, t, values = (np.concatenate([p[i] for p in pieces]) for i in range(3))
        order = np.argsort(seq, kind="stable")
        out[entity] = (seq[order], t[order], values[order])
    return out


def read_series(
    path: Path, *, timeline: str = TIMELINE_TIME
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read the scalar series of a recording back: entity -> (index, values), sorted by ``seq``.

    Entities are named as in :data:`SERIES` (no leading ``/``). ``timeline="time_s"`` gives the
    index in seconds (float64, rounded to the recorded nanoseconds); ``timeline="seq"`` gives
    the sample numbers (int64). Values are float64, exactly as logged.
    """
    if timeline not in (TIMELINE_TIME, TIMELINE_SEQ):
        raise ValueError(
            f"bad timeline {timeline!r}: expected {TIMELINE_TIME!r} or {TIMELINE_SEQ!r}"
        )
    cols = read_columns(path)
    k = 0 if timeline == TIMELINE_SEQ else 1
    return {entity: (c[k], c[2]) for entity, c in cols.items()}


def rerun_cli() -> Path:
    """The ``rerun`` binary shipped with rerun-sdk (the venv's ``rerun`` command runs it)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    if not exe.exists():
        raise FileNotFoundError(f"rerun CLI not found at {exe}")
    return exe


def verify_rrd(path: Path, *, timeout_s: float = 60.0) -> tuple[bool, str]:
    """Run ``rerun rrd verify PATH``: (passed, the tool's output)."""
    proc = subprocess.run(
        [str(rerun_cli()), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    return proc.returncode == 0, (proc.stdout + proc.stderr).strip()


def read_properties(path: Path) -> dict[str, object]:
    """The ``layout``, ``dataset``, ``ma_window``, ``level`` and ``run_id`` stored in a
    recording (empty if absent; ``run_id`` only in recordings of the evaluator), and
    ``start_time_ns``: when the recording began [ns since the Unix epoch], rerun's own."""
    props: dict[str, object] = {}
    for chunk in _chunks(path):
        if not chunk.entity_path.startswith("/__properties"):
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name == "RecordingInfo:start_time":
                col = batch.column(name).flatten().to_pylist()
                if col:
                    props["start_time_ns"] = int(col[-1])
                continue
            key = name.rsplit(":", 1)[-1]
            if key in ("layout", "dataset", "ma_window", "level", "run_id"):
                col = batch.column(name).flatten().to_pylist()
                if col:
                    props[key] = col[-1]
    return props
