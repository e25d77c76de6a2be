"""`soc-hil export` and the evaluator's --mf4: MDF4, CSV and Parquet read back with stock readers
(asammdf, csv, pyarrow) equal the rerun recording sample for sample, with units and metadata."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from nodes.cli import main
from nodes.evaluator.export import recording_table
from nodes.evaluator.recorder import SERIES, RunRecorder, read_columns, read_properties, rrd_path
from nodes.evaluator.summary import SummaryRow, write_summary
from nodes.launcher import LocalRig, Peer
from tests.helpers import wait_until

asammdf = pytest.importorskip("asammdf")
pq = pytest.importorskip("pyarrow.parquet")

CLI = [sys.executable, "-m", "nodes.cli"]

#: rerun entity -> (channel name, unit): the documented names (docs/recordings.md)
CHANNELS = {
    "soc/reference": ("soc_reference", "-"),
    "soc/sim": ("soc_sim", "-"),
    "soc/hil": ("soc_hil", "-"),
    "error/sim_abs": ("error_sim_abs", "-"),
    "error/hil_abs": ("error_hil_abs", "-"),
    "error/sim_abs_pct": ("error_sim_abs_pct", "%"),
    "error/hil_abs_pct": ("error_hil_abs_pct", "%"),
    "pack/current_A": ("pack_current_A", "A"),
    "pack/current_ma_A": ("pack_current_ma_A", "A"),
    "pack/voltage_V": ("pack_voltage_V", "V"),
    "pack/voltage_ma_V": ("pack_voltage_ma_V", "V"),
    "cell/temperature_C": ("cell_temperature_C", "degC"),
    "hil/latency_ms": ("hil_latency_ms", "ms"),
}
NAMES = ["time_s", "seq", *(name for name, _ in CHANNELS.values())]
INFO = {"run": "20260101-120000", "git_commit": "abc1234", "pace": "lockstep"}


def soc_hil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, env=env)


def _record(run_dir: Path, n: int = 1500) -> Path:
    """A cell-level recording with lost HIL estimates (NaN), a lost reference (seq 1000), a
    sample only the simulation has (seq 900) and a simulation ending 10 samples early."""
    rng = np.random.default_rng(0)
    seq = np.arange(n, dtype=np.int64)
    keep = seq != 900
    ref = np.linspace(0.8, 0.5, n)
    hil = ref + rng.normal(0.0, 0.01, n)
    hil[[7, 500, 501, n - 1]] = np.nan
    lat = np.where(np.isnan(hil), np.nan, rng.uniform(0.05, 0.3, n))
    ref_logged = ref.copy()
    ref_logged[1000] = np.nan
    path = rrd_path(run_dir, "layout2", "test_a")
    with RunRecorder(path, layout="layout2", dataset="test_a", ma_window=50, level="cell") as rec:
        for lo, hi in ((0, 1), (1, 700), (700, n)):
            m = keep[lo:hi]
            rec.log_batch(
                seq=seq[lo:hi][m],
                time_s=seq[lo:hi][m] * 0.1,
                soc_ref=ref_logged[lo:hi][m],
                current_A=rng.normal(0.5, 2.0, hi - lo)[m],
                voltage_V=3.7 + rng.normal(0.0, 0.05, hi - lo)[m],
                temperature_C=25.0 + rng.normal(0.0, 0.1, hi - lo)[m],
                soc_hil=hil[lo:hi][m],
                latency_ms=lat[lo:hi][m],
            )
        sim_seq = seq[: n - 10]
        rec.log_sim(seq=sim_seq, time_s=sim_seq * 0.1, soc_sim=ref[: n - 10] + 0.002)
    rows = [
        SummaryRow("layout2", "test_a", "sim", mape=0.0021, samples=n - 10, level="cell"),
        SummaryRow(
            "layout2",
            "test_a",
            "hil",
            transport="zenoh",
            mape=0.031,
            run_id="run-7",
            model="layout2-cell:0123abcd",
            received=n - 5,
            lost=4,
            level="cell",
        ),
        SummaryRow("layout1", "test_b", "hil", mape=0.5, run_id="other"),
    ]
    write_summary(run_dir, rows, INFO)
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return _record(tmp_path_factory.mktemp("run"))


def _expected(rrd: Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(seq grid, time_s, channel -> values on the grid, NaN where absent) of a recording."""
    cols = read_columns(rrd)
    grid = np.unique(np.concatenate([c[0] for c in cols.values()]))
    t = np.full(grid.size, np.nan)
    values = {}
    for entity, (name, _unit) in CHANNELS.items():
        v = np.full(grid.size, np.nan)
        if entity in cols:
            seq, ts, x = cols[entity]
            idx = np.searchsorted(grid, seq)
            assert np.array_equal(grid[idx], seq)
            v[idx] = x
            t[idx] = ts
        values[name] = v
    assert not np.isnan(t).any()
    return grid, t, values


