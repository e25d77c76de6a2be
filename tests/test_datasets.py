"""Datasets: lengths, ranges, CD/CS behaviour, determinism, sensor class, CLI, bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nodes.cli import main as cli_main
from nodes.dataset import REQUIRED_COLUMNS, load_csv
from nodes.plant.datasets import DATASET_NAMES, PROFILES, generate
from nodes.plant.sensor import CurrentSensorParams

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def ds_dir(dataset_dir):
    return dataset_dir


@pytest.fixture
def ds(datasets):
    return datasets


def test_files_and_header(ds_dir):
    for name in DATASET_NAMES:
        header = (ds_dir / f"{name}.csv").read_text().split("\n", 1)[0].split(",")
        assert header[: len(REQUIRED_COLUMNS)] == list(REQUIRED_COLUMNS)
    meta = json.loads((ds_dir / "datasets.json").read_text())
    assert meta["seed"] == 0 and set(meta["datasets"]) == set(DATASET_NAMES)


def test_train_length_and_sample_period(ds):
    train = ds["train"]
    assert train.n == 75_320
    assert train.time_s[0] == pytest.approx(0.1) and train.time_s[-1] == pytest.approx(7532.0)
    for d in ds.values():
        assert d.sample_period_s == pytest.approx(0.1, abs=1e-12)
        np.testing.assert_allclose(np.diff(d.time_s), 0.1, atol=1e-9)


def test_current_and_cell_voltage_ranges(ds):
    for name, d in ds.items():
        for col in (d.current_A, d.current_true_A):
            assert np.all(np.abs(col) <= 100.0), name
        cell = d.voltage_V / 14
        assert cell.min() >= 2.5 and cell.max() <= 4.2, name
        assert np.all((d.soc > 0.0) & (d.soc < 1.0)), name
        assert np.all(np.isfinite(d.temperature_C)) and d.temperature_C.min() >= 25.0 - 1e-9


def test_test_a_is_charge_depleting(ds):
    d = ds["test_a"]
    assert d.soc[-1] <= d.initial_soc() - 0.3
    assert np.all(d.extra["mode"] == 0)


def test_test_b_is_charge_sustaining(ds):
    d = ds["test_b"]
    assert np.max(np.abs(d.soc - d.initial_soc())) <= 0.1
    assert np.all(d.extra["mode"] == 1)


def test_train_mixes_modes_and_soc_levels(ds):
    d = ds["train"]
    mode = d.extra["mode"]
    assert 0.3 < np.mean(mode == 0) < 0.7  # both CD and CS, neither dominating
    assert d.soc.max() - d.soc.min() >= 0.5
    assert np.abs(d.current_true_A).max() > 80.0  # strong pulses for the resistance effect
    # charge-sustaining at more than one SOC level
    targets = {s.soc_target for s in PROFILES["train"].segments if s.mode == "cs"}
    assert len(targets) >= 3


def test_tests_use_cycles_not_in_training():
    train = {s.cycle for s in PROFILES["train"].segments}
    for name in ("test_a", "test_b"):
        assert not train & {s.cycle for s in PROFILES[name].segments}, name


def test_charge_conservation_in_the_files(ds, ds_dir):
    q = json.loads((ds_dir / "datasets.json").read_text())["capacity_Ah"]
    assert q == pytest.approx(25.0, rel=2e-3)  # the pack's capacity at the 25 °C ambient
    for name, d in ds.items():
        dt = d.sample_period_s
        coulomb = d.initial_soc(q) - np.cumsum(d.current_true_A) * dt / (q * 3600.0)
        assert np.max(np.abs(d.soc - coulomb)) < 1e-9, name


def test_current_sensor_error_within_class(ds):
    p = CurrentSensorParams()
    for name, d in ds.items():
        err = d.current_A - d.current_true_A
        bound = p.error_bound_A(d.current_true_A) + p.resolution_A
        assert np.all(np.abs(err) <= bound), name
        assert np.std(err) > 0.02, name
        # a constant offset: the error at small currents is centred on one value, not on 0
        small = np.abs(d.current_true_A) < 1.0
        offset = np.median(err[small])
        assert abs(np.mean(err[small]) - offset) < 0.01, name
        assert abs(offset) <= p.offset_max_A + p.resolution_A, name
    offsets = {
        round(float(np.median((d.current_A - d.current_true_A)[np.abs(d.current_true_A) < 1.0])), 3)
        for d in ds.values()
    }
    assert len(offsets) == len(ds)  # drawn per dataset


def test_same_seed_same_files_other_seed_other_sensor(ds_dir, tmp_path):
    assert cli_main(["datasets", "--out", str(tmp_path / "a"), "--seed", "0", "--no-progress"]) == 0
    for name in DATASET_NAMES:
        assert (tmp_path / "a" / f"{name}.csv").read_bytes() == (
            ds_dir / f"{name}.csv"
        ).read_bytes(), name
    generate(tmp_path / "b", seed=1, progress=False)
    a = load_csv(ds_dir / "test_a.csv")
    b = load_csv(tmp_path / "b" / "test_a.csv")
    np.testing.assert_array_equal(a.current_true_A, b.current_true_A)
    assert not np.array_equal(a.current_A, b.current_A)


def test_bad_seed_and_bad_files(tmp_path, capsys):
    with pytest.raises(ValueError, match="-1"):
        generate(tmp_path, seed=-1, progress=False)
    assert cli_main(["datasets", "--out", str(tmp_path), "--seed", "-3"]) == 2
    assert "-3" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,current_A,voltage_V\n0.1,1,50\n")
    with pytest.raises(ValueError, match="current_true_A"):
        load_csv(bad)
    with pytest.raises(FileNotFoundError):
        load_csv(tmp_path / "missing.csv")


def test_live_cycle_run_for_the_plant_peer():
    from nodes.plant.live import run_from_cycle

    run = run_from_cycle("us06", "cd", soc0=0.7, seed=2, limit=50)
    assert run.n == 50 and run.soc[0] == pytest.approx(0.7, abs=1e-3)
    full = run_from_cycle("wltc_3b", "cs", soc0=0.5)
    assert full.n == 18_000 and np.max(np.abs(full.soc - 0.5)) < 0.1
    for kwargs, word in (({"strategy": "eco"}, "eco"), ({"soc0": 1.5}, "1.5")):
        with pytest.raises(ValueError, match=word):
            run_from_cycle("udds", **kwargs)
    with pytest.raises(ValueError, match="nedc"):
        run_from_cycle("nedc")
