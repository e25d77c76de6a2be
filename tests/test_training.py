"""Levenberg–Marquardt trainer, Jacobians (analytic vs torch.func), determinism, train CLI."""

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from nodes import cli  # noqa: E402
from nodes.estimator.artifact import load_model  # noqa: E402
from nodes.estimator.narx import layout_architecture  # noqa: E402
from training.closed_loop import closed_loop, make_windows  # noqa: E402
from training.lm import LMConfig, levenberg_marquardt  # noqa: E402
from training.narx_torch import (  # noqa: E402
    closed_loop_torch,
    jacobian_analytic,
    jacobian_torch,
    nguyen_widrow,
)
from training.train import Record, TrainConfig, train_narx  # noqa: E402


@pytest.mark.parametrize("layout", [1, 2])
@pytest.mark.parametrize("temperature", [False, True])
def test_analytic_jacobian_matches_torch_func(layout, temperature):
    arch = layout_architecture(layout, temperature=temperature)
    rng = np.random.default_rng(layout)
    theta = torch.from_numpy(nguyen_widrow(arch.hidden, arch.n_regressors, rng))
    z = torch.from_numpy(rng.uniform(-1.0, 1.0, (64, arch.n_regressors)))
    ja = jacobian_analytic(theta, z, arch.hidden)
    jt = jacobian_torch(theta, z, arch.hidden)
    assert ja.shape == (64, arch.n_params)
    assert torch.max(torch.abs(ja - jt)).item() < 1e-14
    assert torch.max(torch.abs(ja)).item() > 0.1


@pytest.mark.parametrize("layout", [1, 2])
def test_closed_loop_sensitivities_match_torch_func(layout):
    arch = layout_architecture(layout, temperature=True)
    rng = np.random.default_rng(7)
    theta = nguyen_widrow(arch.hidden, arch.n_regressors, rng)
    r_in = arch.n_regressors - len(arch.output_delays)
    depth = max(arch.output_delays)
    x_all = rng.uniform(-1.0, 1.0, (500, r_in))
    y_all = np.linspace(-0.8, 0.8, 500)
    win = make_windows(
        x_all, y_all, np.array([5, 120, 300]), 40, depth, np.array([0.0, 0.2, -0.3]), grace=4
    )
    y, jac = closed_loop(theta, arch, win, jacobian=True)

    def run(th):
        return closed_loop_torch(th, arch, torch.from_numpy(win.x_in), torch.from_numpy(win.y_init))

    th = torch.from_numpy(theta)
    assert np.max(np.abs(y - run(th).numpy())) < 1e-13
    jt = torch.func.jacfwd(run)(th).numpy()
    assert jt.shape == jac.shape == (3, 40, arch.n_params)
    assert np.max(np.abs(jac - jt)) < 1e-12
    # the recursion matters: late outputs depend on θ through the fed-back values
    assert np.max(np.abs(jac[:, -1])) > 1e-3
    assert win.weight[1, :4].sum() == 0 and win.weight[0, :4].sum() == 4


def _linear_problem(n=50, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 3))
    x_true = np.array([0.5, -2.0, 1.5])
    b = a @ x_true
    return a, b, x_true


def test_lm_solves_least_squares_and_follows_trainlm_mu_rule():
    a, b, x_true = _linear_problem()
    res = levenberg_marquardt(
        np.zeros(3),
        lambda x: (a @ x - b, a),
        lambda x: a @ x - b,
        None,
        LMConfig(epochs=50, progress=False),
    )
    assert res.stop_reason in ("goal", "min_grad")
    assert np.allclose(res.theta, x_true, atol=1e-7)
    # every epoch here succeeds at the first trial: μ ← μ·0.1 each time from 1e-3
    mus = [h["mu"] for h in res.history]
    assert mus[0] == pytest.approx(1e-4)
    assert mus[1] == pytest.approx(1e-5)


