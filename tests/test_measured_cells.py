"""Measured cells in every path: formats, levels, sensor errors, irregular steps, cell models."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from codec.messages import DecodeError, Decoder, RunControl, encode
from nodes.cli import main
from nodes.dataset import (
    CELL_CAPACITY_AH,
    load_csv,
    require_reference,
    to_level,
    with_current_error,
)
from nodes.estimator import make_estimator, run_offline
from nodes.estimator.artifact import load_model, model_from_dict, model_to_dict, save_model
from nodes.estimator.narx import NarxEstimator
from nodes.estimator.peer import EstimatorService
from nodes.paths import model_file
from nodes.runtime import Pace, Pacer

pytestmark = pytest.mark.timeout(120)

EXCERPT = Path(__file__).parent / "data" / "lg_hg2_551_US06_excerpt.csv"


def _generic(tmp_path, header: str, rows: list[str], name="g.csv") -> Path:
    p = tmp_path / name
    p.write_text("\n".join([header, *rows]) + "\n")
    return p


def test_generic_csv_units_sign_level_and_time_origin(tmp_path):
    p = _generic(
        tmp_path,
        "Voltage [mV],time [ms],note,Current [mA],temperature [K],SOC [%]",
        [
            "4100,1000,a,-1500,298.15,100.4",
            "4090,2000,b,-1500,298.25,99.9",
            "4080,3500,c,0,298.35,99.5",
        ],
    )
    ds = load_csv(p, current_sign="discharge-negative")
    assert ds.level == "cell"
    assert np.allclose(ds.time_s, [0.0, 1.0, 2.5])  # from the first row, in s
    assert np.allclose(ds.current_A, [1.5, 1.5, 0.0])  # discharge now positive, in A
    assert np.allclose(ds.voltage_V, [4.1, 4.09, 4.08])
    assert np.allclose(ds.temperature_C, [25.0, 25.1, 25.2])
    assert np.allclose(ds.soc, [1.0, 0.999, 0.995])  # 100.4 % is a hair above 1: clipped
    same = load_csv(p)  # default: discharge-positive
    assert np.allclose(same.current_A, -ds.current_A)
    pack = _generic(
        tmp_path,
        "time [s],current [A],voltage [V],temperature [degC]",
        ["0,1,51.0,25", "1,1,50.9,25"],
        "p.csv",
    )
    ds = load_csv(pack)
    assert ds.level == "pack" and np.all(np.isnan(ds.soc))
    with pytest.raises(ValueError, match="has no reference SOC column"):
        require_reference(ds, "soc-hil evaluate")


@pytest.mark.parametrize(
    ("header", "rows", "message"),
    [
        ("time [s],current [A],voltage [V]", ["0,1,4", "1,1,4"], r"misses temperature \[degC\]"),
        ("time [s],current [kA],voltage [V],temperature [degC]", ["0,1,4,25"], "unit 'kA' unknown"),
        (
            "time [s],current [A],voltage [V],temperature [degC]",
            ["0,1,4,25", "1,1,4,25", "2,1,4,25", "30,1,4,25"],
            "a gap of 28 s before data row 4",
        ),
        (
            "time [s],current [A],voltage [V],temperature [degC]",
            ["0,1,4,25", "1,1,4,25", "1,1,4,25"],
            "time does not increase at data row 3",
        ),
        (
            "time [s],current [A],voltage [V],temperature [degC]",
            ["0,1,4,25", "1,nan,4,25"],
            r"non-finite current \[A\] in data row 2",
        ),
        (
            "time [s],current [A],voltage [V],temperature [degC],soc [-]",
            ["0,1,4,25,0.5", "1,1,4,25,-0.2"],
            "outside 0..1",
        ),
    ],
)
def test_bad_generic_files_are_clear_errors(tmp_path, header, rows, message):
    with pytest.raises(ValueError, match=message):
        load_csv(_generic(tmp_path, header, rows))


def test_current_sign_is_refused_for_formats_that_fix_it(capsys):
    with pytest.raises(ValueError, match="fixed by its format"):
        load_csv(EXCERPT, current_sign="discharge-positive")
    assert (
        main(
            [
                "evaluate",
                "--model",
                "coulomb",
                "--data",
                str(EXCERPT),
                "--current-sign",
                "discharge-negative",
            ]
        )
        == 2
    )
    assert "fixed by its format" in capsys.readouterr().err


def test_the_i_q_rule_moves_a_file_between_cell_and_pack():
    from nodes.plant.pack import default_pack_params

    assert default_pack_params().cell_capacity_Ah == CELL_CAPACITY_AH  # one capacity, two places
    cell = load_csv(EXCERPT)
    pack = to_level(cell, "pack")
    assert pack.level == "pack"
    assert np.allclose(pack.current_A, cell.current_A * 25.0 / CELL_CAPACITY_AH)
    assert np.allclose(pack.voltage_V, 14 * cell.voltage_V)
    assert np.array_equal(pack.soc, cell.soc) and np.array_equal(pack.time_s, cell.time_s)
    back = to_level(pack, "cell")
    assert np.allclose(back.current_A, cell.current_A) and np.allclose(
        back.voltage_V, cell.voltage_V
    )
    assert to_level(cell, "cell") is cell


def test_the_current_sensor_error_reaches_the_estimator_only():
    cell = load_csv(EXCERPT)
    bad = with_current_error(cell, 0.03, 1.01)
    assert np.allclose(bad.current_A, 1.01 * cell.current_A + 0.03)
    assert np.array_equal(bad.soc, cell.soc) and np.array_equal(bad.current_true_A, cell.current_A)
    with pytest.raises(ValueError, match="gain must be positive"):
        with_current_error(cell, 0.0, 0.0)


def test_evaluate_with_an_offset_drifts_coulomb_by_exactly_the_offset(capsys):
    def final(*extra):
        assert (
            main(["evaluate", "--model", "coulomb", "--data", str(EXCERPT), "--json", *extra]) == 0
        )
        return json.loads(capsys.readouterr().out)

    clean = final()
    assert clean["model_id"] == "coulomb:3Ah"  # a cell file: the cell's nominal capacity
    cell = load_csv(EXCERPT)
    est = make_estimator("coulomb", level="cell")
    a = run_offline(est, cell.current_A, cell.voltage_V, cell.temperature_C, cell.time_s, 1.0)
    b = run_offline(
        est, cell.current_A + 0.03, cell.voltage_V, cell.temperature_C, cell.time_s, 1.0
    )
    dt = np.diff(cell.time_s, prepend=cell.time_s[0] - np.median(np.diff(cell.time_s)))
    assert a[-1] - b[-1] == pytest.approx(0.03 * dt.sum() / (3600 * 3.0), rel=1e-9)
    # the nominal 3 Ah undercounts this cell's discharge: more discharge read (+) flatters
    # coulomb counting, less (-) makes it worse
    assert final("--current-offset-A", "-0.03")["rmse"] > clean["rmse"]
    assert final("--current-offset-A", "0.03")["rmse"] < clean["rmse"]


def test_a_model_of_the_other_level_is_an_error_unless_scaled(capsys):
    assert main(["evaluate", "--model", "layout2", "--data", str(EXCERPT)]) == 2
    err = capsys.readouterr().err
    assert "cell-level file" in err and "--scale-to pack" in err
    assert (
        main(
            [
                "evaluate",
                "--model",
                "layout2",
                "--data",
                str(EXCERPT),
                "--scale-to",
                "pack",
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["samples"] == 600


def test_ekf_at_cell_level_is_the_pack_model_scaled_back():
    pack = make_estimator("ekf")
    cell = make_estimator("ekf", level="cell")
    assert (pack.level, cell.level) == ("pack", "cell")
    p, c = pack.params, cell.params
    assert c.capacity_Ah == pytest.approx(p.cell_capacity_Ah)
    assert np.allclose(np.array(c.ocv_V[4]) * 14, p.ocv_V[4])
    assert c.r0_ohm[4] == pytest.approx(p.r0_ohm[4] * 25.0 / (14 * p.cell_capacity_Ah))
    ds = load_csv(EXCERPT)
    on_cell = run_offline(cell, ds.current_A, ds.voltage_V, ds.temperature_C, ds.time_s, 1.0)
    big = to_level(ds, "pack", p.cell_capacity_Ah)
    on_pack = run_offline(pack, big.current_A, big.voltage_V, big.temperature_C, big.time_s, 1.0)
    assert np.max(np.abs(on_cell - on_pack)) < 1e-9  # the same filter at either level


def _dt_weighted_copy(name="layout2"):
    """A shipped pack model with its current declared dt-weighted (same weights)."""
    m = load_model(model_file(name))
    arch = dataclasses.replace(m.arch, current_input="dt-weighted")
    return dataclasses.replace(
        m, arch=arch, trained_on={"level": "pack", "capacity_Ah": 25.0, "voltage_range_V": [40, 58]}
    )


def test_a_dt_weighted_network_counts_each_samples_real_step():
    from training.train import run_closed_loop

    m = _dt_weighted_copy()
    rng = np.random.default_rng(3)
    n = 400
    cur = rng.uniform(-50, 50, n)
    v = 52 + rng.normal(0, 0.3, n)
    temp = np.full(n, 25.0)
    t = np.cumsum(rng.uniform(0.05, 0.15, n))
    dt = np.diff(t, prepend=t[0] - np.median(np.diff(t)))
    live = run_offline(NarxEstimator(m), cur, v, temp, t, 0.6)
    batch = run_closed_loop(m, cur, v, temp, 0.6, dt)
    assert np.max(np.abs(live - batch)) < 1e-12
    # on a regular grid at the model's own period the weighting is the identity
    t_reg = m.arch.sample_period_s * np.arange(1, n + 1)
    plain = load_model(model_file("layout2"))
    a = run_offline(NarxEstimator(m), cur, v, temp, t_reg, 0.6)
    b = run_offline(NarxEstimator(plain), cur, v, temp, t_reg, 0.6)
    assert np.max(np.abs(a - b)) < 1e-12
    # and an irregular grid changes the answer (the network does use dt)
    assert np.max(np.abs(live - b)) > 1e-4


def test_artifact_version_2_keeps_what_it_was_trained_on(tmp_path):
    m = _dt_weighted_copy()
    d = model_to_dict(m)
    assert d["format_version"] == 2 and d["trained_on"]["level"] == "pack"
    again = model_from_dict(json.loads(json.dumps(d)))
    assert again.arch.current_input == "dt-weighted" and again.trained_on == m.trained_on
    d["trained_on"]["level"] = "cell"  # inside the checksum: an edit is caught
    with pytest.raises(ValueError, match="checksum mismatch"):
        model_from_dict(d)
    # a pack model keeps format 1 and its bytes
    shipped = model_file("layout1")
    out = save_model(load_model(shipped), tmp_path / "l1.json")
    assert out.read_bytes() == shipped.read_bytes()


def test_run_messages_carry_their_level_and_old_ones_mean_pack():
    import msgpack

    msg = RunControl(0, "start", "r1", "551_US06", 10, 1.0, 1.0, level="cell")
    dec = Decoder(RunControl)
    assert dec.decode(encode(msg)).level == "cell"
    old = msgpack.unpackb(encode(msg))
    del old["level"]
    assert dec.decode(msgpack.packb(old)).level == "pack"
    old["level"] = "module"
    with pytest.raises(DecodeError, match="bad `level`"):
        dec.decode(msgpack.packb(old))


def test_the_estimator_refuses_a_run_of_the_other_level_and_adapts_coulomb():
    from codec.messages import Measurement

    run = RunControl(0, "start", "r1", "551_US06", 10, 1.0, 1.0, level="cell")
    meas = encode(Measurement(0, 0.0, 1.0, 4.1, 25.0))
    narx = EstimatorService("layout2")
    narx.on_run("rig", encode(run))
    assert narx.on_measurement("rig", meas) is None
    assert narx.rigs["rig"].refused == 1
    coulomb = EstimatorService("coulomb")
    coulomb.on_run("rig", encode(run))
    reply = Decoder().decode(coulomb.on_measurement("rig", meas))
    assert reply.model == "coulomb:3Ah"


def test_the_pacer_honours_irregular_time_stamps():
    from nodes.runtime import StopFlag

    t = [0.0, 0.5, 1.6, 2.1]
    pacer = Pacer(t, Pace.parse("10x"))
    assert pacer._due == pytest.approx([0.0, 0.05, 0.16, 0.21])
    import time

    start = time.perf_counter()
    for k in range(len(t)):
        pacer.wait_until(k, StopFlag())
    assert time.perf_counter() - start >= 0.2
    assert Pacer(t, Pace.parse("lockstep"))._due == []


SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "lg_hg2"
RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "lg_hg2.json"


@pytest.mark.parametrize("layout", [1, 2])
def test_the_shipped_cell_models_are_cell_level_and_run_on_the_excerpt(layout):
    m = load_model(model_file(f"lg_hg2_layout{layout}"))
    assert m.level == "cell" and m.arch.current_input == "dt-weighted"
    assert "temperature_C" in m.arch.inputs and m.arch.layout == layout
    assert m.arch.hidden == (11 if layout == 1 else 6)
    ds = load_csv(EXCERPT)
    est = run_offline(
        NarxEstimator(m), ds.current_A, ds.voltage_V, ds.temperature_C, ds.time_s, 1.0
    )
    assert np.max(np.abs(est - ds.soc)) < 0.05


@pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared/data/lg_hg2")
def test_the_held_out_table_is_what_the_shipped_models_do():
    """Every NARX figure of docs/results/lg_hg2.json, recomputed from the shipped models."""
    from training.lg_hg2 import closed_loop_errors, cycle_path

    table = json.loads(RESULTS.read_text())
    rows = [r for r in table["rows"] if r["model"].startswith("lg_hg2_")]
    assert len(rows) == 6  # 3 held-out files x 2 layouts
    for r in rows:
        ds = load_csv(cycle_path(SHARED, r["file"]))
        errs = closed_loop_errors(r["model"], ds, table["offsets_A"])
        for g in table["gains"]:
            errs += closed_loop_errors(r["model"], ds, (0.0,), gain=g)
        for got, want in zip(errs, r["errors"] + r["gain_errors"], strict=True):
            assert got["rmse"] == pytest.approx(want["rmse"], rel=1e-9)
            assert got["mape"] == pytest.approx(want["mape"], rel=1e-9)


@pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared/data/lg_hg2")
def test_the_held_out_verdict_follows_from_the_figures():
    from training.lg_hg2 import verdict

    table = json.loads(RESULTS.read_text())
    assert verdict(table["rows"]) == table["verdict"]
    met = {(v["model"], v["temperature_C"]): v["met"] for v in table["verdict"]}
    assert met[("lg_hg2_layout2", 25.0)]  # the one target set the shipped models meet in full
    for v in table["verdict"]:  # and both beat the baselines everywhere
        assert v["mean_rmse"] < min(v["coulomb_mean_rmse"], v["ekf_mean_rmse"])


def test_a_cell_runs_recording_names_its_panels_for_the_cell():
    from nodes.evaluator.recorder import default_blueprint

    def titles(bp) -> list[str]:
        return [str(v.name) for v in bp.root_container.contents]

    assert "Pack current [A]" in titles(default_blueprint())
    cell = titles(default_blueprint("cell"))
    assert "Cell current [A]" in cell and "Cell voltage [V]" in cell
    assert not any(t.startswith("Pack") for t in cell)
