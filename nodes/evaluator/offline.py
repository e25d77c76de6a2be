"""Offline ("simulation") evaluation of an SOC estimator over a dataset: the numbers, no I/O.

Metrics as the paper defines them (``nodes.metrics``): MSPE (eq. 8), MAPE = maximum absolute
error (eq. 9), RMSE and MAE, SOC as a fraction. With a wrong start, the time until the estimate
stays within the tolerance is reported too; for a NARX network, the closed loop linearised
along the reference path (``nodes.estimator.narx.loop_diagnostics``).
"""

from __future__ import annotations

import math

from nodes.dataset import Dataset, sample_dt_s
from nodes.errors import UserError
from nodes.estimator import Estimator, make_estimator, run_offline
from nodes.estimator.narx import NarxEstimator, loop_diagnostics
from nodes.metrics import recovery_time_s, soc_metrics

__all__ = ["ToleranceError", "check_tolerance", "evaluate", "estimate_series"]


class ToleranceError(UserError, ValueError):
    """A recovery tolerance outside 0 < tolerance < 1: a ``ValueError`` of :func:`evaluate`,
    which the command line reports as the user's mistake (``soc-hil evaluate --tolerance``)."""


def check_tolerance(tolerance: float) -> float:
    """``tolerance`` if it is an error band of SOC, a fraction in 0 < tolerance < 1;
    :class:`ToleranceError` naming it otherwise."""
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and 0 < tolerance < 1):
        raise ToleranceError(
            f"bad --tolerance {tolerance!r}: the error band is a fraction of SOC, "
            "0 < tolerance < 1 (0.02 = 2 %)"
        )
    return float(tolerance)


def estimate_series(spec: str | Estimator, ds: Dataset, initial_soc: float | None = None):
    """(estimator, SOC estimates of shape (n,)) of estimator ``spec`` (a spec for
    ``make_estimator``, or an estimator) run over ``ds``. ``ValueError`` when the estimator
    is of another level (cell or pack) than ``ds``."""
    est = make_estimator(spec, level=ds.level) if isinstance(spec, str) else spec
    level = getattr(est, "level", "pack")
    if level != ds.level:
        raise ValueError(
            f"{est.model_id} is a {level}-level estimator and {ds.name} is {ds.level}-level "
            "data: move the data with nodes.dataset.to_level first"
        )
    soc0 = float(ds.soc[0]) if initial_soc is None else float(initial_soc)
    soc = run_offline(est, ds.current_A, ds.voltage_V, ds.temperature_C, ds.time_s, soc0)
    return est, soc


def evaluate(
    spec: str | Estimator,
    ds: Dataset,
    initial_soc: float | None = None,
    tolerance: float = 0.02,
    *,
    keep_series: bool = False,
) -> dict:
    """Metrics of estimator ``spec`` over ``ds``, started from ``initial_soc`` (default: the
    first reference SOC). Keys: mspe, mape, rmse, mae, samples, model, model_id, data,
    initial_soc, initial_error, recovery_s (None: never), tolerance; loop_* for a NARX;
    with ``keep_series``, ``soc_estimate``: the estimates, shape (n,). :class:`ToleranceError`
    (a ``ValueError``) for a ``tolerance`` outside 0 < tolerance < 1."""
    tolerance = check_tolerance(tolerance)
    soc0 = float(ds.soc[0]) if initial_soc is None else float(initial_soc)
    est, soc_est = estimate_series(spec, ds, soc0)
    out = soc_metrics(ds.soc, soc_est)
    rec = recovery_time_s(ds.time_s, ds.soc, soc_est, tolerance)
    out.update(
        {
            "model": est.name,
            "model_id": est.model_id,
            "data": ds.name,
            "initial_soc": soc0,
            "initial_error": soc0 - float(ds.soc[0]),
            "recovery_s": rec if math.isfinite(rec) else None,
            "tolerance": tolerance,
        }
    )
    if keep_series:
        out["soc_estimate"] = soc_est
    if isinstance(est, NarxEstimator):
        out.update(
            loop_diagnostics(
                est.model,
                ds.current_A,
                ds.voltage_V,
                ds.temperature_C,
                ds.soc,
                ds.sample_period_s,
                sample_dt_s(ds.time_s),
            )
        )
    return out
