import math

import numpy as np
import pytest

from nodes.metrics import recovery_time_s, soc_metrics


def test_soc_metrics_values():
    ref = np.array([0.50, 0.60, 0.70, 0.80])
    est = np.array([0.51, 0.58, 0.70, 0.83])
    m = soc_metrics(ref, est)
    err = np.array([-0.01, 0.02, 0.0, -0.03])
    assert m["samples"] == 4
    assert m["mspe"] == pytest.approx(np.mean(err**2), rel=1e-12)
    assert m["mape"] == pytest.approx(0.03, rel=1e-12)  # paper eq. 9: the maximum
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean(err**2)), rel=1e-12)
    assert m["mae"] == pytest.approx(0.015, rel=1e-12)
    assert set(m) == {"mspe", "mape", "rmse", "mae", "samples"}
    assert all(isinstance(m[k], float) for k in ("mspe", "mape", "rmse", "mae"))


def test_soc_metrics_perfect_estimate_is_zero():
    ref = np.linspace(0.2, 0.9, 100)
    assert soc_metrics(ref, ref.copy())["mape"] == 0.0


@pytest.mark.parametrize(
    ("ref", "est", "match"),
    [
        ([0.5, 0.6], [0.5], "2 samples"),
        ([], [], "empty"),
        ([0.5, float("nan")], [0.5, 0.5], "soc_ref has 1 non-finite"),
        ([0.5, 0.5], [0.5, float("inf")], "soc_est has 1 non-finite value.*index 1"),
    ],
)
def test_soc_metrics_rejects_bad_input(ref, est, match):
    with pytest.raises(ValueError, match=match):
        soc_metrics(ref, est)


def test_recovery_time():
    t = np.arange(10) * 0.5
    ref = np.full(10, 0.5)
    est = np.array([0.6, 0.55, 0.53, 0.51, 0.515, 0.53, 0.519, 0.50, 0.50, 0.50])
    # last sample outside 0.02 is index 5 -> recovered at t[6] - t[0] = 3.0 s
    assert recovery_time_s(t, ref, est, 0.02) == pytest.approx(3.0)
    assert recovery_time_s(t, ref, ref, 0.02) == 0.0
    est_bad = est.copy()
    est_bad[-1] = 0.6
    assert recovery_time_s(t, ref, est_bad, 0.02) == math.inf
    with pytest.raises(ValueError, match="tolerance"):
        recovery_time_s(t, ref, est, 0.0)
