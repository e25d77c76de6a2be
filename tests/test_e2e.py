"""End to end through the command line: real subprocesses, real Zenoh on loopback, real files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from nodes.dataset import load_csv
from nodes.estimator import make_estimator, run_offline
from nodes.evaluator.recorder import read_columns, verify_rrd
from nodes.launcher import LocalRig, Peer
from tests.helpers import sigterm_after, wait_until

CLI = [sys.executable, "-m", "nodes.cli"]


@pytest.fixture
def data_dir(dataset_dir):
    return dataset_dir


def soc_hil(*args, timeout=240):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("transport", ["zenoh", "udp"])
def test_demo_runs_three_processes_and_matches_simulation(data_dir, tmp_path, transport):
    out = tmp_path / "run"
    proc = soc_hil(
        "demo",
        "--transport",
        transport,
        "--data-dir",
        str(data_dir),
        "--out",
        str(out),
        "--limit",
        "3000",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "\r" not in proc.stderr  # progress bars only on a terminal
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["runs"]
    assert len(rows) == 8
    assert {(r["layout"], r["dataset"], r["mode"]) for r in rows} == {
        (lay, ds, mode)
        for lay in ("layout1", "layout2")
        for ds in ("test_a", "test_b")
        for mode in ("sim", "hil")
    }
    resent = {(p["layout"], p["dataset"]): p["resent"] for p in summary["plant"]}
    for r in rows:
        assert r["samples"] == 3000 and 0 <= r["mape"] < 0.05
        if r["mode"] == "hil":
            assert r["transport"] == transport
            assert (r["received"], r["lost"]) == (3000, 0)
            # over UDP the resend timer's floor is 20 ms: a round trip longer than that on a
            # busy host is resent, and the estimator's cached answer is a duplicate estimate
            limit = 0 if transport == "zenoh" else resent[(r["layout"], r["dataset"])]
            assert r["duplicates"] <= limit
            assert r["identical_to_sim"] is True
    assert "Table 5" in (out / "report.md").read_text()
    ds = load_csv(data_dir / "test_a.csv")
    for lay in ("layout1", "layout2"):
        rrd = out / f"{lay}_test_a.rrd"
        ok, text = verify_rrd(rrd)
        assert ok, text
        cols = read_columns(rrd)
        # what the recording holds is, sample for sample, the reference and the estimator's
        # offline answers on the same measurements
        sim = run_offline(
            make_estimator(lay),
            ds.current_A[:3000],
            ds.voltage_V[:3000],
            ds.temperature_C[:3000],
            ds.time_s[:3000],
            float(ds.soc[0]),
        )
        for entity, expected in (
            ("soc/hil", sim),
            ("soc/sim", sim),
            ("soc/reference", ds.soc[:3000]),
            ("pack/current_A", ds.current_A[:3000]),
            ("error/hil_abs", np.abs(ds.soc[:3000] - sim)),
        ):
            seq, time_s, values = cols[entity]
            np.testing.assert_array_equal(seq, np.arange(3000))
            np.testing.assert_array_equal(values, expected, err_msg=entity)
        np.testing.assert_allclose(cols["soc/hil"][1], ds.time_s[:3000], atol=1e-9)
    assert "sim MAPE" in proc.stdout and "wall time" in proc.stdout


@pytest.mark.timeout(120)
def test_sigterm_mid_run_leaves_verified_recording_and_summary(data_dir, tmp_path):
    out = tmp_path / "run"
    rig = LocalRig("zenoh", rig="sigterm-test")
    logs = tmp_path / "logs"
    evaluator = Peer(
        "evaluator", ["--out", str(out), "--model", "coulomb", *rig.args("evaluator")], log_dir=logs
    )
    estimator = plant = None
    try:
        evaluator.wait_ready()
        estimator = Peer("estimator", ["--model", "coulomb", *rig.args("estimator")], log_dir=logs)
        estimator.wait_ready()
        plant = Peer(
            "plant",
            [
                "--data",
                str(data_dir / "test_b.csv"),
                "--pace",
                "20x",
                "--no-progress",
                *rig.args("plant"),
            ],
            log_dir=logs,
        )
        rrd = out / "coulomb_test_b.rrd"
        assert wait_until(lambda: rrd.exists() and rrd.stat().st_size > 0, 60), evaluator.tail()
        time.sleep(1.5)  # let a few batches of the run land in the file before the signal
        evaluator.proc.send_signal(signal.SIGTERM)
        assert evaluator.wait(30) == 0, evaluator.tail()
    finally:
        for p in (plant, estimator, evaluator):
            if p is not None:
                p.stop()
    ok, text = verify_rrd(rrd)
    assert ok, text
    summary = json.loads((out / "summary.json").read_text())
    hil = next(r for r in summary["runs"] if r["mode"] == "hil")
    assert 0 < hil["received"] < 18000 and hil["samples"] == hil["received"]
    assert read_columns(rrd)["soc/hil"][0].size == hil["received"]


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "args, needle",
    [
        (["plant", "--cycle", "udds", "--pace", "fast"], "--pace: 'fast'"),
        (["plant", "--data", "/nonexistent.csv"], "/nonexistent.csv"),
        (["estimator", "--model", "nosuchmodel"], "nosuchmodel"),
        (["estimator", "--model", "coulomb", "--rig", "a/b"], "a/b"),
        (["demo", "--transport", "udp", "--pace=-3x"], "-3x"),
    ],
)
def test_bad_arguments_give_one_line_errors(args, needle):
    proc = soc_hil(*args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]  # the error is the last line, after any usage
    assert last.startswith(f"soc-hil {args[0]}: error: ") and needle in last, proc.stderr


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("transport", "run_pace"), [("zenoh", "lockstep"), ("udp", "20x")])
def test_demo_runs_a_measured_cell_file_at_cell_level(tmp_path, transport, run_pace):
    """The measured excerpt through three processes with the shipped cell model: lockstep and
    paced at the file's own (irregular) time stamps; HIL equals the simulation."""
    excerpt_dir = Path(__file__).parent / "data"
    out = tmp_path / "run"
    args = ["demo", "--transport", transport, "--pace", run_pace, "--data-dir", str(excerpt_dir)]
    args += ["--datasets", "lg_hg2_551_US06", "--layouts", "lg_hg2_layout2", "coulomb"]
    args += ["--out", str(out), "--current-offset-A", "0.03"]
    if run_pace != "lockstep":
        args += ["--limit", "120"]  # ~120 s of the file at 20x: 6 s
    t0 = time.perf_counter()
    proc = soc_hil(*args)
    wall_s = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((out / "summary.json").read_text())["runs"]
    n = 600 if run_pace == "lockstep" else 120
    assert {(r["layout"], r["mode"]) for r in rows} == {
        (m, mode) for m in ("layout2-cell", "coulomb") for mode in ("sim", "hil")
    }
    for r in rows:
        assert r["level"] == "cell" and r["dataset"] == "lg_hg2_551_US06_excerpt"
        assert r["samples"] == n
        if r["mode"] == "hil":
            assert (r["received"], r["lost"]) == (n, 0)
            assert r["identical_to_sim"] is True
    if run_pace != "lockstep":
        # paced at the time stamps: 120 samples span ~119 s of the file, 6 s at 20x per run
        ds = load_csv(excerpt_dir / "lg_hg2_551_US06_excerpt.csv")
        assert wall_s > 2 * (ds.time_s[n - 1] - ds.time_s[0]) / 20
    # the estimator saw the offset: the coulomb HIL row drifts from the clean simulation
    ds = load_csv(excerpt_dir / "lg_hg2_551_US06_excerpt.csv").head(n)
    clean = run_offline(
        make_estimator("coulomb", level="cell"),
        ds.current_A,
        ds.voltage_V,
        ds.temperature_C,
        ds.time_s,
        1.0,
    )
    seq, _t, hil = read_columns(out / "coulomb_lg_hg2_551_US06_excerpt.rrd")["soc/hil"]
    assert np.all(hil[1:] < clean[seq[1:]])  # +30 mA: more discharge read than flowed


