"""Stepping many rigs' estimators together: one state row ("slot") per rig, one call per tick.

A fleet's estimator service receives the samples of many rigs in one tick. A
:class:`BatchStepper` holds the state of every rig it serves in slots and steps any subset of
them in one call (``step(slots, current_A, voltage_V, temperature_C, dt_s)``, all of shape (n,)).
Each slot's estimates are bit for bit those of a scalar estimator
(``nodes.estimator.make_estimator``) reset and stepped with the same values alone:

- :class:`NarxBatch` runs a NARX artifact vectorised over rows with numpy: the scalar runtime's
  operations (``nodes.estimator.narx.NarxEstimator``: fixed-order sums, numpy's ``tanh``) done
  elementwise on columns, so every row gets the same IEEE roundings;
- :class:`ScalarBatch` keeps one scalar estimator per slot and steps them in a loop (coulomb,
  ekf, anything without a vectorised kernel).

Slots: ``add`` takes the lowest free slot (freed slots are reused first) and grows the capacity
geometrically only when none is free, so the capacity follows the peak number of rigs served at
once, however many come and go. A row whose inputs are not all finite (or whose ``dt_s`` ≤ 0)
holds its slot's previous estimate and changes no state, as the scalar estimators do.
"""

from __future__ import annotations

import functools
import heapq
import math
import operator
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from nodes.estimator.base import Estimator, check_initial_soc, inputs_ok
from nodes.estimator.narx import NarxEstimator, NarxModel, _scalar_forward, scale

__all__ = ["BatchStepper", "NarxBatch", "ScalarBatch", "make_batch"]

#: the levels a run's data may be of
LEVELS = ("pack", "cell")
#: capacity of a new stepper's first allocation (slots)
MIN_CAPACITY = 16


@runtime_checkable
class BatchStepper(Protocol):
    """The state of many rigs' estimators of one model, stepped together.

    ``model_id``: the model's id (as the scalar estimator's); ``level``: "pack" or "cell", the
    level of the data the model runs on.
    """

    model_id: str
    level: str

    def add(self, initial_soc: float) -> int:
        """A new slot, reset to ``initial_soc`` (fraction 0..1); returns its number."""
        ...

    def reset(self, slot: int, initial_soc: float) -> None:
        """Restart ``slot`` from ``initial_soc`` (as ``Estimator.reset``)."""
        ...

    def free(self, slot: int) -> None:
        """Release ``slot`` (a later ``add`` may return it)."""
        ...

    def step(self, slots, current_A, voltage_V, temperature_C, dt_s) -> np.ndarray:
        """One sample for each of ``slots`` (n,) (distinct slots in use): current [A] (+ =
        discharge), terminal voltage [V], cell temperature [°C], step since the slot's previous
        sample [s], each (n,) (or a scalar for all rows). Returns the SOC estimates (n,) float64
        in the order of ``slots``; a row with a non-finite input or ``dt_s`` ≤ 0 returns its
        slot's previous estimate and leaves the slot's state untouched."""
        ...

    def step_row(self, slot: int, current_A, voltage_V, temperature_C, dt_s) -> float:
        """``step([slot], ...)[0]`` for one slot, bit for bit, without numpy's cost per call
        (a few microseconds instead of ~0.3 ms): what a fleet uses when few rows came."""
        ...

    def soc(self, slot: int) -> float:
        """The last estimate of ``slot`` (its initial SOC before its first accepted sample)."""
        ...

    def __len__(self) -> int:
        """Slots in use."""
        ...


