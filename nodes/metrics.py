"""SOC accuracy metrics, as the paper defines them (SOC as a fraction 0..1 throughout).

- MSPE (paper eq. 8): mean of the squared error.
- MAPE (paper eq. 9): the *maximum* absolute error (print it as % in tables).
- RMSE and MAE: root mean squared error and mean absolute error.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["soc_metrics", "recovery_time_s"]


def _pair(soc_ref, soc_est) -> tuple[np.ndarray, np.ndarray]:
    ref = np.asarray(soc_ref, dtype=np.float64).reshape(-1)
    est = np.asarray(soc_est, dtype=np.float64).reshape(-1)
    if ref.shape != est.shape:
        raise ValueError(f"soc_ref has {ref.size} samples but soc_est has {est.size}")
    if ref.size == 0:
        raise ValueError("no samples: soc_ref and soc_est are empty")
    for name, arr in (("soc_ref", ref), ("soc_est", est)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ValueError(f"{name} has {bad.size} non-finite value(s), first at index {bad[0]}")
    return ref, est


def soc_metrics(soc_ref, soc_est) -> dict:
    """Accuracy of an SOC estimate against the reference.

    ``soc_ref``, ``soc_est``: equal-length 1-D sequences of SOC fractions.
    Returns ``{"mspe", "mape", "rmse", "mae"}`` as floats (fractions; ``mspe`` in fraction²)
    and ``"samples"`` (int). Raises ``ValueError`` on length mismatch, empty or non-finite input.
    """
    ref, est = _pair(soc_ref, soc_est)
    err = ref - est
    mspe = float(np.mean(err * err))
    return {
        "mspe": mspe,
        "mape": float(np.max(np.abs(err))),
        "rmse": math.sqrt(mspe),
        "mae": float(np.mean(np.abs(err))),
        "samples": int(err.size),
    }


def recovery_time_s(time_s, soc_ref, soc_est, tolerance: float = 0.02) -> float:
    """Time [s] from the first sample until |error| ≤ ``tolerance`` for good (all later samples).

    Returns 0.0 when the estimate is within tolerance throughout and ``math.inf`` when it is
    still outside at the last sample.
    """
    ref, est = _pair(soc_ref, soc_est)
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if t.shape != ref.shape:
        raise ValueError(f"time_s has {t.size} samples but soc_ref has {ref.size}")
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive number, got {tolerance!r}")
    outside = np.flatnonzero(np.abs(ref - est) > tolerance)
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last == ref.size - 1:
        return math.inf
    return float(t[last + 1] - t[0])