def _check_meta(meta: dict, level: str = "cell") -> None:
    assert (meta["layout"], meta["dataset"], meta["level"]) == ("layout2", "test_a", level)
    assert meta["ma_window"] == 50 and meta["source"] == "layout2_test_a.rrd"
    assert meta["hil"]["mape"] == 0.031 and meta["hil"]["run_id"] == "run-7"
    assert meta["hil"]["transport"] == "zenoh" and meta["hil"]["model"].startswith("layout2")
    assert meta["sim"]["mape"] == 0.0021
    assert meta["run"] == INFO
    assert meta["recording_start_utc"].endswith("+00:00")
    assert [c["name"] for c in meta["channels"]] == NAMES
    units = {c["name"]: c["unit"] for c in meta["channels"]}
    assert units == {"time_s": "s", "seq": "", **dict(CHANNELS.values())}


def assert_mf4_matches(mf4: Path, rrd: Path) -> None:
    """The MDF4 file read with stock asammdf holds the recording, sample for sample."""
    grid, t, values = _expected(rrd)
    cols = read_columns(rrd)
    with asammdf.MDF(mf4) as mdf:
        assert mdf.version.startswith("4.")
        master = mdf.get("time_s")
        assert master.unit == "s"
        np.testing.assert_array_equal(master.samples, t)
        seq = mdf.get("seq")
        assert seq.samples.dtype == np.int64
        np.testing.assert_array_equal(seq.samples, grid)
        np.testing.assert_array_equal(seq.timestamps, t)
        for entity, (name, unit) in CHANNELS.items():
            full = mdf.get(name, ignore_invalidation_bits=True)
            assert full.unit == unit, name
            assert f"/{entity}" in full.comment, name
            np.testing.assert_array_equal(full.timestamps, t, err_msg=name)
            np.testing.assert_array_equal(full.samples, values[name], err_msg=name)
            inv = full.invalidation_bits
            inv = np.zeros(grid.size, bool) if inv is None else np.asarray(inv, dtype=bool)
            np.testing.assert_array_equal(inv, np.isnan(values[name]), err_msg=name)
            # the default read drops invalid samples: exactly what the recording holds
            valid = mdf.get(name)
            _seq, ts, x = cols.get(entity, (np.empty(0), np.empty(0), np.empty(0)))
            np.testing.assert_array_equal(valid.timestamps, ts, err_msg=name)
            np.testing.assert_array_equal(valid.samples, x, err_msg=name)


@pytest.mark.timeout(60)
def test_mf4_reads_back_sample_for_sample_with_units_and_metadata(recording, capsys) -> None:
    assert main(["export", str(recording.parent), "--format", "mf4"]) == 0
    mf4 = recording.with_suffix(".mf4")
    assert capsys.readouterr().out.split() == [str(mf4)]
    assert_mf4_matches(mf4, recording)
    _grid, _t, values = _expected(recording)
    assert np.isnan(values["soc_hil"]).sum() == 5 and np.isnan(values["soc_reference"]).sum() == 2
    with asammdf.MDF(mf4) as mdf:
        assert mdf.header.project == "soc-hil" and mdf.header.subject == "layout2 test_a"
        # the recording's start, not the export's: every export of it says the same
        start_ns = read_properties(recording)["start_time_ns"]
        assert abs(mdf.header.start_time.timestamp() - start_ns / 1e9) < 1e-5
        root = ET.fromstring(mdf.header.comment)
        trees = {
            tree.get("name"): {e.get("name"): e.text for e in tree.iter("e")}
            for tree in root.iter("tree")
        }
        assert trees["recording"]["layout"] == "layout2"
        assert trees["recording"]["level"] == "cell" and trees["recording"]["ma_window"] == "50"
        assert trees["hil"]["run_id"] == "run-7" and trees["hil"]["mape"] == "0.031"
        assert trees["sim"]["mape"] == "0.0021" and trees["run"]["git_commit"] == "abc1234"
        data, name, _md5 = mdf.extract_attachment(0)
        assert Path(name).name == "soc_hil.json"
        _check_meta(json.loads(bytes(data)))
    assert not list(recording.parent.glob(".*tmp*"))  # the temporary file was renamed


