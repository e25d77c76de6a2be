"""Shipped NARX models on the default-seed datasets; the evaluate command."""

import json
from pathlib import Path

import numpy as np
import pytest

from nodes import paths
from nodes.estimator import make_estimator, run_offline
from nodes.metrics import recovery_time_s, soc_metrics


def _run(spec, ds, soc0=None):
    est = make_estimator(spec)
    s0 = float(ds.soc[0]) if soc0 is None else soc0
    return run_offline(est, ds.current_A, ds.voltage_V, ds.temperature_C, ds.time_s, s0)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("layout", ["layout1", "layout2"])
@pytest.mark.parametrize("name", ["test_a", "test_b"])
def test_shipped_models_are_accurate_closed_loop(datasets, layout, name):
    ds = datasets[name]
    m = soc_metrics(ds.soc, _run(layout, ds))
    # targets: MAPE <= 1 %, MSPE <= 1e-5 (README table has the measured figures)
    assert m["mape"] <= 0.01, m
    assert m["mspe"] <= 1e-5, m


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", ["test_a", "test_b"])
@pytest.mark.parametrize("offset", [0.1, -0.1])
def test_layout2_recovers_from_a_wrong_start(datasets, name, offset):
    ds = datasets[name]
    est = _run("layout2", ds, float(ds.soc[0]) + offset)
    rec = recovery_time_s(ds.time_s, ds.soc, est, 0.02)
    assert rec < 900.0
    assert abs(est[0] - ds.soc[0]) > 0.09  # it did start wrong


def test_shipped_artifacts_are_what_the_training_code_computes(datasets):
    torch = pytest.importorskip("torch")  # noqa: F841
    from nodes.estimator.artifact import load_model
    from training.train import run_closed_loop

    ds = datasets["test_b"]
    for layout in (1, 2):
        model = load_model(paths.model_file(f"layout{layout}"))
        assert model.arch.layout == layout
        assert model.arch.hidden == (11 if layout == 1 else 6)
        assert model.training["data"]["samples"] == 75320
        fast = run_closed_loop(model, ds.current_A, ds.voltage_V, ds.temperature_C, ds.soc[0])
        assert np.max(np.abs(fast - _run(f"layout{layout}", ds))) < 1e-12


def test_estimators_do_not_share_state():
    a, b = make_estimator("layout2"), make_estimator("layout2")
    a.reset(0.5)
    b.reset(0.8)
    ya = a.step(10.0, 52.0, 25.0, 0.1)
    yb = b.step(10.0, 52.0, 25.0, 0.1)
    assert abs(ya - yb) > 0.1
    assert a.model_id == b.model_id and a.model_id.startswith("layout2:")