class _Slots:
    """Slot bookkeeping of the steppers: in-use mask, free slots (lowest first), capacity.

    Slots below ``_top`` have been handed out at least once; those not in use are on the
    ``_free`` heap. ``_top`` only grows when the heap is empty, that is when every slot below
    it is in use, so ``_top`` is the peak number of slots in use at once.
    """

    model_id: str
    level: str

    def __init__(self) -> None:
        self._capacity = 0
        self._top = 0
        self._n_used = 0
        self._free: list[int] = []
        self._used = np.zeros(0, dtype=bool)
        self._last = np.zeros(0)  # (capacity,) last estimate of each slot
        self._mark = np.zeros(0, dtype=np.intp)  # scratch of the duplicate check

    # --- what a stepper implements ---

    def _resize_state(self, capacity: int) -> None:
        raise NotImplementedError

    def _reset_state(self, slot: int, soc: float) -> None:
        raise NotImplementedError

    # --- slots ---

    @property
    def capacity(self) -> int:
        """Slots the state arrays hold (≥ the peak number in use; grown ×1.5 when full)."""
        return self._capacity

    def reserve(self, capacity: int) -> None:
        """Allocate state for at least ``capacity`` slots now (no growth until then)."""
        capacity = operator.index(capacity)
        if capacity > self._capacity:
            self._resize(capacity)

    def _resize(self, capacity: int) -> None:
        old = self._capacity
        used = np.zeros(capacity, dtype=bool)
        used[:old] = self._used
        last = np.zeros(capacity)
        last[:old] = self._last
        self._used, self._last = used, last
        self._mark = np.zeros(capacity, dtype=np.intp)
        self._resize_state(capacity)
        self._capacity = capacity

    def add(self, initial_soc: float) -> int:
        soc = check_initial_soc(initial_soc)
        if self._free:
            slot = heapq.heappop(self._free)
        else:
            slot = self._top
            if slot >= self._capacity:
                self._resize(max(MIN_CAPACITY, self._capacity + self._capacity // 2, slot + 1))
            self._top += 1
        self._reset_state(slot, soc)
        self._last[slot] = soc
        self._used[slot] = True
        self._n_used += 1
        return slot

    def add_many(self, initial_soc) -> np.ndarray:
        """`add` for many slots at once: ``initial_soc`` (n,) -> the new slots (n,) (the
        lowest free ones first, as n calls of `add`)."""
        socs = np.asarray(initial_soc, dtype=np.float64).reshape(-1)
        for soc in socs.tolist():
            check_initial_soc(soc)
        n = len(socs)
        reused = [heapq.heappop(self._free) for _ in range(min(n, len(self._free)))]
        fresh = n - len(reused)
        if self._top + fresh > self._capacity:
            need = self._top + fresh
            self._resize(max(MIN_CAPACITY, self._capacity + self._capacity // 2, need))
        slots = np.array(reused + list(range(self._top, self._top + fresh)), dtype=np.intp)
        self._top += fresh
        self._reset_states(slots, socs, len(reused))
        self._last[slots] = socs
        self._used[slots] = True
        self._n_used += n
        return slots

    def _reset_states(self, slots: np.ndarray, socs: np.ndarray, n_reused: int) -> None:
        """Reset `slots` (the first `n_reused` handed out before; the others never written)."""
        for slot, soc in zip(slots.tolist(), socs.tolist(), strict=True):
            self._reset_state(slot, soc)

    def _slot(self, slot) -> int:
        try:
            s = operator.index(slot)
        except TypeError:
            raise ValueError(f"slot must be an integer, got {slot!r}") from None
        if not (0 <= s < self._top and self._used[s]):
            raise ValueError(f"slot {s} is not in use")
        return s

    def reset(self, slot: int, initial_soc: float) -> None:
        s = self._slot(slot)
        soc = check_initial_soc(initial_soc)
        self._reset_state(s, soc)
        self._last[s] = soc

    def free(self, slot: int) -> None:
        s = self._slot(slot)
        self._used[s] = False
        self._n_used -= 1
        heapq.heappush(self._free, s)

    def soc(self, slot: int) -> float:
        return float(self._last[self._slot(slot)])

    def __len__(self) -> int:
        return self._n_used

    def _check_slots(self, slots) -> np.ndarray:
        """``slots`` as an intp array (n,): distinct slots in use, else ValueError naming one."""
        arr = np.asarray(slots)
        if arr.ndim != 1:
            raise ValueError(f"slots must be a 1-d array, got shape {arr.shape}")
        if arr.size == 0:
            return np.zeros(0, dtype=np.intp)
        if arr.dtype.kind not in "iu":
            raise ValueError(f"slots must be integers, got dtype {arr.dtype}")
        bad = (arr < 0) | (arr >= self._top)
        if bad.any():
            raise ValueError(f"slot {arr[bad.argmax()]} is not in use")
        s = arr.astype(np.intp, copy=False)
        idle = ~self._used[s]
        if idle.any():
            raise ValueError(f"slot {s[idle.argmax()]} is not in use")
        if s.size > 1:
            # stamp each slot with its row: a slot on two rows keeps only the later stamp
            rows = np.arange(s.size)
            self._mark[s] = rows
            dup = self._mark[s] != rows
            if dup.any():
                raise ValueError(f"slot {s[dup.argmax()]} appears more than once in one step")
        return s

    @staticmethod
    def _columns(n: int, **columns) -> list[np.ndarray]:
        out = []
        for name, value in columns.items():
            col = np.asarray(value, dtype=np.float64)
            if col.ndim == 0:
                col = np.full(n, col)
            elif col.shape != (n,):
                raise ValueError(f"{name} has shape {col.shape}, slots has ({n},)")
            out.append(col)
        return out


class ScalarBatch(_Slots):
    """One scalar estimator per slot, stepped in a loop (trivially the scalar results).

    ``make()``: a fresh estimator of the model (``reset`` not yet called); one is built per
    slot on its first use and reused when the slot is.
    """

    def __init__(self, make: Callable[[], Estimator]) -> None:
        super().__init__()
        self._make = make
        probe = make()
        self.model_id = probe.model_id
        self.level = getattr(probe, "level", "pack")
        self._est: list[Estimator | None] = []

    def _resize_state(self, capacity: int) -> None:
        self._est.extend([None] * (capacity - len(self._est)))

    def _reset_state(self, slot: int, soc: float) -> None:
        est = self._est[slot]
        if est is None:
            est = self._est[slot] = self._make()
        est.reset(soc)

    def step(self, slots, current_A, voltage_V, temperature_C, dt_s) -> np.ndarray:
        s = self._check_slots(slots)
        cols = self._columns(
            s.size, current_A=current_A, voltage_V=voltage_V, temperature_C=temperature_C, dt_s=dt_s
        )
        out = np.empty(s.size)
        est = self._est
        # Python floats: the types the per-rig peer hands to step()
        rows = zip(s.tolist(), *(c.tolist() for c in cols), strict=True)
        for k, (slot, i, v, t, dt) in enumerate(rows):
            out[k] = est[slot].step(i, v, t, dt)
        self._last[s] = out
        return out

    def step_row(self, slot: int, current_A, voltage_V, temperature_C, dt_s) -> float:
        s = self._slot(slot)
        soc = self._est[s].step(
            float(current_A), float(voltage_V), float(temperature_C), float(dt_s)
        )
        self._last[s] = soc
        return soc


def _two_sum(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(s, e)`` with ``s = fl(a + b)`` and ``a + b == s + e`` exactly (finite, no overflow)."""
    s = a + b
    bb = s - a
    e = a - (s - bb)
    e += b - bb
    return s, e


def block_sum_add(hi, lo, mag, x):
    """Add ``x`` (m,) to each row's running exact sum; returns the new ``(hi, lo, mag)`` (m,).

    Two error-free additions: ``hi`` takes ``x``, ``lo`` takes the error of that; the sum of
    the values added so far is exactly ``hi + lo + Σf``, where the f are the errors of the
    additions into ``lo``, and ``mag`` sums their magnitudes (0 while none rounded).
    """
    hi, e = _two_sum(hi, x)
    lo, f = _two_sum(lo, e)
    return hi, lo, mag + np.abs(f)


def block_sum_round(hi, lo, mag, n_terms: int) -> tuple[np.ndarray, np.ndarray]:
    """The correctly rounded exact sums (``math.fsum`` of the ``n_terms`` values added by
    :func:`block_sum_add`) where they can be certified: ``(sums, certified)``, (m,) each.

    ``r = fl(hi + lo)``, with its exact error ``t``. With ``mag`` 0 the exact sum is
    ``hi + lo`` and ``r`` is it correctly rounded, ties included. Otherwise the exact sum is
    ``r + t + δ``, ``|δ| ≤ Σ|f| ≈ mag`` (taken 2× over, for the roundings of ``mag``
    itself), and ``r`` is the correctly rounded sum when ``|t| + |δ|`` stays strictly inside
    half the gap to ``r``'s nearer neighbour. The rest (a tie or a near tie with inexact
    terms, a zero, inf, nan) is left to ``math.fsum``: ``certified`` is False there.
    """
    with np.errstate(all="ignore"):  # inf and nan rows end up not certified
        r, t = _two_sum(hi, lo)
        gap = np.minimum(np.nextafter(r, np.inf) - r, r - np.nextafter(r, -np.inf))
        certified = (mag == 0.0) | ((r != 0.0) & (2.0 * mag < gap * 0.5 - np.abs(t)))
    return r + 0.0, certified  # + 0.0: an exact zero sum is +0.0, as math.fsum's


def _two_sum_float(a: float, b: float) -> tuple[float, float]:
    """:func:`_two_sum` on Python floats: the same IEEE operations."""
    s = a + b
    bb = s - a
    e = a - (s - bb)
    e += b - bb
    return s, e


def _block_sum_round_float(hi: float, lo: float, mag: float) -> float | None:
    """:func:`block_sum_round` on one row: the sum, or None where it is not certified."""
    r, t = _two_sum_float(hi, lo)
    if mag == 0.0:
        return r + 0.0
    if r == 0.0 or not math.isfinite(r):
        return None
    gap = min(math.nextafter(r, math.inf) - r, r - math.nextafter(r, -math.inf))
    return r + 0.0 if 2.0 * mag < gap * 0.5 - abs(t) else None


class NarxBatch(_Slots):
    """A NARX artifact (any architecture) vectorised over slots with numpy.

    State per slot: one row of ``_f`` (capacity C, K) float64 holding the scaled input delay
    line (``in_depth × n_series``, sample t first), the scaled output history (``out_depth``,
    y(t-1) first), the running sums of the moving averages (``n_avg``), the exact sums of
    the values pushed since the rings last wrapped (``hi``, ``lo``, ``mag``: ``3 × n_avg``)
    and three small integers (exact in float64, so one gather serves all): started, ring
    position, ring fill; with moving-average inputs, one ring of raw values per averaged
    series, ``_ma_buf`` (C, n_avg, window) (layout 2: two 500-sample rings, 8 kB a slot).
    A step gathers the rows of the accepted slots (transposed: one contiguous (m,) array per
    quantity), does the operations of ``NarxEstimator.step`` on them and scatters them back.
    The network is ``a = 0; a += W1[:, j]·z_j`` for each regressor j in order, ``a += b1``,
    ``h = tanh(a)``, ``y = 0; y += h_k·W2_k`` for each neuron k in order, ``y += b2``:
    elementwise, so each row is rounded exactly as the scalar runtime rounds it.
    """

    def __init__(self, model: NarxModel) -> None:
        super().__init__()
        a = model.arch
        self.model = model
        self.model_id = model.model_id
        self.level = model.level
        self.name = model.name
        self._period_s = a.sample_period_s if a.current_input == "dt-weighted" else None
        self._inputs = a.inputs
        # the averaged series, in ring order
        self._averaged = tuple(s for s in a.inputs if s in ("current_avg_A", "voltage_avg_V"))
        n_avg = len(self._averaged)
        self._window = a.average_window if n_avg else 0
        self._xmin = model.x_min.tolist()
        self._gain = (2.0 / (model.x_max - model.x_min)).tolist()
        self._ymin, self._ymax = model.y_min, model.y_max
        self._yscale = (model.y_max - model.y_min) / 2.0
        n_s = self._n_series = len(a.inputs)
        self._in_depth = max(a.input_delays) + 1
        self._out_depth = max(a.output_delays)
        # columns of _f
        self._y0 = self._in_depth * n_s  # y(t-1)
        self._sum0 = self._y0 + self._out_depth  # the running sums of the moving averages
        self._hi0 = self._sum0 + n_avg  # the exact sums of the rings' values (block_sum_add)
        self._lo0 = self._hi0 + n_avg
        self._mag0 = self._lo0 + n_avg
        self._started = self._mag0 + n_avg
        self._pos = self._started + 1
        self._fill = self._pos + 1
        # regressor j <- column of _f (before the output history moves)
        self._z_cols = [d * n_s + s for s in range(n_s) for d in a.input_delays] + [
            self._y0 + d - 1 for d in a.output_delays
        ]
        self._w1_cols = [
            np.ascontiguousarray(model.W1[:, j : j + 1]) for j in range(a.n_regressors)
        ]
        self._b1 = np.ascontiguousarray(model.b1.reshape(-1, 1))
        self._w2 = model.W2.tolist()
        self._b2 = model.b2
        self._f = np.zeros((0, self._fill + 1))
        self._ma_buf = np.zeros((0, n_avg, self._window))
        self._forward = _scalar_forward(model)  # step_row's network: the scalar runtime's

    def _resize_state(self, capacity: int) -> None:
        for name in ("_f", "_ma_buf"):
            old = getattr(self, name)
            new = np.zeros((capacity, *old.shape[1:]))
            new[: old.shape[0]] = old
            setattr(self, name, new)

    def _reset_state(self, slot: int, soc: float) -> None:
        row = self._f[slot]
        row[:] = 0.0
        row[self._y0 : self._sum0] = float(scale(soc, self._ymin, self._ymax))
        self._ma_buf[slot] = 0.0  # a fresh MovingAverage's ring: zeros, subtracted as replaced

    def _reset_states(self, slots: np.ndarray, socs: np.ndarray, n_reused: int) -> None:
        self._f[slots] = 0.0
        # elementwise: the same IEEE operations as `scale` on one float
        self._f[slots, self._y0 : self._sum0] = scale(socs, self._ymin, self._ymax)[:, None]
        # written even where still zero from the allocation: the pages of new rigs' rings are
        # faulted in here, when the rigs start, not by their first sample
        self._ma_buf[slots] = 0.0

    def step(self, slots, current_A, voltage_V, temperature_C, dt_s) -> np.ndarray:
        s = self._check_slots(slots)
        i, v, t, dt = self._columns(
            s.size, current_A=current_A, voltage_V=voltage_V, temperature_C=temperature_C, dt_s=dt_s
        )
        ok = np.isfinite(i) & np.isfinite(v) & np.isfinite(t) & np.isfinite(dt) & (dt > 0.0)
        if not ok.all():
            s_ok, i, v, t, dt = s[ok], i[ok], v[ok], t[ok], dt[ok]
        else:
            s_ok = s
        if s_ok.size:
            self._advance(s_ok, i, v, t, dt)
        return self._last[s]

    def _write_inputs(self, g, i, v, t, avg) -> None:
        """The scaled inputs of sample t into ``g[:n_series]``: Python floats (`step_row`) or
        (m,) columns (`step`), the same operations either way."""
        for j, (name, lo, gain) in enumerate(
            zip(self._inputs, self._xmin, self._gain, strict=True)
        ):
            if name == "current_A":
                x = i
            elif name == "voltage_V":
                x = v
            elif name == "temperature_C":
                x = t
            else:
                x = avg[self._averaged.index(name)]
            g[j] = (x - lo) * gain - 1.0

    def step_row(self, slot: int, current_A, voltage_V, temperature_C, dt_s) -> float:
        s = self._slot(slot)
        i, v, t, dt = float(current_A), float(voltage_V), float(temperature_C), float(dt_s)
        if inputs_ok(i, v, t, dt):
            self._advance_row(s, i, v, t, dt)
        return float(self._last[s])

    def _advance_row(self, r: int, i: float, v: float, t: float, dt: float) -> None:
        """`_advance` for one slot with Python floats: the same operations in the same order."""
        g = self._f[r].tolist()
        if self._period_s is not None:
            i = i * (dt / self._period_s)
        avg: list[float] = []
        if self._averaged:
            w = self._window
            ring = self._ma_buf[r]
            pos = int(g[self._pos])
            for q, name in enumerate(self._averaged):
                x = i if name == "current_avg_A" else v
                g[self._sum0 + q] += x - float(ring[q, pos])
                ring[q, pos] = x
                hi, lo, mag = self._hi0 + q, self._lo0 + q, self._mag0 + q
                g[hi], e = _two_sum_float(g[hi], x)
                g[lo], f = _two_sum_float(g[lo], e)
                g[mag] = g[mag] + abs(f)
            pos += 1
            if pos == w:
                for q in range(len(self._averaged)):
                    total = _block_sum_round_float(
                        g[self._hi0 + q], g[self._lo0 + q], g[self._mag0 + q]
                    )
                    g[self._sum0 + q] = math.fsum(ring[q].tolist()) if total is None else total
                for k in range(self._hi0, self._started):
                    g[k] = 0.0
                pos = 0
            g[self._pos] = float(pos)
            fill = min(g[self._fill] + 1.0, float(w))
            g[self._fill] = fill
            avg = [g[self._sum0 + q] / fill for q in range(len(self._averaged))]
        n_s, depth = self._n_series, self._in_depth
        if depth > 1:
            g[n_s : depth * n_s] = g[: (depth - 1) * n_s]
        self._write_inputs(g, i, v, t, avg)
        if depth > 1 and g[self._started] == 0.0:
            first = g[:n_s]
            for d in range(1, depth):
                g[d * n_s : (d + 1) * n_s] = first
        g[self._started] = 1.0
        y = self._forward([g[c] for c in self._z_cols])
        y0 = self._y0
        if self._out_depth > 1:
            g[y0 + 1 : self._sum0] = g[y0 : self._sum0 - 1]
        g[y0] = y
        self._f[r] = g
        self._last[r] = (y + 1.0) * self._yscale + self._ymin

    def _push_averages(self, r, g, sources) -> list[np.ndarray]:
        """``MovingAverage.push`` of each source (m,) on rows ``r`` (their gathered state ``g``,
        (K, m), updated in place); returns the means, one (m,) per averaged series.

        ``MovingAverage`` re-sums its ring exactly (``math.fsum``) when it wraps, that is when
        the ring holds exactly the values pushed since the previous wrap (or the reset). Those
        values are summed exactly as they come (``block_sum_add``), so a wrap costs no pass
        over the ring, however many rows wrap at once; only a sum that cannot be certified
        correctly rounded (``block_sum_round``: ties, near ties) is left to ``math.fsum``.
        """
        w, n_avg = self._window, len(sources)
        pos = g[self._pos].astype(np.intp)
        flat = self._ma_buf.reshape(-1)
        base = r * (n_avg * w) + pos
        for q, x in enumerate(sources):
            at = base + q * w
            g[self._sum0 + q] += x - flat[at]
            flat[at] = x
            hi, lo, mag = self._hi0 + q, self._lo0 + q, self._mag0 + q
            g[hi], g[lo], g[mag] = block_sum_add(g[hi], g[lo], g[mag], x)
        pos += 1
        wrapped = np.flatnonzero(pos == w)
        if wrapped.size:
            for q in range(n_avg):
                hi, lo, mag = self._hi0 + q, self._lo0 + q, self._mag0 + q
                total, certified = block_sum_round(
                    g[hi, wrapped], g[lo, wrapped], g[mag, wrapped], w
                )
                for k in np.flatnonzero(~certified).tolist():
                    total[k] = math.fsum(self._ma_buf[r[wrapped[k]], q].tolist())
                g[self._sum0 + q, wrapped] = total
            g[self._hi0 : self._started, wrapped[:, None]] = 0.0  # the next blocks start empty
            pos[wrapped] = 0
        g[self._pos] = pos
        fill = np.minimum(g[self._fill] + 1.0, float(w))
        g[self._fill] = fill
        return [g[self._sum0 + q] / fill for q in range(n_avg)]

    def _advance(self, r, i, v, t, dt) -> None:
        # the rows' state, transposed: each quantity one contiguous (m,) row
        g = np.take(self._f, r, axis=0).T.copy()  # (K, m)
        if self._period_s is not None:  # the same arithmetic as NarxEstimator.step
            i = i * (dt / self._period_s)
        avg: list[np.ndarray] = []
        if self._averaged:
            avg = self._push_averages(
                r, g, [i if s == "current_avg_A" else v for s in self._averaged]
            )
        n_s, depth = self._n_series, self._in_depth
        if depth > 1:  # the delay line moves by one sample
            g[n_s : depth * n_s] = g[: (depth - 1) * n_s].copy()
        self._write_inputs(g, i, v, t, avg)
        if depth > 1:
            fresh = np.flatnonzero(g[self._started] == 0.0)
            if fresh.size:  # a delayed input before the first sample takes its value
                first = g[:n_s, fresh]
                for d in range(1, depth):
                    g[d * n_s : (d + 1) * n_s, fresh] = first
        g[self._started] = 1.0
        m = r.size
        acc = np.zeros((self._b1.shape[0], m))
        prod = np.empty_like(acc)
        for w_col, col in zip(self._w1_cols, self._z_cols, strict=True):
            np.multiply(w_col, g[col], out=prod)
            acc += prod
        acc += self._b1
        np.tanh(acc, out=acc)
        y = np.zeros(m)
        for h, w in zip(acc, self._w2, strict=True):
            y += h * w
        y += self._b2
        y0 = self._y0
        if self._out_depth > 1:
            g[y0 + 1 : self._sum0] = g[y0 : self._sum0 - 1].copy()
        g[y0] = y
        self._f[r] = g.T
        self._last[r] = (y + 1.0) * self._yscale + self._ymin


def make_batch(spec: str, level: str | None = None) -> BatchStepper:
    """A batch stepper of the estimator ``make_estimator(spec, level)`` would build.

    ``spec``: ``"coulomb"``, ``"ekf"`` (built for ``level``, default "pack"), a shipped artifact
    name or the path of a NARX artifact (:class:`NarxBatch`; its level is its own and
    ``level`` is ignored, as by ``make_estimator``: compare ``.level`` with the run's).
    Errors as ``make_estimator``'s (``FileNotFoundError``, ``ValueError``).
    """
    if level is not None and level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}, got {level!r}")
    from nodes.estimator import make_estimator

    spec = str(spec)
    make = functools.partial(make_estimator, spec, level or "pack")
    probe = make()
    if isinstance(probe, NarxEstimator):
        return NarxBatch(probe.model)
    return ScalarBatch(make)