def test_lm_raises_mu_on_failed_steps():
    # r(x) = atan(x) from x = 2: the Gauss-Newton step overshoots to x ≈ -3.5 (worse), so μ is
    # raised ×10 until a step is accepted
    def res_jac(x):
        return np.arctan(x), np.array([[1.0 / (1.0 + x[0] ** 2)]])

    res = levenberg_marquardt(
        np.array([2.0]), res_jac, np.arctan, None, LMConfig(epochs=1, progress=False)
    )
    assert res.history[0]["mse"] < np.arctan(2.0) ** 2
    mu_tried = res.history[0]["mu"] / 0.1  # μ of the accepted trial
    assert mu_tried > 1e-3
    assert np.log10(mu_tried / 1e-3) == pytest.approx(round(np.log10(mu_tried / 1e-3)))


def test_lm_early_stop_after_six_validation_failures_returns_best():
    calls = []

    def val(x):
        calls.append(x.copy())
        return float(len(calls))  # gets worse every epoch

    def res_jac(x):  # r = x³: Gauss-Newton converges slowly (x ← 2x/3)
        return x**3, np.array([[3.0 * x[0] ** 2]])

    res = levenberg_marquardt(
        np.array([1.0]), res_jac, lambda x: x**3, val, LMConfig(progress=False)
    )
    assert res.stop_reason == "validation"
    assert res.epochs == 6
    assert np.array_equal(res.theta, np.array([1.0]))  # the best-validation (initial) θ


def test_lm_config_validates():
    with pytest.raises(ValueError, match="mu"):
        LMConfig(mu_dec=2.0)
    with pytest.raises(ValueError, match="max_fail"):
        LMConfig(max_fail=0)


def _small_record(n=4000, seed=0, soc0=0.8):
    from nodes.plant.pack import PackModel, default_pack_params

    rng = np.random.default_rng(seed)
    cur = np.clip(np.cumsum(rng.normal(0.0, 2.0, n)), -60.0, 60.0) + 10.0
    sim = PackModel(default_pack_params(), soc0).simulate(cur, 0.1)
    meas = cur + 0.2 + rng.normal(0.0, 0.05, n)
    return sim["time_s"], Record(meas, sim["voltage_V"], sim["temperature_C"], sim["soc"], cur)


@pytest.mark.timeout(100)
def test_training_is_deterministic_and_runtime_agrees(tmp_path):
    t, rec = _small_record()
    cfg = TrainConfig(
        seed=3,
        method="closed-loop",
        observer_epochs=4,
        closed_loop_epochs=2,
        window=600,
        grace_s=20.0,
        temperature_copies=1,
        progress=False,
    )
    arch = layout_architecture(2, temperature=True)
    m1 = train_narx(arch, t, rec, cfg)
    m2 = train_narx(arch, t, rec, cfg)
    assert np.array_equal(m1.W1, m2.W1) and m1.b2 == m2.b2
    assert m1.training["closed_loop"]["epochs"] >= 1
    assert m1.training["temperature_copies"] == 1
    assert m1.arch.sample_period_s == pytest.approx(0.1)
    # the numpy runtime (what the peers run) computes what the training code trained
    from nodes.estimator import run_offline
    from nodes.estimator.artifact import load_model, save_model
    from nodes.estimator.narx import NarxEstimator
    from training.train import run_closed_loop

    path = tmp_path / "m1.json"
    save_model(m1, path)
    loaded = load_model(path)
    assert np.array_equal(loaded.W1, m1.W1) and loaded.b2 == m1.b2  # artifact bit for bit
    runtime = run_offline(
        NarxEstimator(loaded), rec.current_A, rec.voltage_V, rec.temperature_C, t, float(rec.soc[0])
    )
    trained = run_closed_loop(
        m1, rec.current_A, rec.voltage_V, rec.temperature_C, float(rec.soc[0])
    )
    assert np.max(np.abs(runtime - trained)) < 1e-12
    assert np.max(np.abs(runtime - rec.soc)) < 0.2  # and it is an SOC estimate, not noise
    m3 = train_narx(arch, t, rec, TrainConfig(**{**cfg.__dict__, "seed": 4}))
    assert not np.array_equal(m1.W1, m3.W1)
    # a poor fit of the training record is retried from another start
    strict = TrainConfig(
        **{**cfg.__dict__, "accept_mape": 1e-12, "max_attempts": 2, "method": "observer"}
    )
    m4 = train_narx(arch, t, rec, strict)
    assert m4.training["attempts"] == 2
    assert 1 <= m1.training["attempts"] <= cfg.max_attempts
    # several starts: the best closed-loop fit of the training record is kept
    two = TrainConfig(**{**cfg.__dict__, "starts": 2, "max_attempts": 2, "method": "observer"})
    m5 = train_narx(arch, t, rec, two)
    fits = [f["validation_mspe"] for f in m5.training["fits"]]
    assert len(fits) == 2 and m5.training["attempts"] == 2
    assert m5.training["validation_closed_loop_mspe"] == min(fits)
    with pytest.raises(ValueError, match="max_attempts"):
        TrainConfig(starts=4, max_attempts=3)


