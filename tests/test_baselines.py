"""Coulomb counting and EKF baselines."""

import math

import numpy as np
import pytest

from nodes.estimator import make_estimator, run_offline
from nodes.estimator.coulomb import CoulombEstimator
from nodes.estimator.ekf import EkfEstimator
from nodes.metrics import recovery_time_s, soc_metrics


def test_coulomb_integrates_the_measured_current_exactly():
    est = CoulombEstimator(25.0)
    est.reset(0.8)
    for _ in range(3600):
        soc = est.step(10.0, 50.0, 25.0, 0.1)  # 10 A for 360 s = 1 Ah of 25 Ah
    assert soc == pytest.approx(0.8 - 1.0 / 25.0, abs=1e-12)
    soc = est.step(-20.0, 50.0, 25.0, 0.5)  # charging raises the SOC
    assert soc == pytest.approx(0.76 + 20.0 * 0.5 / 90000.0, abs=1e-12)


def test_coulomb_rejects_bad_samples_and_config():
    est = make_estimator("coulomb")
    est.reset(0.5)
    for args in (
        (math.nan, 50.0, 25.0, 0.1),
        (5.0, math.inf, 25.0, 0.1),
        (5.0, 50.0, 25.0, -0.1),
        (5.0, 50.0, 25.0, math.nan),
    ):
        assert est.step(*args) == 0.5
    with pytest.raises(ValueError, match="capacity_Ah"):
        CoulombEstimator(0.0)
    with pytest.raises(RuntimeError, match="reset"):
        CoulombEstimator().step(1.0, 50.0, 25.0, 0.1)


def _drive(n=6000, seed=0, soc0=0.7):
    from nodes.plant.pack import PackModel, default_pack_params

    rng = np.random.default_rng(seed)
    cur = np.clip(np.cumsum(rng.normal(0.0, 2.0, n)), -60.0, 60.0) + 5.0
    sim = PackModel(default_pack_params(), soc0).simulate(cur, 0.1)
    meas = cur * 1.004 + 0.2 + rng.normal(0.0, 0.05, n)  # gain and offset error
    return sim["time_s"], meas, sim["voltage_V"], sim["temperature_C"], sim["soc"]


def _drive_ekf_model(n=6000, seed=0, soc0=0.7):
    """A drive through the EKF's own 1RC model (25 °C): what the filter itself assumes."""
    from nodes.estimator.ekf import load_ekf_params

    p = load_ekf_params()
    rng = np.random.default_rng(seed)
    cur = np.clip(np.cumsum(rng.normal(0.0, 2.0, n)), -60.0, 60.0) + 5.0
    soc = soc0 - np.cumsum(cur) * 0.1 / (3600 * p.capacity_Ah)
    ocv, r0, r1, tau = (x[0] for x in p.tables(soc, [25.0]))
    a = np.exp(-0.1 / tau)
    v_rc = np.zeros(n)
    for k in range(n):
        v_rc[k] = (v_rc[k - 1] if k else 0.0) * a[k] + r1[k] * (1 - a[k]) * cur[k]
    v = ocv - r0 * cur - v_rc + rng.normal(0.0, 0.005, n)
    meas = cur * 1.004 + 0.2 + rng.normal(0.0, 0.05, n)  # gain and offset error
    return 0.1 * np.arange(1, n + 1), meas, v, np.full(n, 25.0), soc


@pytest.mark.timeout(60)
def test_ekf_tracks_and_recovers_from_a_wrong_start():
    t, i, v, temp, soc = _drive_ekf_model()
    ekf = EkfEstimator()
    good = run_offline(ekf, i, v, temp, t, soc[0])
    assert soc_metrics(soc, good)["mape"] < 0.005  # on its own model the filter is exact
    wrong = run_offline(ekf, i, v, temp, t, soc[0] - 0.1)
    rec = recovery_time_s(t, soc, wrong, 0.02)
    assert rec < 60.0
    assert np.max(np.abs(wrong - soc)[t > 120.0]) < 0.005
    coulomb = run_offline(make_estimator("coulomb"), i, v, temp, t, soc[0] - 0.1)
    assert np.min(np.abs(coulomb - soc)) > 0.09  # coulomb counting never recovers


@pytest.mark.timeout(60)
def test_ekf_on_the_plant_forgets_a_wrong_start():
    # the plant is not the EKF's model (2 RC, hysteresis): the filter keeps a model error, but
    # a wrong start is forgotten: it joins the run that started right
    t, i, v, temp, soc = _drive()
    good = run_offline(EkfEstimator(), i, v, temp, t, soc[0])
    wrong = run_offline(EkfEstimator(), i, v, temp, t, soc[0] - 0.1)
    assert np.max(np.abs(wrong - good)[t > 300.0]) < 0.002
    assert soc_metrics(soc, good)["mape"] < 0.15


def test_ekf_holds_on_non_finite_input():
    t, i, v, temp, soc = _drive(200)
    a, b = EkfEstimator(), EkfEstimator()
    a.reset(0.65)
    b.reset(0.65)
    for k in range(100):
        a.step(i[k], v[k], temp[k], 0.1)
        held = b.step(i[k], v[k], temp[k], 0.1)
    assert a.step(i[100], math.nan, temp[100], 0.1) == held
    for k in range(100, 200):
        assert a.step(i[k], v[k], temp[k], 0.1) == b.step(i[k], v[k], temp[k], 0.1)
    with pytest.raises(ValueError, match="voltage_noise_V"):
        EkfEstimator(voltage_noise_V=-1.0)


def test_ekf_model_is_its_own_not_the_plants():
    from nodes.estimator.ekf import load_ekf_params
    from nodes.plant.pack import default_pack_params, ocv_V

    p = load_ekf_params()
    assert p.capacity_Ah == 25.0 and 25.0 in p.temperatures_C
    k = p.temperatures_C.index(25.0)
    assert 8 <= len(p.ocv_soc[k]) <= 20  # a dozen rest points, not a 101-point table
    ocv, r0, _r1, _tau = p.tables([0.3, 0.5, 0.7], [25.0])
    plant = np.asarray(ocv_V(default_pack_params(), np.array([0.3, 0.5, 0.7]), 25.0))
    assert np.all(np.abs(ocv[0] - plant) < 0.5)  # the same cell ...
    assert np.max(np.abs(ocv[0] - plant)) > 1e-3  # ... identified otherwise
    assert np.all(r0[0] == r0[0][0])  # one R0 per temperature


def test_ekf_parameter_file_errors_name_the_key(tmp_path):
    import json

    from nodes import paths
    from nodes.estimator.ekf import load_ekf_params

    d = json.loads(paths.ekf_params_file().read_text())
    del d["r0_ohm"]
    bad = tmp_path / "ekf.json"
    bad.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="r0_ohm"):
        load_ekf_params(bad)


@pytest.mark.timeout(120)
def test_shipped_ekf_parameters_are_reproduced_from_the_cell_data(tmp_path):
    from pathlib import Path

    from nodes import paths
    from training.identify_ekf import main

    data = Path(__file__).resolve().parents[2] / "shared" / "data" / "lg_hg2"
    if not data.is_dir():
        pytest.skip("LG HG2 raw data (../shared/data/lg_hg2) not here")
    out = tmp_path / "ekf_cell.json"
    assert main(["--data", str(data), "--out", str(out)]) == 0
    assert out.read_text() == paths.ekf_params_file().read_text()