@pytest.mark.timeout(60)
def test_csv_and_sidecar_read_back(recording, tmp_path, capsys) -> None:
    out = tmp_path / "csv"
    assert main(["export", str(recording.parent), "--format", "csv", "--out", str(out)]) == 0
    path, sidecar = out / "layout2_test_a.csv", out / "layout2_test_a.csv.json"
    assert capsys.readouterr().out.split() == [str(path), str(sidecar)]
    grid, t, values = _expected(recording)
    with path.open(newline="") as f:
        reader = csv.reader(f)
        assert next(reader) == NAMES
        rows = list(reader)
    got = {name: [row[i] for row in rows] for i, name in enumerate(NAMES)}
    assert got["seq"] == [str(s) for s in grid]
    np.testing.assert_array_equal(np.array(got["time_s"], dtype=float), t)
    for name, expected in values.items():
        np.testing.assert_array_equal(np.array(got[name], dtype=float), expected, err_msg=name)
        assert all(s != "NaN" or np.isnan(e) for s, e in zip(got[name], expected, strict=True))
    _check_meta(json.loads(sidecar.read_text()))
    assert not (recording.parent / "layout2_test_a.csv").exists()


@pytest.mark.timeout(60)
def test_parquet_reads_back_with_field_units_and_schema_metadata(recording, tmp_path) -> None:
    out = tmp_path / "pq"
    assert main(["export", str(recording.parent), "--format", "parquet", "--out", str(out)]) == 0
    table = pq.read_table(out / "layout2_test_a.parquet")
    assert table.column_names == NAMES
    grid, t, values = _expected(recording)
    np.testing.assert_array_equal(table.column("seq").to_numpy(), grid)
    np.testing.assert_array_equal(table.column("time_s").to_numpy(), t)
    for entity, (name, unit) in CHANNELS.items():
        np.testing.assert_array_equal(table.column(name).to_numpy(), values[name], err_msg=name)
        field_meta = table.schema.field(name).metadata
        assert field_meta[b"unit"].decode() == unit and field_meta[b"entity"].decode() == entity
    _check_meta(json.loads(table.schema.metadata[b"soc_hil"]))


