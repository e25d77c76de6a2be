"""The shape every SOC estimator shares, and the offline (simulation) runner."""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from nodes.dataset import MAX_STEP_FACTOR, sample_dt_s

__all__ = ["Estimator", "run_offline", "check_initial_soc"]


@runtime_checkable
class Estimator(Protocol):
    """A stateful SOC estimator; one object per rig.

    ``reset(initial_soc)`` must be called before the first ``step``. ``step`` takes one
    measurement (positive current = discharge) and returns the SOC estimate (fraction). A
    non-finite input (or a non-positive ``dt_s``) is rejected: the previous estimate is returned
    and the state is left untouched.

    Optional: ``rehearse(current_A, voltage_V, temperature_C, dt_s) -> float``, the estimate
    ``step`` would return, with the state left exactly as it was. A live peer runs it just before
    the next sample is due so that ``step`` then runs on warm caches (``docs/transports.md``).
    """

    name: str
    model_id: str

    def reset(self, initial_soc: float) -> None: ...

    def step(
        self, current_A: float, voltage_V: float, temperature_C: float, dt_s: float
    ) -> float: ...


def start_soc(announced_soc: float) -> float:
    """The SOC an estimator starts a run from: the run's announced ``initial_soc`` (the wire
    allows -0.05..1.05, a BMS's stored value a hair outside) clipped into 0..1."""
    return min(max(float(announced_soc), 0.0), 1.0)


def check_initial_soc(initial_soc) -> float:
    """Validated initial SOC as a float in 0..1 (``ValueError`` naming the value otherwise)."""
    try:
        soc = float(initial_soc)
    except (TypeError, ValueError):
        raise ValueError(f"initial_soc must be a number in 0..1, got {initial_soc!r}") from None
    if not (math.isfinite(soc) and 0.0 <= soc <= 1.0):
        raise ValueError(f"initial_soc must be a number in 0..1, got {initial_soc!r}")
    return soc


def inputs_ok(current_A: float, voltage_V: float, temperature_C: float, dt_s: float) -> bool:
    """True when a measurement may enter an estimator's state."""
    return (
        math.isfinite(current_A)
        and math.isfinite(voltage_V)
        and math.isfinite(temperature_C)
        and math.isfinite(dt_s)
        and dt_s > 0.0
    )


def measured_step_s(time_s: float, last_time_s: float | None, period_s: float) -> float:
    """The step [s] from the previous measurement (``last_time_s``; None: this is the run's
    first, which steps one ``period_s``) to one at ``time_s``. NaN when the time does not
    advance or jumps by more than ``MAX_STEP_FACTOR`` periods (a gap, which a file may not have
    either: nobody knows what the cell did in between): every estimator then holds its
    estimate, its state untouched, and the next step counts from ``time_s``."""
    if last_time_s is None:
        return period_s
    dt = time_s - last_time_s
    return dt if 0.0 < dt <= MAX_STEP_FACTOR * period_s else math.nan


def hold_jumps(dt_s: np.ndarray, period_s) -> np.ndarray:
    """``dt_s`` (shape (n,)) with NaN where :func:`measured_step_s` holds: a step that is not
    positive or longer than ``MAX_STEP_FACTOR`` × ``period_s`` (a scalar or shape (n,))."""
    return np.where((dt_s > 0.0) & (dt_s <= MAX_STEP_FACTOR * period_s), dt_s, np.nan)


def run_offline(
    est: Estimator, current_A, voltage_V, temperature_C, time_s, initial_soc
) -> np.ndarray:
    """Run ``est`` over a whole series ("simulation"); returns the SOC estimates, shape (n,).

    Calls ``reset(initial_soc)`` and then ``step`` sample by sample, so the result is bit-for-bit
    what a live (HIL) run of the same estimator produces on the same measurements. ``dt_s``
    follows ``nodes.dataset.sample_dt_s``: the difference of ``time_s``, for the first sample
    the median period; a step that is not positive or longer than :data:`MAX_STEP_FACTOR`
    median periods is not taken, as a live peer does (:func:`measured_step_s`).
    """
    i = np.asarray(current_A, dtype=np.float64).reshape(-1)
    v = np.asarray(voltage_V, dtype=np.float64).reshape(-1)
    temp = np.asarray(temperature_C, dtype=np.float64).reshape(-1)
    dt = sample_dt_s(time_s)
    dt[1:] = hold_jumps(dt[1:], dt[0])
    n = dt.size
    for name, arr in (("current_A", i), ("voltage_V", v), ("temperature_C", temp)):
        if arr.size != n:
            raise ValueError(f"{name} has {arr.size} samples but time_s has {n}")
    est.reset(initial_soc)
    out = np.empty(n)
    step = est.step
    # Python floats: the same types the live peer hands to step().
    rows = zip(i.tolist(), v.tolist(), temp.tolist(), dt.tolist(), strict=True)
    for k, (ik, vk, tk, dk) in enumerate(rows):
        out[k] = step(ik, vk, tk, dk)
    return out
