"""Measured LG 18650HG2 files: read as cell-level datasets, and the plant validated on them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nodes.cli import main
from nodes.dataset import LG_HG2_COLUMNS, load_csv

pytestmark = pytest.mark.timeout(60)

EXCERPT = Path(__file__).parent / "data" / "lg_hg2_551_US06_excerpt.csv"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "lg_hg2" / "drive_cycles"


def _raw(path: Path) -> dict[str, np.ndarray]:
    header = path.read_text().split("\n", 1)[0].split(",")
    cols = [header.index(c) for c in LG_HG2_COLUMNS]
    data = np.genfromtxt(path, delimiter=",", skip_header=1, usecols=cols)
    return dict(zip(LG_HG2_COLUMNS, data.T, strict=True))


def test_lg_hg2_file_is_read_at_cell_level_with_discharge_positive():
    ds = load_csv(EXCERPT)
    raw = _raw(EXCERPT)
    assert ds.level == "cell" and ds.n == 600
    assert np.array_equal(ds.current_A, -raw["Current [A]"])  # the files count discharge < 0
    assert np.array_equal(ds.current_true_A, ds.current_A)
    assert np.array_equal(ds.voltage_V, raw["Voltage [V]"])
    assert np.array_equal(ds.temperature_C, raw["Temperature [degC]"])
    assert np.array_equal(ds.time_s, raw["Time [s]"])  # steps as measured
    assert raw["SOC [-]"][0] > 1.0 and ds.soc[0] == 1.0  # a hair above 1 is clipped
    assert np.array_equal(ds.soc[1:], raw["SOC [-]"][1:])
    assert np.min(np.diff(ds.time_s)) > 0.4 and np.max(np.diff(ds.time_s)) < 1.2


def _write(tmp_path, rows: list[str]) -> Path:
    text = EXCERPT.read_text().splitlines()
    p = tmp_path / "bad.csv"
    p.write_text("\n".join([text[0], *rows]) + "\n")
    return p


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r[:2] + [r[1]] + r[3:], "time does not increase at data row 3"),
        (lambda r: r[:4] + [r[4].replace(r[4].split(",")[3], "nan")] + r[5:], "Voltage"),
        (lambda r: [r[0].replace(r[0].split(",")[9], "1.2")] + r[1:], "outside 0..1"),
    ],
)
def test_bad_measured_files_are_clear_errors(tmp_path, change, message):
    rows = EXCERPT.read_text().splitlines()[1:20]
    with pytest.raises(ValueError, match=message):
        load_csv(_write(tmp_path, change(rows)))


def test_a_file_of_neither_format_names_what_is_missing(tmp_path, capsys):
    p = tmp_path / "x.csv"
    p.write_text("Time [s],Voltage [V]\n0,4.1\n1,4.0\n")
    with pytest.raises(
        ValueError, match=r"misses current \[A\], temperature \[degC\] \(units in brackets"
    ):
        load_csv(p)
    assert main(["validate-plant", "--data", str(p), "--no-figure"]) == 2
    assert "current [A]" in capsys.readouterr().err


def test_validate_plant_reports_the_errors_it_is_asked_for(tmp_path, capsys):
    fig = tmp_path / "v.png"
    assert main(["validate-plant", "--data", str(EXCERPT), "--json", "--figure", str(fig)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["samples"] == 600 and res["level"] == "cell"
    for key in ("voltage_rmse_V", "voltage_max_V", "temperature_rmse_C", "temperature_max_C"):
        assert np.isfinite(res[key]) and res[key] >= 0
    assert res["voltage_max_V"] >= res["voltage_rmse_V"]
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_validate_plant_against_itself_is_exact():
    """A plant run written as a 'measured' cell file is reproduced by the validation."""
    from nodes.dataset import Dataset
    from nodes.plant.pack import PackModel, default_pack_params
    from nodes.plant.validate import validate_plant

    p = default_pack_params()
    rng = np.random.default_rng(0)
    n = 1500
    steps = rng.uniform(0.5, 1.1, n - 1)  # irregular, as measured
    pack_I = np.clip(np.cumsum(rng.normal(0, 3, n)), -60, 60)
    model = PackModel(p, 0.8, 25.0, 25.0)
    rows = [model.step(i, d) for i, d in zip(pack_I[1:].tolist(), steps.tolist(), strict=True)]
    # row 0 is the starting state; row k the state after current k flowed for step k
    v = np.array([np.nan] + [r.voltage_V / p.n_series for r in rows])
    v[0] = v[1]
    temp = np.array([25.0] + [r.temperature_C for r in rows])
    soc = np.array([0.8] + [r.soc for r in rows])
    cell_I = pack_I * p.cell_capacity_Ah / p.capacity_Ah
    t = np.concatenate([[0.0], np.cumsum(steps)])
    ds = Dataset("self", t, cell_I, cell_I, v, temp, soc, level="cell")
    s = validate_plant(ds, p, ambient_C=25.0)["series"]
    assert np.max(np.abs(s["model_voltage_V"][1:] - v[1:])) < 1e-9
    assert np.max(np.abs(s["model_temperature_C"][1:] - temp[1:])) < 1e-9


def test_validate_plant_on_a_dataset_uses_the_current_that_flowed(dataset_dir, capsys):
    """A generated dataset's sensor current carries an offset (0.3 A on test A, seed 0); the
    plant that made the file is driven by the true current and reproduces it."""
    path = dataset_dir / "test_a.csv"
    assert abs(np.mean(load_csv(path).current_A - load_csv(path).current_true_A)) > 0.1
    assert main(["validate-plant", "--data", str(path), "--json", "--no-figure"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["voltage_rmse_V"] < 1e-3 and abs(res["soc_end_error"]) < 1e-9, res


@pytest.mark.skipif(not SHARED.is_dir(), reason="measured LG HG2 cycles not here")
def test_every_shipped_measured_cycle_reads():
    for path in sorted(SHARED.glob("*/*.csv")):
        ds = load_csv(path)
        assert ds.level == "cell" and ds.n > 3000, path
        assert ds.soc.min() >= 0.0 and ds.soc.max() <= 1.0


def test_a_pack_model_refuses_a_cell_level_file(capsys):
    assert main(["evaluate", "--model", "layout2", "--data", str(EXCERPT)]) == 2
    err = capsys.readouterr().err
    assert "is a cell-level file and model layout2" in err and "--scale-to pack" in err