@pytest.mark.timeout(30)
def test_table_is_the_union_of_seq_numbers() -> None:
    cols = {
        "soc/reference": (
            np.array([0, 1, 3]),
            np.array([0.0, 0.1, 0.3]),
            np.array([0.9, 0.8, 0.7]),
        ),
        "soc/hil": (np.array([1, 4]), np.array([0.1, 0.4]), np.array([0.81, 0.6])),
        "extra/thing": (np.array([2]), np.array([0.2]), np.array([5.0])),
    }
    table = recording_table(cols)
    assert [c.name for c in table.channels] == [*NAMES, "extra_thing"]
    np.testing.assert_array_equal(table.columns["seq"], [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(table.columns["time_s"], [0.0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(table.columns["soc_hil"], [np.nan, 0.81, np.nan, np.nan, 0.6])
    assert np.isnan(table.columns["pack_current_A"]).all()
    cols["soc/hil"] = (np.array([1]), np.array([0.15]), np.array([0.8]))
    with pytest.raises(ValueError, match="seq 1"):
        recording_table(cols)
    empty = recording_table({})
    assert len(empty) == 0 and list(empty.columns) == NAMES


@pytest.mark.timeout(60)
def test_an_empty_recording_exports_to_every_format(tmp_path, capsys) -> None:
    RunRecorder(tmp_path / "coulomb_test_b.rrd", layout="coulomb", dataset="test_b").close()
    for fmt in ("mf4", "csv", "parquet"):
        assert main(["export", str(tmp_path), "--format", fmt]) == 0
    with asammdf.MDF(tmp_path / "coulomb_test_b.mf4") as mdf:
        assert mdf.get("soc_hil", ignore_invalidation_bits=True).samples.size == 0
    assert (tmp_path / "coulomb_test_b.csv").read_text().splitlines() == [",".join(NAMES)]
    assert pq.read_table(tmp_path / "coulomb_test_b.parquet").num_rows == 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "case, needle",
    [
        ("missing", "nosuchrun"),
        ("empty", "no .rrd recordings"),
        ("file", "not a run folder"),
        ("damaged", "bad_rrd.rrd: Failed to read"),
        ("format", "'xls'"),
        ("evaluator", "--no-record"),
        ("demo", "--no-record"),
    ],
)
def test_bad_input_gives_a_one_line_error(case, needle, tmp_path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "plain.txt").write_text("x")
    (tmp_path / "damaged").mkdir()
    (tmp_path / "damaged" / "bad_rrd.rrd").write_bytes(b"not a recording")
    args = {
        "missing": ["export", str(tmp_path / "nosuchrun"), "--format", "mf4"],
        "empty": ["export", str(tmp_path / "empty"), "--format", "csv"],
        "file": ["export", str(tmp_path / "plain.txt"), "--format", "csv"],
        "damaged": ["export", str(tmp_path / "damaged"), "--format", "parquet"],
        "format": ["export", str(tmp_path / "empty"), "--format", "xls"],
        "evaluator": ["evaluator", "--mf4", "--no-record", "--out", str(tmp_path / "r")],
        "demo": ["demo", "--mf4", "--no-record", "--out", str(tmp_path / "r")],
    }[case]
    proc = soc_hil(*args, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"soc-hil {args[0]}: error: ") and needle in last, proc.stderr
    if case in ("evaluator", "demo"):
        assert not (tmp_path / "r").exists()


@pytest.mark.timeout(60)
def test_export_into_another_folder_never_replaces_a_file_unasked(recording, tmp_path) -> None:
    out = tmp_path / "shared"
    out.mkdir()
    theirs = out / "layout2_test_a.parquet"
    theirs.write_bytes(b"another run's export")
    args = ["export", str(recording.parent), "--format", "parquet", "--out", str(out)]
    proc = soc_hil(*args, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert str(theirs) in last and "--overwrite" in last, proc.stderr
    assert theirs.read_bytes() == b"another run's export"
    assert main([*args, "--overwrite"]) == 0
    assert pq.read_table(theirs).num_rows == len(_expected(recording)[0])
    # beside the recording, an earlier export of the same recording is regenerated
    for _ in range(2):
        assert main(["export", str(recording.parent), "--format", "parquet"]) == 0


@pytest.mark.timeout(60)
def test_a_truncated_recording_is_one_line(recording, tmp_path) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    data = recording.read_bytes()
    (bad / "layout2_test_a.rrd").write_bytes(data[: len(data) // 2])
    proc = soc_hil("export", str(bad), "--format", "csv", timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("soc-hil export: error: "), proc.stderr
    assert "layout2_test_a.rrd" in lines[0]


@pytest.mark.timeout(180)
def test_repeated_runs_of_one_dataset_keep_every_recording(dataset_dir, tmp_path) -> None:
    """Two runs of the same layout x dataset in one evaluator session, then a third from a new
    session appending to the folder: three recordings, each exported with its own run's row."""
    out = tmp_path / "run"
    rig = LocalRig("zenoh", rig="repeat-runs-test")
    logs = tmp_path / "logs"
    limits = (400, 250, 150)
    evaluators = (["--runs", "2"], ["--runs", "1"])
    done = 0
    for eval_extra in evaluators:
        evaluator = Peer(
            "evaluator",
            ["--out", str(out), "--model", "coulomb", "--mf4", *eval_extra] + rig.args("evaluator"),
            log_dir=logs,
        )
        estimator = None
        try:
            evaluator.wait_ready()
            estimator = Peer(
                "estimator", ["--model", "coulomb", *rig.args("estimator")], log_dir=logs
            )
            estimator.wait_ready()
            for _ in range(int(eval_extra[1])):
                plant = Peer(
                    "plant",
                    ["--data", str(dataset_dir / "test_a.csv"), "--no-progress"]
                    + ["--limit", str(limits[done])]
                    + rig.args("plant"),
                    log_dir=logs,
                )
                assert plant.wait() == 0, plant.tail()
                done += 1
            assert evaluator.wait(60) == 0, evaluator.tail()
        finally:
            for p in (estimator, evaluator):
                if p is not None:
                    p.stop()
    names = ["coulomb_test_a.rrd", "coulomb_test_a-2.rrd", "coulomb_test_a-3.rrd"]
    assert sorted(p.name for p in out.glob("*.rrd")) == sorted(names)
    hil = [r for r in json.loads((out / "summary.json").read_text())["runs"] if r["mode"] == "hil"]
    assert [r["received"] for r in hil] == list(limits)
    for name, row, n in zip(names, hil, limits, strict=True):
        with asammdf.MDF((out / name).with_suffix(".mf4")) as mdf:
            meta = json.loads(bytes(mdf.extract_attachment(0)[0]))
            assert mdf.get("seq").samples.size == n
        assert meta["source"] == name and meta["samples"] == n
        assert meta["hil"]["run_id"] == row["run_id"] and meta["hil"]["received"] == n


@pytest.mark.timeout(180)
def test_demo_mf4_writes_an_mf4_beside_each_recording(dataset_dir, tmp_path) -> None:
    out = tmp_path / "run"
    proc = soc_hil(
        "demo",
        "--layouts",
        "coulomb",
        "--datasets",
        "test_a",
        "--limit",
        "300",
        "--data-dir",
        str(dataset_dir),
        "--out",
        str(out),
        "--no-report",
        "--mf4",
        timeout=150,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rrd = out / "coulomb_test_a.rrd"
    assert_mf4_matches(rrd.with_suffix(".mf4"), rrd)
    with asammdf.MDF(rrd.with_suffix(".mf4")) as mdf:
        meta = json.loads(bytes(mdf.extract_attachment(0)[0]))
        assert mdf.get("seq").samples.size == 300
    assert meta["hil"]["received"] == 300 and meta["hil"]["transport"] == "zenoh"
    assert meta["sim"]["samples"] == 300


@pytest.mark.timeout(120)
def test_sigterm_mid_run_leaves_a_readable_mf4(dataset_dir, tmp_path) -> None:
    out = tmp_path / "run"
    rig = LocalRig("zenoh", rig="sigterm-mf4-test")
    logs = tmp_path / "logs"
    evaluator = Peer(
        "evaluator",
        ["--out", str(out), "--model", "coulomb", "--mf4", *rig.args("evaluator")],
        log_dir=logs,
    )
    estimator = plant = None
    try:
        evaluator.wait_ready()
        estimator = Peer("estimator", ["--model", "coulomb", *rig.args("estimator")], log_dir=logs)
        estimator.wait_ready()
        plant = Peer(
            "plant",
            ["--data", str(dataset_dir / "test_b.csv"), "--pace", "20x", "--no-progress"]
            + rig.args("plant"),
            log_dir=logs,
        )
        rrd = out / "coulomb_test_b.rrd"
        assert wait_until(lambda: rrd.exists() and rrd.stat().st_size > 0, 60), evaluator.tail()
        time.sleep(1.0)  # a few batches of the run in the file before the signal
        evaluator.proc.send_signal(signal.SIGTERM)
        assert evaluator.wait(60) == 0, evaluator.tail()
    finally:
        for p in (plant, estimator, evaluator):
            if p is not None:
                p.stop()
    mf4 = rrd.with_suffix(".mf4")
    assert mf4.is_file(), evaluator.tail()
    assert_mf4_matches(mf4, rrd)
    hil = next(
        r for r in json.loads((out / "summary.json").read_text())["runs"] if r["mode"] == "hil"
    )
    with asammdf.MDF(mf4) as mdf:
        n = mdf.get("soc_hil").samples.size  # the valid ones
    assert 0 < n == hil["received"] < 18000


@pytest.mark.timeout(30)
def test_every_series_of_the_recorder_has_a_documented_channel() -> None:
    assert set(SERIES) == set(CHANNELS)
    doc = (Path(__file__).parents[1] / "docs" / "recordings.md").read_text()
    for name, _unit in CHANNELS.values():
        assert f"`{name}`" in doc, name