def test_demo_refuses_a_model_of_the_other_level_before_starting(tmp_path):
    proc = soc_hil(
        "demo",
        "--data-dir",
        str(Path(__file__).parent / "data"),
        "--datasets",
        "lg_hg2_551_US06",
        "--layouts",
        "layout2",
        "--out",
        str(tmp_path / "run"),
        timeout=60,
    )
    assert proc.returncode == 2
    assert "cell-level file" in proc.stderr and "--scale-to pack" in proc.stderr
    assert not (tmp_path / "run").exists()


def test_demo_generates_no_datasets_among_other_files(tmp_path):
    measured = tmp_path / "measured"
    measured.mkdir()
    excerpt = Path(__file__).parent / "data" / "lg_hg2_551_US06_excerpt.csv"
    (measured / excerpt.name).write_bytes(excerpt.read_bytes())
    proc = soc_hil(
        "demo", "--data-dir", str(measured), "--datasets", "lg_hg2_551_US06", "test_a",
        "--layouts", "coulomb", "--out", str(tmp_path / "run"), timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "'test_a' not found in" in proc.stderr and "soc-hil datasets --out DIR" in proc.stderr
    assert sorted(p.name for p in measured.iterdir()) == [excerpt.name]  # nothing written


@pytest.mark.timeout(180)
def test_demo_runs_a_layout_given_as_an_artifact_path(data_dir, tmp_path):
    from nodes.paths import model_file

    artifact = tmp_path / "models" / "my_layout.json"
    artifact.parent.mkdir()
    artifact.write_bytes(model_file("layout2").read_bytes())
    out = tmp_path / "run"
    proc = soc_hil(
        "demo", "--data-dir", str(data_dir), "--datasets", "test_a", "--layouts",
        str(artifact), "--limit", "300", "--out", str(out), "--no-report", timeout=150,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    hil = [r for r in json.loads((out / "summary.json").read_text())["runs"] if r["mode"] == "hil"]
    assert len(hil) == 1 and hil[0]["received"] == 300 and hil[0]["identical_to_sim"]
    assert (out / "logs" / "plant-my_layout-test_a.json").is_file()


@pytest.mark.timeout(180)
def test_sigterm_to_the_demo_stops_its_peers_and_completes_the_summary(data_dir, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*CLI, "demo", "--data-dir", str(data_dir), "--pace", "20x", "--limit", "1500",
         "--layouts", "coulomb", "--datasets", "test_a", "test_b", "--out", str(out),
         "--no-report"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        assert wait_until(lambda: (out / "coulomb_test_a.rrd").exists(), 90)
        time.sleep(1.0)
        ps = ["pgrep", "-P", str(proc.pid)]
        children = subprocess.run(ps, capture_output=True, text=True).stdout.split()
        assert len(children) >= 2, children  # the evaluator, the estimator, a plant
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err.strip().splitlines()[-1], err
    summary = json.loads((out / "summary.json").read_text())
    assert {"run", "pace", "transport", "models", "datasets", "plant"} <= set(summary)
    # the run in progress: its plant's count, and its rows scored on what was sent
    [stopped] = [p for p in summary["plant"] if p.get("stopped")]
    assert stopped["dataset"] == "test_a" and 0 < stopped["sent"] < 1500, stopped
    hil = [r for r in summary["runs"] if r["mode"] == "hil" and r["run_id"] == stopped["run_id"]]
    assert len(hil) == 1 and hil[0]["aborted"] is True, hil
    assert hil[0]["abort_reason"] == f"its plant stopped after {stopped['sent']} of 1500 samples"
    assert hil[0]["received"] + hil[0]["lost"] == stopped["sent"], hil
    from nodes.evaluator.report import write_report

    report = write_report(out).read_text()
    assert "did not complete**: its plant stopped after" in report and "(stopped)" in report
    alive = [c for c in children if Path(f"/proc/{c}").exists()]
    assert alive == [], alive  # its peers were stopped, none left behind


@pytest.mark.timeout(60)
def test_a_plant_waiting_for_its_peers_stops_on_sigterm(tmp_path):
    from nodes.transport import free_udp_port_base

    plant = subprocess.Popen(
        [*CLI, "plant", "--cycle", "us06", "--transport", "udp", "--udp-port-base",
         str(free_udp_port_base()), "--wait-s", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    err, took_s = sigterm_after(plant, 3.0)
    assert took_s < 5.0
    assert plant.returncode == 130, err
    assert "stopped before the run started" in err and "nobody subscribed" not in err, err


@pytest.mark.timeout(90)
def test_a_lockstep_plant_stops_when_the_estimator_refuses_its_run(tmp_path):
    """A cell model refuses a pack run: the plant does not try every sample for ~17 s."""
    from nodes.transport import free_udp_port_base

    excerpt = Path(__file__).parent / "data" / "lg_hg2_551_US06_excerpt.csv"
    udp = ["--transport", "udp", "--udp-port-base", str(free_udp_port_base())]
    estimator = Peer(
        "estimator", ["--model", "lg_hg2_layout2", "--no-state", *udp], log_dir=tmp_path
    )
    try:
        estimator.wait_ready()
        t0 = time.monotonic()
        plant = subprocess.run(
            [*CLI, "plant", "--data", str(excerpt), "--scale-to", "pack", "--pace", "lockstep",
             "--without-evaluator", "--retries", "2", "--no-progress", *udp],
            capture_output=True, text=True, timeout=60, cwd=tmp_path,
        )  # fmt: skip
    finally:
        estimator.stop()
    assert plant.returncode == 2, plant.stderr
    assert "no estimate for any of the run's first 2 samples" in plant.stderr
    assert "refuses the run" in plant.stderr and "Traceback" not in plant.stderr
    assert time.monotonic() - t0 < 30


@pytest.mark.timeout(90)
def test_a_lockstep_plant_gives_up_when_its_estimator_is_gone(data_dir, tmp_path):
    from nodes.transport import free_udp_port_base

    udp = ["--transport", "udp", "--udp-port-base", str(free_udp_port_base())]
    verbose = [*CLI, "-v", "estimator"]  # logs the run's start
    args = ["--model", "coulomb", "--no-state", *udp]
    estimator = Peer("estimator", args, log_dir=tmp_path, program=verbose)
    plant = None
    try:
        estimator.wait_ready()
        plant = subprocess.Popen(
            [*CLI, "plant", "--data", str(data_dir / "test_a.csv"), "--pace", "lockstep",
             "--without-evaluator", "--wait-s", "3", "--no-progress", *udp],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        )  # fmt: skip
        assert wait_until(lambda: "started" in estimator.log_path.read_text(), 30)
        time.sleep(0.2)  # mid-run: 18,000 samples take over a second in lockstep
        estimator.stop()
        t0 = time.monotonic()
        _, err = plant.communicate(timeout=60)
    finally:
        estimator.stop()
        if plant is not None and plant.poll() is None:
            plant.kill()
    assert plant.returncode == 2, err
    assert "no estimate for 3 s (--wait-s)" in err and "is gone" in err, err
    assert time.monotonic() - t0 < 20