@pytest.mark.timeout(60)
def test_evaluate_json_is_strict_json_on_the_shortest_file(tmp_path, capsys):
    """Two rows (the least a file may have) are shorter than a network's delays: the loop
    diagnostics are null, never NaN/Infinity, and nothing warns."""
    import warnings

    from nodes.cli import main

    excerpt = Path(__file__).parent / "data" / "lg_hg2_551_US06_excerpt.csv"
    two = tmp_path / "two.csv"
    two.write_text("".join(excerpt.read_text().splitlines(keepends=True)[:3]))
    argv = ["evaluate", "--model", "lg_hg2_layout2", "--data", str(two)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main([*argv, "--json"]) == 0
        out = capsys.readouterr().out

        def strict(name: str):
            raise ValueError(f"not JSON: {name}")

        res = json.loads(out, parse_constant=strict)
        assert res["samples"] == 2
        assert res["loop_time_constant_s"] is None and res["loop_settling_offset"] is None
        assert main(argv) == 0
    assert "time constant n/a, settles at n/a" in capsys.readouterr().out


@pytest.mark.timeout(60)
def test_evaluate_command_json(datasets, dataset_dir, capsys):
    from nodes.cli import main

    path = dataset_dir / "test_b.csv"
    assert main(["evaluate", "--model", "coulomb", "--data", str(path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"mspe", "mape", "rmse", "mae", "samples"} <= set(res)
    assert res["samples"] == datasets["test_b"].n
    assert 0.0 < res["mape"] < 0.01
    assert (
        main(["evaluate", "--model", "layout1", "--data", str(path), "--initial-soc", "0.7"]) == 0
    )
    text = capsys.readouterr().out
    assert "MAPE" in text and "recovery" in text
    assert main(["evaluate", "--model", "nope.json", "--data", str(path)]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["evaluate", "--model", "ekf", "--data", str(path), "--initial-soc", "1.5"]) == 2
    assert "argument --initial-soc: '1.5' must be in 0..1" in capsys.readouterr().err


@pytest.mark.timeout(120)
@pytest.mark.parametrize("layout", ["layout1", "layout2"])
def test_loop_diagnostics_predict_the_closed_loop(datasets, layout):
    from nodes.estimator.narx import loop_diagnostics

    ds = datasets["test_b"]
    model = make_estimator(layout).model
    diag = loop_diagnostics(
        model, ds.current_A, ds.voltage_V, ds.temperature_C, ds.soc, ds.sample_period_s
    )
    tau = diag["loop_time_constant_s"]
    assert 50.0 < tau < 5000.0
    # A small fed-back error decays as exp(-t/τ): compare two closed-loop runs 0.01 apart.
    gap = _run(layout, ds, float(ds.soc[0]) + 0.01) - _run(layout, ds)
    k = int(round(tau / ds.sample_period_s))
    assert gap[k] / gap[0] == pytest.approx(np.exp(-1.0), abs=0.05)
    # Over 1800 s (several τ) the error from the true start nears the settling offset.
    err = _run(layout, ds) - ds.soc
    assert abs(np.mean(err[-3000:]) - diag["loop_settling_offset"]) < 0.002


@pytest.mark.timeout(120)
@pytest.mark.parametrize("spec", ["coulomb", "ekf", "layout1", "layout2", "lg_hg2_layout2"])
def test_rehearse_returns_the_next_step_and_changes_nothing(datasets, spec):
    """Rehearsals between the steps (over more than one 500-sample moving-average wrap) leave
    every estimate bit for bit as without them."""
    ds = datasets["test_a"]
    n = 1300
    cell = spec.startswith("lg_hg2")  # a cell model: the pack's 14s11p scaled to one cell
    i_scale, v_scale = (1 / 11, 1 / 14) if cell else (1.0, 1.0)
    rows = list(
        zip(
            (ds.current_A[:n] * i_scale).tolist(),
            (ds.voltage_V[:n] * v_scale).tolist(),
            ds.temperature_C[:n].tolist(),
            strict=True,
        )
    )
    plain, rehearsed = make_estimator(spec), make_estimator(spec)
    plain.reset(0.7)
    rehearsed.reset(0.7)
    for k, (i, v, t) in enumerate(rows):
        if k % 3 == 0:  # also a rehearsal of other values: it must leave no trace either
            rehearsed.rehearse(-i, v + 0.1, t, 0.1)
        preview = rehearsed.rehearse(i, v, t, 0.1)
        got, want = rehearsed.step(i, v, t, 0.1), plain.step(i, v, t, 0.1)
        assert preview == got == want, (k, preview, got, want)
    # a rejected sample is rehearsed as rejected: the previous estimate
    assert rehearsed.rehearse(float("nan"), 50.0, 25.0, 0.1) == want


@pytest.mark.parametrize("spec", ["coulomb", "ekf", "layout2"])
def test_rehearse_before_reset_is_an_error(spec):
    est = make_estimator(spec)
    with pytest.raises(RuntimeError, match="reset"):
        est.rehearse(1.0, 50.0, 25.0, 0.1)


def test_input_coverage_names_what_lies_outside_the_training_ranges():
    from nodes.estimator.narx import input_coverage

    model = make_estimator("layout2").model
    j = model.arch.inputs.index("voltage_V")
    lo, hi = float(model.x_min[j]), float(model.x_max[j])
    n = 1000
    current, temp, dt = np.full(n, 10.0), np.full(n, 25.0), np.full(n, 0.1)
    inside = np.full(n, 0.5 * (lo + hi))
    assert input_coverage(model, current, inside, temp, dt) == []
    low = inside.copy()
    low[:200] = lo - 0.2 * (hi - lo)  # a fifth of the run far below what it was trained on
    [line] = [x for x in input_coverage(model, current, low, temp, dt) if x.startswith("voltage_V")]
    assert "20.0 % of the samples outside the trained" in line
    edge = inside.copy()
    edge[:200] = lo - 0.04 * (hi - lo)  # within the margin
    assert not any(
        x.startswith("voltage_V:") for x in input_coverage(model, current, edge, temp, dt)
    )
    # the delays and 500-sample means count samples: a record at another rate is named
    [line] = input_coverage(model, current, inside, temp, np.full(n, 1.0))
    assert line.startswith("sample period: its median step is 1 s, the network was trained at")
    assert input_coverage(model, current, inside, temp, np.full(n, 0.11)) == []  # jitter
