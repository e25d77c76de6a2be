"""NARX SOC network: architecture, input features and the numpy closed-loop runtime.

The network (MATLAB ``narxnet`` shape, one hidden layer)::

    z(t)  = [x_s(t-d) for each input series s, for d in input_delays]
            + [y(t-d) for d in output_delays]
    y(t)  = W2 · tanh(W1 · z(t) + b1) + b2

with every input series and the output scaled to [-1, 1] by min/max (MATLAB ``mapminmax``).
The fed-back output stays in the scaled domain, so scaling never rounds the loop state.

Layout 1 (paper Table 3): series I, V; input delay 0; output delay 1; 11 neurons.
Layout 2 (paper Table 4): series I, V, mean(I), mean(V) over the last 500 samples *including the
current one*; input delays 0:1; output delays 1:2; 6 neurons. Right after ``reset`` the means run
over the samples seen so far (fewer than 500). A delayed input before the first sample takes the
first sample's value. Either layout may take the cell temperature as one more series (the
shipped models do: the OCV depends on it). No torch here: this module is what a BMS host runs.

Irregular sampling (measured files, 0.5–1.1 s steps): delays and moving-average windows count
samples, not seconds (500 samples at 1 s ≈ 500 s). With ``current_input = "dt-weighted"`` the
current enters the network as ``I·dt/T_s`` (T_s = ``sample_period_s``): the current that moves in
one nominal period the charge the sample moved in its own step, so the network's coulomb count
follows each sample's real dt; with ``"sample"`` (the pack models, trained on a regular 10 Hz
grid) it enters as measured and ``dt`` is not used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nodes.estimator.base import check_initial_soc, inputs_ok

__all__ = [
    "SERIES",
    "NarxArchitecture",
    "layout_architecture",
    "MovingAverage",
    "input_series",
    "scale",
    "unscale",
    "regressors",
    "loop_diagnostics",
    "NarxModel",
    "NarxEstimator",
]

#: input series a layout may use, in regressor order
SERIES = ("current_A", "voltage_V", "current_avg_A", "voltage_avg_V", "temperature_C")
#: how the current enters the network (module docstring)
CURRENT_INPUTS = ("sample", "dt-weighted")


@dataclass(frozen=True)
class NarxArchitecture:
    """Shape of a NARX network; delays in samples, ``average_window`` 0 = no moving averages."""

    layout: int
    inputs: tuple[str, ...]
    input_delays: tuple[int, ...]
    output_delays: tuple[int, ...]
    hidden: int
    average_window: int = 0
    sample_period_s: float = 0.1
    current_input: str = "sample"

    def __post_init__(self) -> None:
        if self.current_input not in CURRENT_INPUTS:
            raise ValueError(
                f"current_input must be one of {CURRENT_INPUTS}, got {self.current_input!r}"
            )
        if not self.inputs or any(s not in SERIES for s in self.inputs):
            raise ValueError(f"inputs must be a non-empty subset of {SERIES}, got {self.inputs!r}")
        uses_avg = any(s.endswith("_avg_A") or s.endswith("_avg_V") for s in self.inputs)
        if uses_avg and self.average_window < 1:
            raise ValueError(
                f"average_window must be ≥ 1 with moving-average inputs, "
                f"got {self.average_window!r}"
            )
        if not self.input_delays or any(d < 0 for d in self.input_delays):
            raise ValueError(f"input_delays must be non-negative, got {self.input_delays!r}")
        if not self.output_delays or any(d < 1 for d in self.output_delays):
            raise ValueError(f"output_delays must be ≥ 1, got {self.output_delays!r}")
        if len(set(self.input_delays)) != len(self.input_delays) or len(
            set(self.output_delays)
        ) != len(self.output_delays):
            raise ValueError(
                f"delays must be distinct, got {self.input_delays!r} / {self.output_delays!r}"
            )
        if self.hidden < 1:
            raise ValueError(f"hidden must be ≥ 1, got {self.hidden!r}")
        if not (math.isfinite(self.sample_period_s) and self.sample_period_s > 0):
            raise ValueError(f"sample_period_s must be positive, got {self.sample_period_s!r}")

    @property
    def n_regressors(self) -> int:
        return len(self.inputs) * len(self.input_delays) + len(self.output_delays)

    @property
    def n_params(self) -> int:
        return self.hidden * (self.n_regressors + 2) + 1

    def to_dict(self) -> dict:
        extra = {} if self.current_input == "sample" else {"current_input": self.current_input}
        return {
            "layout": self.layout,
            "inputs": list(self.inputs),
            "input_delays": list(self.input_delays),
            "output_delays": list(self.output_delays),
            "hidden": self.hidden,
            "activation": "tanh",
            "average_window": self.average_window,
            "sample_period_s": self.sample_period_s,
            **extra,
        }

    @classmethod
    def from_dict(cls, d: dict) -> NarxArchitecture:
        if d.get("activation", "tanh") != "tanh":
            raise ValueError(f"activation must be 'tanh', got {d.get('activation')!r}")
        return cls(
            layout=int(d["layout"]),
            inputs=tuple(d["inputs"]),
            input_delays=tuple(int(x) for x in d["input_delays"]),
            output_delays=tuple(int(x) for x in d["output_delays"]),
            hidden=int(d["hidden"]),
            average_window=int(d.get("average_window", 0)),
            sample_period_s=float(d.get("sample_period_s", 0.1)),
            current_input=str(d.get("current_input", "sample")),
        )


def layout_architecture(
    layout: int,
    hidden: int | None = None,
    input_delays: tuple[int, ...] | None = None,
    output_delays: tuple[int, ...] | None = None,
    average_window: int | None = None,
    temperature: bool = False,
) -> NarxArchitecture:
    """The paper's deployment layout 1 or 2 (Tables 3 and 4), any field overridable.

    ``temperature``: add the cell temperature as one more input series (not in the paper).
    """
    if layout == 1:
        base = NarxArchitecture(1, ("current_A", "voltage_V"), (0,), (1,), 11, 0)
    elif layout == 2:
        base = NarxArchitecture(2, SERIES[:4], (0, 1), (1, 2), 6, 500)
    else:
        raise ValueError(f"layout must be 1 or 2, got {layout!r}")
    return NarxArchitecture(
        layout=layout,
        inputs=base.inputs + (("temperature_C",) if temperature else ()),
        input_delays=tuple(input_delays) if input_delays is not None else base.input_delays,
        output_delays=tuple(output_delays) if output_delays is not None else base.output_delays,
        hidden=hidden if hidden is not None else base.hidden,
        average_window=average_window if average_window is not None else base.average_window,
    )


class MovingAverage:
    """Mean of the last ``window`` values pushed (fewer right after construction).

    A running sum, re-summed exactly (``math.fsum``) each time the ring wraps so that rounding
    cannot accumulate over long runs. Offline features use this same class, so training and
    runtime see identical numbers.
    """

    __slots__ = ("window", "_buf", "_sum", "_n", "_i")

    def __init__(self, window: int) -> None:
        self.window = int(window)
        self._buf = [0.0] * self.window
        self._sum = 0.0
        self._n = 0
        self._i = 0

    def push(self, x: float) -> float:
        i = self._i
        self._sum += x - self._buf[i]
        self._buf[i] = x
        i += 1
        if i == self.window:
            i = 0
            self._sum = math.fsum(self._buf)
        self._i = i
        if self._n < self.window:
            self._n += 1
        return self._sum / self._n

    def mark(self) -> tuple:
        """What `undo` needs to take back the next `push`."""
        return self._i, self._buf[self._i], self._sum, self._n

    def undo(self, mark: tuple) -> None:
        """Back to the state of `mark` (taken just before one `push`)."""
        i, old, self._sum, self._n = mark
        self._buf[i] = old
        self._i = i


def input_series(
    arch: NarxArchitecture, current_A, voltage_V, temperature_C=None, dt_s=None
) -> np.ndarray:
    """Raw (unscaled) input series of a whole record, shape (n, len(arch.inputs)).

    ``dt_s``: each sample's step [s], shape (n,) (``nodes.dataset.sample_dt_s``); needed when
    the current is dt-weighted."""
    i = np.asarray(current_A, dtype=np.float64).reshape(-1)
    if arch.current_input == "dt-weighted":
        if dt_s is None:
            raise ValueError("this architecture weights the current by dt: pass dt_s")
        i = i * (np.asarray(dt_s, dtype=np.float64).reshape(-1) / arch.sample_period_s)
    v = np.asarray(voltage_V, dtype=np.float64).reshape(-1)
    cols = {"current_A": i, "voltage_V": v}
    if "temperature_C" in arch.inputs:
        if temperature_C is None:
            raise ValueError("this architecture needs temperature_C")
        cols["temperature_C"] = np.asarray(temperature_C, dtype=np.float64).reshape(-1)
    if "current_avg_A" in arch.inputs or "voltage_avg_V" in arch.inputs:
        for name, src in (("current_avg_A", i), ("voltage_avg_V", v)):
            ma = MovingAverage(arch.average_window)
            push = ma.push
            cols[name] = np.array([push(x) for x in src.tolist()])
    return np.stack([cols[s] for s in arch.inputs], axis=1)


def scale(x, x_min, x_max):
    """mapminmax: [x_min, x_max] → [-1, 1] (elementwise, broadcasting)."""
    return (x - x_min) * (2.0 / (x_max - x_min)) - 1.0


def unscale(y, y_min, y_max):
    """Inverse of :func:`scale`."""
    return (y + 1.0) * ((y_max - y_min) / 2.0) + y_min


def regressors(arch: NarxArchitecture, xs: np.ndarray, ys_fb: np.ndarray) -> np.ndarray:
    """Open-loop (teacher-forced) regressor matrix, shape (n, arch.n_regressors).

    ``xs``: scaled input series (n, n_series); ``ys_fb``: scaled fed-back output (n,) — the
    reference for teacher forcing. Indices before 0 are clamped to sample 0.
    """
    n = xs.shape[0]
    idx = np.arange(n)
    cols = []
    for s in range(xs.shape[1]):
        for d in arch.input_delays:
            cols.append(xs[np.maximum(idx - d, 0), s])
    for d in arch.output_delays:
        cols.append(ys_fb[np.maximum(idx - d, 0)])
    return np.stack(cols, axis=1)


@dataclass
class NarxModel:
    """A trained network: architecture, scaling and weights (float64), plus metadata."""

    arch: NarxArchitecture
    x_min: np.ndarray  # (n_series,)
    x_max: np.ndarray  # (n_series,)
    y_min: float
    y_max: float
    W1: np.ndarray  # (hidden, n_regressors)
    b1: np.ndarray  # (hidden,)
    W2: np.ndarray  # (hidden,)
    b2: float
    training: dict = field(default_factory=dict)
    checksum: str = ""
    #: what it was trained on: ``{"level": "cell"|"pack", "capacity_Ah", "voltage_range_V"}``;
    #: None = the 48 V pack of the datasets (artifacts of format version 1)
    trained_on: dict | None = None

    def __post_init__(self) -> None:
        a = self.arch
        self.x_min = np.asarray(self.x_min, dtype=np.float64).reshape(-1)
        self.x_max = np.asarray(self.x_max, dtype=np.float64).reshape(-1)
        self.W1 = np.asarray(self.W1, dtype=np.float64)
        self.b1 = np.asarray(self.b1, dtype=np.float64).reshape(-1)
        self.W2 = np.asarray(self.W2, dtype=np.float64).reshape(-1)
        self.y_min, self.y_max, self.b2 = float(self.y_min), float(self.y_max), float(self.b2)
        expect = {
            "x_min": (len(a.inputs),),
            "x_max": (len(a.inputs),),
            "W1": (a.hidden, a.n_regressors),
            "b1": (a.hidden,),
            "W2": (a.hidden,),
        }
        for key, shape in expect.items():
            got = getattr(self, key).shape
            if got != shape:
                raise ValueError(f"{key} has shape {got}, the architecture needs {shape}")
        for key in ("x_min", "x_max", "W1", "b1", "W2"):
            if not np.all(np.isfinite(getattr(self, key))):
                raise ValueError(f"{key} contains non-finite values")
        if not all(math.isfinite(v) for v in (self.y_min, self.y_max, self.b2)):
            raise ValueError("y_min, y_max and b2 must be finite")
        if np.any(self.x_max <= self.x_min) or self.y_max <= self.y_min:
            raise ValueError("scaling ranges must have max > min")

    @property
    def level(self) -> str:
        """ "cell" or "pack": the level of the data it was trained on (and only runs on)."""
        return self.trained_on["level"] if self.trained_on else "pack"

    @property
    def name(self) -> str:
        """``layout<N>``, ``layout<N>-cell`` for a cell-level model (the id's prefix)."""
        return f"layout{self.arch.layout}" + ("-cell" if self.level == "cell" else "")

    @property
    def model_id(self) -> str:
        return f"{self.name}:{self.checksum[:8]}" if self.checksum else self.name

    def forward_scaled(self, z: np.ndarray) -> np.ndarray:
        """Network output (scaled) for regressor rows ``z`` (n, n_regressors) → (n,)."""
        return np.tanh(z @ self.W1.T + self.b1) @ self.W2 + self.b2


#: inputs this much of the training range beyond its ends still count as inside it
COVERAGE_MARGIN = 0.05
#: a share of the samples outside the training range above this is worth a warning
COVERAGE_WARN_FRACTION = 0.01


#: a record's median step this many times the network's sample period (or 1/that) is warned of
PERIOD_WARN_RATIO = 1.25


def input_coverage(model: NarxModel, current_A, voltage_V, temperature_C, dt_s) -> list[str]:
    """What of a record (series of shape (n,)) lies outside the ranges the network was trained
    on (its scaling, widened by `COVERAGE_MARGIN` of each span): one line per input with more
    than `COVERAGE_WARN_FRACTION` of the samples outside, e.g. ``voltage_V: 12.0 % of the
    samples outside the trained 46.9…57.2 (35.0…58.1 here)``; empty when the record is
    covered. There the network extrapolates and its estimates are not backed by training.
    A record whose median step is off the network's ``sample_period_s`` by more than
    `PERIOD_WARN_RATIO` gets a line too: the delays and moving averages count samples, so they
    span other times than in training."""
    xs = input_series(model.arch, current_A, voltage_V, temperature_C, dt_s)
    out = []
    step = float(np.median(np.asarray(dt_s, dtype=np.float64))) if np.size(dt_s) else 0.0
    trained = model.arch.sample_period_s
    if step > 0 and not 1 / PERIOD_WARN_RATIO <= step / trained <= PERIOD_WARN_RATIO:
        w = model.arch.average_window
        memory = f"its delays and {w}-sample means" if w else "its delays"
        out.append(
            f"sample period: its median step is {step:.4g} s, the network was trained at "
            f"{trained:.4g} s steps ({memory} span {step / trained:.3g}x the time here): its "
            f"estimates do not hold; resample the record to {trained:.4g} s"
        )
    for j, name in enumerate(model.arch.inputs):
        lo, hi = float(model.x_min[j]), float(model.x_max[j])
        pad = COVERAGE_MARGIN * (hi - lo)
        x = xs[:, j]
        outside = float(np.mean((x < lo - pad) | (x > hi + pad))) if x.size else 0.0
        if outside > COVERAGE_WARN_FRACTION:
            out.append(
                f"{name}: {100 * outside:.1f} % of the samples outside the trained "
                f"{lo:.4g}…{hi:.4g} ({float(x.min()):.4g}…{float(x.max()):.4g} here)"
            )
    return out


def loop_diagnostics(
    model: NarxModel, current_A, voltage_V, temperature_C, soc, sample_period_s: float, dt_s=None
) -> dict:
    """The closed loop linearised along the reference path (series of shape (n,)).

    Fed back the reference, the network's one-step output is
    ``y(t) ≈ y_ref(t) + r(t) + g(t)·δ`` for a fed-back error δ (g = Σ_d ∂f/∂y(t−d)), so the
    loop acts as an observer that pulls an error back with time constant
    ``τ = sample_period_s / (1 − g)`` and settles at the offset ``Σr / Σ(1 − g)``:

    ``loop_time_constant_s``: median τ [s]; ``loop_settling_offset``: that offset [fraction of
    SOC], the error the estimate drifts to when the run is long against τ. Both None on a
    record no longer than the network's delays, τ None where the loop does not pull back.
    """
    a = model.arch
    xs = scale(input_series(a, current_A, voltage_V, temperature_C, dt_s), model.x_min, model.x_max)
    ys = scale(np.asarray(soc, dtype=np.float64), model.y_min, model.y_max)
    depth = max(max(a.input_delays), max(a.output_delays))
    z = regressors(a, xs, ys)[depth:]
    if len(z) == 0:
        return {"loop_time_constant_s": None, "loop_settling_offset": None}
    h = np.tanh(z @ model.W1.T + model.b1)
    n_fb = len(a.output_delays)
    pull = 1.0 - ((1.0 - h * h) * model.W2) @ model.W1[:, -n_fb:].sum(axis=1)
    resid = (h @ model.W2 + model.b2 - ys[depth:]) * (model.y_max - model.y_min) / 2.0
    median_pull, total_pull = float(np.median(pull)), float(np.sum(pull))
    tau = sample_period_s / median_pull if median_pull > 0 else math.inf
    offset = float(np.sum(resid)) / total_pull if total_pull != 0 else math.inf
    return {
        "loop_time_constant_s": tau if math.isfinite(tau) else None,
        "loop_settling_offset": offset if math.isfinite(offset) else None,
    }


#: longest sum written out as one expression (a longer chain of additions overflows the
#: compiler's recursion limit; such networks take the loops)
_UNROLL_MAX_TERMS = 256


def _scalar_forward(model: NarxModel):
    """``f(z) -> y`` (scaled): the network on one regressor list, in the fixed order of
    :class:`NarxEstimator`, with Python floats and one ``np.tanh`` call.

    Written out as straight-line code with the weights as literals (``repr`` of a float reads
    back bit for bit): loops over the weights cost about twice the interpreter work per
    multiply-add, and this runs once per sample on the single-rig path. Python evaluates
    ``a + b + c`` as ``(a + b) + c``: the order of the loops.
    """
    hidden, n_reg = model.W1.shape
    w1, b1, w2, b2 = model.W1.tolist(), model.b1.tolist(), model.W2.tolist(), float(model.b2)
    if max(hidden, n_reg) > _UNROLL_MAX_TERMS:

        def forward(z, tanh=np.tanh):
            pre = []
            for row, b in zip(w1, b1, strict=True):
                acc = 0.0
                for w, x in zip(row, z, strict=True):
                    acc += w * x
                pre.append(acc + b)
            out = 0.0
            for h, w in zip(tanh(pre).tolist(), w2, strict=True):
                out += h * w
            return out + b2

        return forward
    pre = [
        " + ".join(["0.0", *(f"{w1[k][j]!r} * z{j}" for j in range(n_reg)), repr(b1[k])])
        for k in range(hidden)
    ]
    out = " + ".join(["0.0", *(f"h{k} * {w2[k]!r}" for k in range(hidden))])
    source = (
        "def forward(z, tanh=tanh):\n"
        f"    {''.join(f'z{j}, ' for j in range(n_reg))}= z\n"
        f"    {''.join(f'h{k}, ' for k in range(hidden))}= tanh([{', '.join(pre)}]).tolist()\n"
        f"    return ({out}) + {b2!r}\n"
    )
    namespace = {"tanh": np.tanh}
    exec(compile(source, f"<narx forward {model.model_id}>", "exec"), namespace)
    return namespace["forward"]


class NarxEstimator:
    """Closed-loop NARX estimator: feeds back its own previous estimates (as a BMS runs it).

    ``dt_s`` weights the current when the architecture says so (module docstring) and is
    otherwise unused (the network is trained at one sample period, ``arch.sample_period_s``);
    ``temperature_C`` is used only when it is one of the inputs. All four values must still be
    finite (and ``dt_s`` > 0) for a sample to be accepted, else the previous estimate is held.

    The network is evaluated in a fixed order, the generated C's: ``a_k = 0 + W1[k,0]·z_0 + … +
    W1[k,r-1]·z_{r-1}`` left to right, then ``+ b1_k``; ``h = tanh(a)`` (numpy's); ``y = 0 +
    h_0·W2_0 + … + h_{H-1}·W2_{H-1}``, then ``+ b2``. Every operation is one IEEE-rounded
    multiply or add, so a vectorised runtime doing the same operations elementwise
    (``nodes.estimator.batch``) gives the same bits, and no BLAS kernel choice can change them.
    """

    def __init__(self, model: NarxModel) -> None:
        self.model = model
        a = model.arch
        self.name = model.name
        self.model_id = model.model_id
        self.level = model.level
        self._period_s = a.sample_period_s if a.current_input == "dt-weighted" else None
        self._W1 = model.W1
        self._b1 = model.b1
        self._W2 = model.W2
        self._b2 = model.b2
        self._forward = _scalar_forward(model)
        self._xmin = model.x_min.tolist()
        self._gain = (2.0 / (model.x_max - model.x_min)).tolist()
        self._ymin, self._ymax = model.y_min, model.y_max
        self._n_series = len(a.inputs)
        self._inputs = a.inputs
        self._in_depth = max(a.input_delays) + 1
        self._out_depth = max(a.output_delays)
        # regressor j <- _xhist[d][s] (series-major, then delay), then _yhist[d - 1]
        self._z_in = tuple((d, s) for s in range(self._n_series) for d in a.input_delays)
        self._z_out = tuple(d - 1 for d in a.output_delays)
        self._zl = [0.0] * a.n_regressors
        self._soc: float | None = None

    @property
    def _z(self) -> np.ndarray:
        """The regressors of the last accepted step, shape (n_regressors,)."""
        return np.array(self._zl)

    def reset(self, initial_soc: float) -> None:
        soc = check_initial_soc(initial_soc)
        ys0 = float(scale(soc, self._ymin, self._ymax))
        self._yhist = [ys0] * self._out_depth  # _yhist[k] = y(t-1-k), scaled
        self._xhist: list[list[float]] | None = None  # _xhist[k] = scaled series at t-k
        window = self.model.arch.average_window
        inputs = self._inputs
        self._ma_i = MovingAverage(window) if "current_avg_A" in inputs else None
        self._ma_v = MovingAverage(window) if "voltage_avg_V" in inputs else None
        self._soc = soc

    def step(self, current_A: float, voltage_V: float, temperature_C: float, dt_s: float) -> float:
        if self._soc is None:
            raise RuntimeError("call reset(initial_soc) before step()")
        if not inputs_ok(current_A, voltage_V, temperature_C, dt_s):
            return self._soc
        current_A = float(current_A)
        if self._period_s is not None:  # the same arithmetic as input_series
            current_A *= dt_s / self._period_s
        voltage_V = float(voltage_V)
        raw = []
        for s in self._inputs:
            if s == "current_A":
                raw.append(current_A)
            elif s == "voltage_V":
                raw.append(voltage_V)
            elif s == "current_avg_A":
                raw.append(self._ma_i.push(current_A))
            elif s == "voltage_avg_V":
                raw.append(self._ma_v.push(voltage_V))
            else:
                raw.append(float(temperature_C))
        xs = [(r - m) * g - 1.0 for r, m, g in zip(raw, self._xmin, self._gain, strict=True)]
        if self._xhist is None:
            self._xhist = xh = [xs] * self._in_depth
        else:
            self._xhist = xh = [xs] + self._xhist[:-1]
        yh = self._yhist
        z = [xh[d][s] for d, s in self._z_in]
        z += [yh[k] for k in self._z_out]
        self._zl = z
        ys = self._forward(z)
        self._yhist = [ys] + yh[:-1]
        self._soc = (ys + 1.0) * ((self._ymax - self._ymin) / 2.0) + self._ymin
        return self._soc

    def rehearse(
        self, current_A: float, voltage_V: float, temperature_C: float, dt_s: float
    ) -> float:
        """``step`` with the state left as it was (``Estimator`` docstring): the histories are
        rebound by ``step``, not changed in place, and a moving average's push is undone."""
        if self._soc is None:
            raise RuntimeError("call reset(initial_soc) before rehearse()")
        saved = self._yhist, self._xhist, self._zl, self._soc
        rings = [(ma, ma.mark()) for ma in (self._ma_i, self._ma_v) if ma is not None]
        try:
            return self.step(current_A, voltage_V, temperature_C, dt_s)
        finally:
            self._yhist, self._xhist, self._zl, self._soc = saved
            for ma, mark in rings:
                ma.undo(mark)
