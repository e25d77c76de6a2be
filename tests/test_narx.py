"""NARX numpy runtime: torch agreement, artifact format, bad input, no torch import."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nodes.estimator import make_estimator, run_offline
from nodes.estimator.artifact import ArtifactError, load_model, save_model
from nodes.estimator.narx import (
    MovingAverage,
    NarxEstimator,
    NarxModel,
    input_series,
    layout_architecture,
    regressors,
    scale,
)


def _random_model(layout: int, seed: int = 0, temperature: bool = True) -> NarxModel:
    rng = np.random.default_rng(seed)
    arch = layout_architecture(layout, temperature=temperature)
    h, r = arch.hidden, arch.n_regressors
    n_s = len(arch.inputs)
    lo = np.array([-100.0, 45.0, -50.0, 46.0, 20.0][:n_s])
    hi = np.array([100.0, 58.0, 60.0, 57.0, 60.0][:n_s])
    W1 = rng.normal(0.0, 0.3, (h, r))
    W1[:, -len(arch.output_delays) :] = 0.2  # contracting loop
    return NarxModel(
        arch=arch,
        x_min=lo,
        x_max=hi,
        y_min=0.2,
        y_max=0.9,
        W1=W1,
        b1=rng.normal(0.0, 0.1, h),
        W2=rng.normal(0.0, 0.5, h),
        b2=0.1,
        training={"seed": seed},
    )


def _record(n: int = 1500, seed: int = 1):
    rng = np.random.default_rng(seed)
    t = 0.1 * np.arange(1, n + 1)
    i = np.clip(np.cumsum(rng.normal(0.0, 3.0, n)), -90.0, 90.0)
    v = 52.0 - 0.03 * i + rng.normal(0.0, 0.05, n)
    temp = 25.0 + 0.002 * np.arange(n)
    return t, i, v, temp


@pytest.mark.timeout(60)
@pytest.mark.parametrize("layout", [1, 2])
def test_numpy_runtime_matches_torch_closed_loop(layout):
    torch = pytest.importorskip("torch")
    from training.narx_torch import closed_loop_torch, flatten

    model = _random_model(layout)
    t, i, v, temp = _record()
    soc0 = 0.6
    got = run_offline(NarxEstimator(model), i, v, temp, t, soc0)
    arch = model.arch
    xs = scale(input_series(arch, i, v, temp), model.x_min, model.x_max)
    r_in = arch.n_regressors - len(arch.output_delays)
    x_in = torch.from_numpy(regressors(arch, xs, np.zeros(len(t)))[:, :r_in][None])
    ys0 = scale(soc0, model.y_min, model.y_max)
    y_init = torch.full((1, max(arch.output_delays)), ys0, dtype=torch.float64)
    theta = torch.from_numpy(flatten(model.W1, model.b1, model.W2, model.b2))
    ys = closed_loop_torch(theta, arch, x_in, y_init)[0].numpy()
    want = (ys + 1.0) * (model.y_max - model.y_min) / 2.0 + model.y_min
    assert np.max(np.abs(got - want)) < 1e-12
    assert np.std(got) > 1e-3  # the comparison is not trivially constant


def test_run_offline_is_step_by_step_bit_for_bit():
    model = _random_model(2)
    t, i, v, temp = _record(800)
    batch = run_offline(NarxEstimator(model), i, v, temp, t, 0.55)
    est = NarxEstimator(model)
    est.reset(0.55)
    dt = np.concatenate([[np.median(np.diff(t))], np.diff(t)])
    rows = zip(i.tolist(), v.tolist(), temp.tolist(), dt.tolist(), strict=True)
    steps = [est.step(a, b, c, d) for a, b, c, d in rows]
    assert np.array_equal(batch, np.array(steps))


def test_moving_average_warm_up_and_window():
    ma = MovingAverage(3)
    assert [ma.push(x) for x in (3.0, 5.0, 7.0, 9.0, 11.0)] == [3.0, 4.0, 5.0, 7.0, 9.0]
    series = input_series(layout_architecture(2), [3.0, 5.0, 7.0], [1.0, 1.0, 4.0])
    assert series[:, 2].tolist() == [3.0, 4.0, 5.0]  # mean(I) over the samples seen so far
    assert series[:, 3].tolist() == [1.0, 1.0, 2.0]


def test_artifact_round_trip_is_exact(tmp_path):
    model = _random_model(2, seed=3)
    path = save_model(model, tmp_path / "m.json")
    back = load_model(path)
    for key in ("x_min", "x_max", "W1", "b1", "W2"):
        assert np.array_equal(getattr(model, key), getattr(back, key))
    assert (back.b2, back.y_min, back.y_max) == (model.b2, model.y_min, model.y_max)
    assert back.arch == model.arch
    assert back.model_id == model.model_id and back.model_id.startswith("layout2:")
    assert back.training == {"seed": 3}
    est = make_estimator(str(path))
    assert est.name == "layout2" and est.model_id == model.model_id


def test_corrupt_or_mismatched_artifact_is_a_clear_error(tmp_path):
    path = save_model(_random_model(1), tmp_path / "m.json")
    d = json.loads(path.read_text())
    edited = json.loads(path.read_text())
    edited["weights"]["b2"] += 1e-9
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        load_model(tmp_path / "edited.json")
    wrong = dict(d, weights=dict(d["weights"], W2=d["weights"]["W2"][:-1]))
    (tmp_path / "shape.json").write_text(json.dumps(wrong))
    with pytest.raises(ArtifactError, match="W2 has shape"):
        load_model(tmp_path / "shape.json")
    (tmp_path / "trunc.json").write_text(path.read_text()[:200])
    with pytest.raises(ArtifactError, match="not valid JSON"):
        load_model(tmp_path / "trunc.json")
    (tmp_path / "fmt.json").write_text(json.dumps(dict(d, format="onnx")))
    with pytest.raises(ArtifactError, match="format is 'onnx'"):
        load_model(tmp_path / "fmt.json")
    with pytest.raises(FileNotFoundError):
        make_estimator(str(tmp_path / "missing.json"))
    with pytest.raises(ValueError, match="unknown estimator 'kalman'"):
        make_estimator("kalman")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("field", [0, 1, 2, 3])
def test_non_finite_measurement_is_rejected_and_state_kept(bad, field):
    model = _random_model(2)
    t, i, v, temp = _record(300)
    a, b = NarxEstimator(model), NarxEstimator(model)
    a.reset(0.6)
    b.reset(0.6)
    for k in range(151):
        a.step(i[k], v[k], temp[k], 0.1)
        held = b.step(i[k], v[k], temp[k], 0.1)
    args = [i[151], v[151], temp[151], 0.1]
    args[field] = bad
    assert a.step(*args) == held  # previous estimate held
    for k in range(151, 300):  # and the state was not touched
        assert a.step(i[k], v[k], temp[k], 0.1) == b.step(i[k], v[k], temp[k], 0.1)


def test_step_before_reset_and_bad_initial_soc():
    est = NarxEstimator(_random_model(1))
    with pytest.raises(RuntimeError, match="reset"):
        est.step(1.0, 50.0, 25.0, 0.1)
    for bad in (1.5, -0.1, float("nan"), "x"):
        with pytest.raises(ValueError, match="initial_soc"):
            est.reset(bad)


@pytest.mark.timeout(60)
def test_importing_the_estimator_package_does_not_import_torch():
    code = (
        "import sys, numpy as np\n"
        "import nodes.estimator, nodes.estimator.peer, nodes.estimator.narx, nodes.estimator.ekf\n"
        "from nodes.estimator import make_estimator, run_offline\n"
        "for spec in ('coulomb', 'ekf', 'layout1', 'layout2'):\n"
        "    e = make_estimator(spec); e.reset(0.5); e.step(1.0, 52.0, 25.0, 0.1)\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