@pytest.mark.timeout(100)
def test_train_cli_writes_a_loadable_artifact(tmp_path, capsys):
    from nodes.cli import main

    t, rec = _small_record(3000, seed=1, soc0=0.7)  # replayed chunks stay below full charge
    csv = tmp_path / "train.csv"
    cols = np.column_stack(
        [t, rec.current_A, rec.current_true_A, rec.voltage_V, rec.temperature_C, rec.soc]
    )
    np.savetxt(
        csv,
        cols,
        delimiter=",",
        comments="",
        header="time_s,current_A,current_true_A,voltage_V,temperature_C,soc",
    )
    out = tmp_path / "m.json"
    rc = main(
        [
            "train",
            "--layout",
            "1",
            "--data",
            str(csv),
            "--out",
            str(out),
            "--seed",
            "5",
            "--epochs",
            "3",
            "--loop-tau-s",
            "200",
            "--no-progress",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model = load_model(out)
    assert summary["model_id"] == model.model_id
    assert model.arch.layout == 1 and model.arch.hidden == 11
    assert model.arch.inputs == ("current_A", "voltage_V", "temperature_C")
    tr = model.training
    assert tr["config"]["seed"] == 5 and tr["data"]["samples"] == 3000
    assert len(tr["data"]["sha256"]) == 64
    assert tr["voltage_soc"]["epochs"] <= 3
    assert tr["config"]["method"] == "structured" and tr["config"]["loop_tau_s"] == 200.0
    assert tr["command"].endswith("--loop-tau-s 200")
    rc = main(
        [
            "train",
            "--layout",
            "1",
            "--data",
            str(csv),
            "--out",
            str(out),
            "--tau-s",
            "-5",
            "--method",
            "observer",
            "--no-progress",
        ]
    )
    assert rc == 2
    assert "tau_s must be > 0, got -5.0" in capsys.readouterr().err


def test_train_cli_missing_data_is_one_line_error(tmp_path, capsys):
    from nodes.cli import main

    rc = main(
        [
            "train",
            "--layout",
            "1",
            "--data",
            str(tmp_path / "nope.csv"),
            "--out",
            str(tmp_path / "m.json"),
        ]
    )
    assert rc == 2
    assert "training data not found" in capsys.readouterr().err


def test_structured_network_is_coulomb_count_plus_weighted_voltage_soc():
    from training.narx_torch import forward
    from training.train import structured_theta

    arch = layout_architecture(2, temperature=True)
    rng = np.random.default_rng(0)
    r_in = arch.n_regressors - len(arch.output_delays)
    theta_v = nguyen_widrow(arch.hidden - 1, r_in, rng)
    k, (a, b) = 0.1 / 300.0, (-3e-4, 2e-5)
    theta = structured_theta(arch, theta_v, k, (a, b), 1e-4)
    z = rng.uniform(-1.0, 1.0, (500, arch.n_regressors))
    f = forward(torch.from_numpy(theta), torch.from_numpy(z), arch.hidden).numpy()
    s = forward(torch.from_numpy(theta_v), torch.from_numpy(z[:, :r_in]), arch.hidden - 1).numpy()
    col = arch.inputs.index("current_A") * len(arch.input_delays)
    y1 = z[:, r_in + arch.output_delays.index(1)]
    expect = (1.0 - k) * y1 + a * z[:, col] + b + k * s
    assert np.max(np.abs(f - expect)) < 1e-8
    assert np.max(np.abs(f - expect)) > 0.0  # the tanh pair is not exact, just close


def test_loop_filtered_jacobian_matches_finite_differences():
    from training.train import loop_filter

    rng = np.random.default_rng(1)
    z = torch.from_numpy(rng.uniform(-1.0, 1.0, (400, 3)))
    y = np.sin(np.linspace(0.0, 3.0, 400))
    th = nguyen_widrow(4, 3, rng)
    k = 0.02

    def res(t):
        from training.narx_torch import forward

        with torch.no_grad():
            return loop_filter(forward(torch.from_numpy(t), z, 4).numpy() - y, k)

    jac = loop_filter(jacobian_analytic(torch.from_numpy(th), z, 4).numpy(), k)
    step = 1e-6 * rng.normal(size=th.size)
    assert np.allclose(res(th + step) - res(th), jac @ step, rtol=1e-4, atol=1e-12)


@pytest.mark.timeout(100)
def test_structured_training_gives_the_asked_loop_time_constant():
    from nodes.estimator.narx import loop_diagnostics

    t, rec = _small_record(6000, seed=2)
    cfg = TrainConfig(
        seed=1,
        loop_tau_s=150.0,
        voltage_epochs=20,
        filtered_epochs=5,
        replay_copies=2,
        replay_checks=1,
        replay_samples=800,
        progress=False,
    )
    arch = layout_architecture(1, temperature=True)
    m1 = train_narx(arch, t, rec, cfg)
    m2 = train_narx(arch, t, rec, cfg)
    assert np.array_equal(m1.W1, m2.W1) and m1.b2 == m2.b2
    tr = m1.training
    assert tr["coulomb"]["loop_tau_s"] == 150.0 and tr["voltage_soc"]["epochs"] >= 1
    diag = loop_diagnostics(m1, rec.current_A, rec.voltage_V, rec.temperature_C, rec.soc, 0.1)
    assert diag["loop_time_constant_s"] == pytest.approx(150.0, rel=0.01)
    # the coulomb coefficient says the capacity: Δsoc per A·s, about 1 / (25 Ah · 3600 s/h)
    a_scaled = tr["coulomb"]["a"]
    i_span = m1.x_max[0] - m1.x_min[0]
    soc_per_As = -a_scaled * (m1.y_max - m1.y_min) / i_span / 0.1
    assert soc_per_As * 3600.0 * 25.0 == pytest.approx(1.0, rel=0.02)


def test_replay_copies_are_the_pack_model_from_other_states():
    from nodes.plant.pack import PackModel, default_pack_params
    from training.augment import replay_copies

    _, rec = _small_record(6000, seed=3)
    out = replay_copies(
        rec.current_true_A,
        rec.current_A,
        3,
        np.random.default_rng(5),
        chunk_samples=2000,
        soc_range=(0.3, 0.9),
    )
    again = replay_copies(
        rec.current_true_A,
        rec.current_A,
        3,
        np.random.default_rng(5),
        chunk_samples=2000,
        soc_range=(0.3, 0.9),
    )
    assert all(np.array_equal(x[1], y[1]) for x, y in zip(out, again, strict=True))
    for cur_meas, v, temp, soc in out:
        assert cur_meas.shape == v.shape == temp.shape == soc.shape == (2000,)
        assert soc.min() >= 0.3 and soc.max() <= 0.9
        # the measured chunk belongs to the record, and the pack replays its true current
        k0 = int(np.flatnonzero(rec.current_A == cur_meas[0])[0])
        true = rec.current_true_A[k0 : k0 + 2000]
        soc0 = float(soc[0] + true[0] * 0.1 / (25.0 * 3600.0))
        sim = PackModel(default_pack_params(), soc0, float(temp[0])).simulate(true, 0.1)
        assert np.allclose(sim["soc"], soc, atol=1e-9)
        assert np.allclose(sim["voltage_V"][100:], v[100:], atol=0.05)
    assert len({round(float(o[3][0]), 6) for o in out}) == 3
    with pytest.raises(ValueError, match="too short"):
        replay_copies(rec.current_true_A[:10], rec.current_A[:10], 1, np.random.default_rng(0))


def test_recorded_command_has_every_option_that_shapes_the_model():
    import argparse

    from training.cli import TRAIN_OPTIONS, configure, train_command

    p = argparse.ArgumentParser()
    configure(p)
    argv = [
        "--layout",
        "2",
        "--data",
        "d/train.csv",
        "--out",
        "m.json",
        "--seed",
        "4",
        "--method",
        "observer",
        "--no-temperature",
        "--hidden",
        "5",
        "--epochs",
        "7",
        "--closed-loop-epochs",
        "3",
        "--starts",
        "2",
        "--augment-rc",
        "--jacobian",
        "torch",
        "--threads",
        "2",
        "--no-progress",
    ]
    for _key, flag, kind, _text in TRAIN_OPTIONS:
        argv += [flag, "3" if kind is int else "0.5"]
    cmd = train_command(p.parse_args(argv))
    # the recorded command, run again, parses to the same model-shaping options
    again = p.parse_args([*cmd.split()[2:], "--out", "x.json"])
    shaping = {
        k: v for k, v in vars(p.parse_args(argv)).items() if k not in ("out", "no_progress", "data")
    }
    assert {k: v for k, v in vars(again).items() if k in shaping} == shaping
    assert "--out" not in cmd and "--no-progress" not in cmd
    assert train_command(p.parse_args(["--layout", "1", "--out", "m.json"])) == (
        "soc-hil train --layout 1 --data train.csv --seed 0"
    )


@pytest.mark.timeout(100)
def test_train_cli_trains_a_cell_model_on_measured_files(tmp_path, capsys):
    """Two measured files (halves of the excerpt) -> a cell-level, dt-weighted artifact whose
    coulomb neuron counts with the capacity the reference was counted with."""
    from nodes.dataset import load_csv
    from nodes.estimator.artifact import load_model
    from nodes.estimator.narx import NarxEstimator
    from nodes.evaluator.offline import estimate_series
    from training.measured import reference_capacity_Ah

    excerpt = Path(__file__).parent / "data" / "lg_hg2_551_US06_excerpt.csv"
    lines = excerpt.read_text().splitlines()
    files = []
    for k, rows in enumerate((lines[1:301], lines[301:])):
        p = tmp_path / f"half{k}.csv"
        p.write_text("\n".join([lines[0], *rows]) + "\n")
        files.append(p)
    out = tmp_path / "cell.json"
    argv = ["train", "--layout", "1", "--data", *map(str, files), "--out", str(out)]
    argv += ["--synthetic", "0", "--epochs", "5", "--filtered-epochs", "2", "--no-progress"]
    assert cli.main(argv) == 0
    capsys.readouterr()
    m = load_model(out)
    assert m.level == "cell" and m.arch.current_input == "dt-weighted"
    dss = [load_csv(f) for f in files]
    assert m.trained_on["capacity_Ah"] == pytest.approx(reference_capacity_Ah(dss), abs=1e-5)
    assert 2.5 < m.trained_on["capacity_Ah"] < 2.9  # the cell's, not the nominal 3 Ah
    assert "--data half0.csv half1.csv" in m.training["command"]
    assert [f["file"] for f in m.training["data"]["files"]] == ["half0.csv", "half1.csv"]
    _, soc = estimate_series(NarxEstimator(m), dss[1])
    assert np.all(np.isfinite(soc))
    pack = tmp_path / "pack.csv"
    pack.write_text(
        "time [s],current [A],voltage [V],temperature [degC],soc [-]\n"
        "0,1,51,25,0.5\n1,1,51,25,0.4999\n"
    )
    assert (
        cli.main(["train", "--layout", "1", "--data", str(files[0]), str(pack), "--out", str(out)])
        == 2
    )
    assert "several files train only a cell-level model" in capsys.readouterr().err
