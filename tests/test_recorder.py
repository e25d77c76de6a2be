"""rerun recordings: what is logged reads back sample for sample, and files verify."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from nodes.evaluator.recorder import (
    SERIES,
    RecorderProcess,
    RunRecorder,
    TrailingMean,
    read_columns,
    read_properties,
    read_series,
    rrd_path,
    verify_rrd,
)


def _run(n: int = 3000, seed: int = 0) -> dict[str, np.ndarray]:
    """A synthetic run: SOC falling, noisy HIL estimate with a few lost samples."""
    rng = np.random.default_rng(seed)
    seq = np.arange(n, dtype=np.int64)
    ref = np.linspace(0.8, 0.5, n)
    hil = ref + rng.normal(0.0, 0.01, n)
    hil[[7, 500, 501, n - 1]] = np.nan  # lost estimates
    lat = rng.uniform(0.05, 0.3, n)
    lat[np.isnan(hil)] = np.nan
    return {
        "seq": seq,
        "time_s": seq * 0.1,
        "soc_ref": ref,
        "current_A": rng.normal(5.0, 40.0, n),
        "voltage_V": 50.0 + rng.normal(0.0, 1.5, n),
        "temperature_C": 25.0 + np.cumsum(rng.normal(0.0, 0.01, n)),
        "soc_hil": hil,
        "latency_ms": lat,
        "soc_sim": ref + rng.normal(0.0, 0.005, n),
    }


def _trailing_mean_reference(x: np.ndarray, w: int) -> np.ndarray:
    return np.array([x[max(0, k - w + 1) : k + 1].mean() for k in range(x.size)])


def _log_in_batches(rec: RunRecorder, d: dict, cuts: list[int], with_sim: bool) -> None:
    edges = [0, *cuts, d["seq"].size]
    keys = [k for k in d if k != "soc_sim" or with_sim]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        rec.log_batch(**{k: d[k][lo:hi] for k in keys})


@pytest.mark.timeout(60)
def test_values_read_back_sample_for_sample(tmp_path: Path) -> None:
    d = _run()
    path = rrd_path(tmp_path / "run", "layout2", "test_a")
    window = 50
    with RunRecorder(path, layout="layout2", dataset="test_a", ma_window=window) as rec:
        _log_in_batches(rec, d, [1, 2, 40, 41, 700, 2999], with_sim=False)
        rec.log_sim(seq=d["seq"], time_s=d["time_s"], soc_sim=d["soc_sim"])
    assert path.name == "layout2_test_a.rrd"

    got = read_series(path)
    assert set(got) == set(SERIES)
    seqs = read_series(path, timeline="seq")
    t_expected = np.rint(d["time_s"] * 1e9) / 1e9
    ok = np.isfinite(d["soc_hil"])

    def check(entity: str, mask: np.ndarray, values: np.ndarray) -> None:
        t, v = got[entity]
        np.testing.assert_array_equal(seqs[entity][0], d["seq"][mask], err_msg=entity)
        np.testing.assert_array_equal(t, t_expected[mask], err_msg=entity)
        np.testing.assert_array_equal(v, values, err_msg=entity)

    every = np.ones(d["seq"].size, dtype=bool)
    check("soc/reference", every, d["soc_ref"])
    check("soc/sim", every, d["soc_sim"])
    check("soc/hil", ok, d["soc_hil"][ok])
    check("error/hil_abs", ok, np.abs(d["soc_ref"] - d["soc_hil"])[ok])
    check("error/sim_abs", every, np.abs(d["soc_ref"] - d["soc_sim"]))
    check("pack/current_A", every, d["current_A"])
    check("pack/voltage_V", every, d["voltage_V"])
    check("cell/temperature_C", every, d["temperature_C"])
    check("hil/latency_ms", ok, d["latency_ms"][ok])
    for entity, raw in (("pack/current_ma_A", "current_A"), ("pack/voltage_ma_V", "voltage_V")):
        np.testing.assert_allclose(
            got[entity][1], _trailing_mean_reference(d[raw], window), rtol=1e-12, atol=0
        )
    props = read_properties(path)
    assert abs(props.pop("start_time_ns") / 1e9 - time.time()) < 300  # rerun's, as it began
    assert props == {"layout": "layout2", "dataset": "test_a", "ma_window": 50, "level": "pack"}


@pytest.mark.timeout(60)
def test_closed_file_verifies_and_holds_the_blueprint(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    rec = RunRecorder(path, layout="layout1", dataset="test_b")
    d = _run(n=1200, seed=1)
    _log_in_batches(rec, d, [600], with_sim=True)
    rec.close()
    rec.close()  # idempotent
    rec.log_batch(**{k: v[:5] for k, v in d.items()})  # ignored after close
    passed, output = verify_rrd(path)
    assert passed, output
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    # the live blueprint saved at the start, the finished run's sent at close
    assert len(reader.blueprints()) == 2
    assert reader.recordings()[0].application_id == "soc-hil"
    assert read_series(path)["soc/reference"][1].size == 1200


@pytest.mark.timeout(60)
def test_sim_logged_before_the_hil_batches_gives_the_same_errors(tmp_path: Path) -> None:
    d = _run(n=800, seed=2)
    path = tmp_path / "sim_first.rrd"
    with RunRecorder(path, layout="layout1", dataset="test_a") as rec:
        rec.log_sim(seq=d["seq"], time_s=d["time_s"], soc_sim=d["soc_sim"])
        _log_in_batches(rec, d, [100, 400], with_sim=False)
    t, err = read_series(path)["error/sim_abs"]
    assert t.size == 800
    np.testing.assert_array_equal(err, np.abs(d["soc_ref"] - d["soc_sim"]))


def test_trailing_mean_does_not_depend_on_batching() -> None:
    x = np.random.default_rng(3).normal(size=2000)
    whole = TrailingMean(500).update(x)
    parts = TrailingMean(500)
    cut = np.concatenate(
        [parts.update(x[a:b]) for a, b in [(0, 1), (1, 499), (499, 1300), (1300, 2000)]]
    )
    np.testing.assert_array_equal(whole, cut)
    np.testing.assert_allclose(whole, _trailing_mean_reference(x, 500), rtol=1e-12)
    assert whole[0] == x[0]
    assert whole[9] == pytest.approx(x[:10].mean())


def test_bad_arguments_name_the_value(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="window"):
        TrailingMean(0)
    with RunRecorder(tmp_path / "bad.rrd", layout="l", dataset="d") as rec:
        with pytest.raises(ValueError, match="`voltage_V`"):
            rec.log_batch(
                seq=[0, 1],
                time_s=[0.0, 0.1],
                soc_ref=[0.5, 0.5],
                current_A=[1.0, 1.0],
                voltage_V=[50.0],
                temperature_C=[25.0, 25.0],
            )
        with pytest.raises(ValueError, match="`seq`"):
            rec.log_sim(seq=[-1], time_s=[0.0], soc_sim=[0.5])
    with pytest.raises(ValueError, match="timeline"):
        read_series(tmp_path / "bad.rrd", timeline="frame")
    with pytest.raises(FileNotFoundError):
        read_series(tmp_path / "missing.rrd")


_CHILD = textwrap.dedent(
    """
    import signal, sys
    from pathlib import Path
    import numpy as np
    from nodes.evaluator.recorder import RunRecorder

    rec = RunRecorder(Path(sys.argv[1]), layout="layout1", dataset="test_a")

    def on_term(signum, frame):
        rec.close()
        sys.exit(0)

    signal.signal(signal.SIGTERM, on_term)
    k = 0
    while True:
        seq = np.arange(k, k + 100)
        x = np.full(100, 0.5)
        rec.log_batch(seq=seq, time_s=seq * 0.1, soc_ref=x, current_A=x, voltage_V=x,
                      temperature_C=x, soc_hil=x, latency_ms=x)
        k += 100
        if k == 1000:
            rec.flush()
            print("ready", flush=True)
    """
)


@pytest.mark.timeout(60)
def test_sigterm_mid_run_leaves_a_verified_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.rrd"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    passed, output = verify_rrd(path)
    assert passed, output
    t, v = read_series(path)["soc/reference"]
    assert t.size >= 1000
    assert t.size % 100 == 0  # whole batches only
    np.testing.assert_array_equal(t, np.rint(np.arange(t.size) * 0.1 * 1e9) / 1e9)


def _chunk_count(path: Path) -> int:
    return sum(1 for c in RrdReader(path).stream() if not c.is_static)


@pytest.mark.timeout(120)
def test_small_sends_are_compacted_at_close(tmp_path: Path) -> None:
    d = _run(n=660, seed=4)
    cuts = list(range(3, 660, 3))  # 220 batches of 3 samples, like a real-time run
    sent_each = tmp_path / "each.rrd"
    with RunRecorder(sent_each, layout="l", dataset="d", min_rows=1, max_delay_s=0.0) as rec:
        _log_in_batches(rec, d, cuts, with_sim=True)
    held_back = tmp_path / "held.rrd"
    with RunRecorder(held_back, layout="l", dataset="d") as rec:
        _log_in_batches(rec, d, cuts, with_sim=True)
    passed, output = verify_rrd(sent_each)
    assert passed, output
    # 220 x 11 sends were rewritten into a few chunks per series; the data is unchanged.
    assert _chunk_count(sent_each) < 5 * len(SERIES)
    assert len(RrdReader(sent_each).blueprints()) == 2  # live + finished, compaction keeps both
    a, b = read_series(sent_each), read_series(held_back)
    assert set(a) == set(b) == set(SERIES)
    for entity in SERIES:
        np.testing.assert_array_equal(a[entity][0], b[entity][0], err_msg=entity)
        np.testing.assert_array_equal(a[entity][1], b[entity][1], err_msg=entity)
    np.testing.assert_array_equal(a["soc/hil"][1], d["soc_hil"][np.isfinite(d["soc_hil"])])


@pytest.mark.timeout(60)
def test_held_back_samples_are_sent_after_max_delay(tmp_path: Path) -> None:
    d = _run(n=600, seed=5)
    path = tmp_path / "delay.rrd"
    rec = RunRecorder(path, layout="l", dataset="d", max_delay_s=3600.0)
    keys = [k for k in d if k != "soc_sim"]
    rec.log_batch(**{k: d[k][:10] for k in keys})
    assert rec.samples_logged == 0  # held back
    rec.max_delay_s = 0.0
    rec.log_batch(**{k: d[k][10:20] for k in keys})
    assert rec.samples_logged == 20
    rec.close()
    np.testing.assert_array_equal(read_series(path)["pack/current_A"][1], d["current_A"][:20])


_CHILD_EXIT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import numpy as np
    from nodes.evaluator.recorder import RunRecorder

    rec = RunRecorder(Path(sys.argv[1]), layout="layout1", dataset="test_b")
    seq = np.arange(150)
    x = np.linspace(0.4, 0.5, 150)
    rec.log_batch(seq=seq, time_s=seq * 0.1, soc_ref=x, current_A=x, voltage_V=x,
                  temperature_C=x)
    raise SystemExit(0)  # no close(): the exit hook finishes the file
    """
)


@pytest.mark.timeout(60)
def test_exit_without_close_keeps_held_back_samples(tmp_path: Path) -> None:
    path = tmp_path / "exit.rrd"
    subprocess.run([sys.executable, "-c", _CHILD_EXIT, str(path)], check=True, timeout=30)
    passed, output = verify_rrd(path)
    assert passed, output
    np.testing.assert_array_equal(read_series(path)["soc/reference"][1], np.linspace(0.4, 0.5, 150))


@pytest.mark.timeout(60)
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_open_file_advances_while_the_run_goes_on(tmp_path: Path) -> None:
    """What a viewer reading the file during a live run sees: every flushed batch."""
    d = _run(n=600, seed=6)
    keys = [k for k in d if k != "soc_sim"]
    path = tmp_path / "live.rrd"
    rec = RunRecorder(path, layout="l", dataset="d")
    seen = []
    for lo in (0, 200, 400):
        rec.log_batch(**{k: d[k][lo : lo + 200] for k in keys})
        rec.flush()
        seen.append(read_series(path)["soc/reference"][1].size)
    rec.close()
    assert seen == [200, 400, 600]


@pytest.mark.timeout(60)
def test_connect_url_streams_to_a_viewer_and_still_writes_the_file(tmp_path: Path) -> None:
    import socket

    import rerun as rr

    with socket.socket() as s:  # a free port, chosen at run time
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = rr.RecordingStream("soc-hil-test-viewer")
    url = server.serve_grpc(grpc_port=port)
    try:
        d = _run(n=600, seed=7)
        path = tmp_path / "connected.rrd"
        with RunRecorder(path, layout="l", dataset="d", connect_url=url) as rec:
            _log_in_batches(rec, d, [300], with_sim=True)
        passed, output = verify_rrd(path)
        assert passed, output
        np.testing.assert_array_equal(read_series(path)["soc/sim"][1], d["soc_sim"])
    finally:
        server.disconnect()


@pytest.mark.timeout(60)
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # a growing file has none yet
def test_a_growing_file_holds_the_live_blueprint_and_a_closed_one_the_finished(tmp_path: Path):
    """Live: plots follow the latest minute; finished (sent at close): the whole run (what the
    viewer then shows is checked in a real browser, tests/test_viewer_browser.py)."""
    path = tmp_path / "g.rrd"
    rec = RunRecorder(path, layout="layout1", dataset="test_b")
    d = _run(n=600, seed=4)
    _log_in_batches(rec, d, [300], with_sim=False)
    rec.flush()
    assert len(RrdReader(path).blueprints()) == 1  # what a viewer of the growing file reads
    rec.close()
    assert len(RrdReader(path).blueprints()) == 2
    assert verify_rrd(path)[0]


@pytest.mark.timeout(120)
def test_a_recording_in_its_own_process_is_the_same_file(tmp_path: Path) -> None:
    d = _run(n=900, seed=8)
    cuts = [1, 40, 41, 700]
    same = tmp_path / "in_process.rrd"
    with RunRecorder(same, layout="layout2", dataset="test_a", footer_at_close=True) as rec:
        _log_in_batches(rec, d, cuts, with_sim=False)
        rec.log_sim(seq=d["seq"], time_s=d["time_s"], soc_sim=d["soc_sim"])
    child = tmp_path / "child.rrd"
    with RecorderProcess(child, layout="layout2", dataset="test_a", footer_at_close=True) as rp:
        pid = rp.pid
        _log_in_batches(rp, d, cuts, with_sim=False)
        rp.log_sim(seq=d["seq"], time_s=d["time_s"], soc_sim=d["soc_sim"])
        with pytest.raises(ValueError, match="`voltage_V`"):  # raised here, not in the child
            rp.log_batch(seq=[0, 1], time_s=[0, 1], soc_ref=[1, 1], current_A=[1, 1],
                         voltage_V=[1], temperature_C=[1, 1])  # fmt: skip
    assert rp.closed and rp.samples_logged == 900 and pid != os.getpid()
    assert not Path(f"/proc/{pid}").exists()  # the process has ended
    rp.close()  # idempotent
    passed, output = verify_rrd(child)
    assert passed, output
    a, b = read_columns(same), read_columns(child)
    assert set(a) == set(b) == set(SERIES)
    for entity in a:
        for x, y in zip(a[entity], b[entity], strict=True):
            np.testing.assert_array_equal(x, y, err_msg=entity)
    assert read_properties(child)["layout"] == "layout2"


_PARENT_KILLED = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import numpy as np
    from nodes.evaluator.recorder import RecorderProcess

    rec = RecorderProcess(Path(sys.argv[1]), layout="layout1", dataset="test_a",
                          footer_at_close=True)
    seq = np.arange(700)
    x = np.linspace(0.5, 0.6, 700)
    rec.log_batch(seq=seq, time_s=seq * 0.1, soc_ref=x, current_A=x, voltage_V=x,
                  temperature_C=x)
    print(rec.pid, flush=True)
    time.sleep(600)
    """
)


@pytest.mark.timeout(120)
def test_a_killed_evaluator_leaves_its_recording_process_to_finish_the_file(tmp_path):
    path = tmp_path / "orphan.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-c", _PARENT_KILLED, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        child = int(proc.stdout.readline())
        proc.kill()  # kill -9: the parent closes nothing
        proc.wait(timeout=10)
        deadline = time.monotonic() + 60
        while Path(f"/proc/{child}").exists() and time.monotonic() < deadline:
            time.sleep(0.1)  # the orphan sees its pipe close and finalises the file
        assert not Path(f"/proc/{child}").exists()
    finally:
        if proc.poll() is None:
            proc.kill()
    passed, output = verify_rrd(path)
    assert passed, output  # footer written: the samples held back (< min_rows) are in it
    np.testing.assert_array_equal(read_series(path)["soc/reference"][1], np.linspace(0.5, 0.6, 700))


@pytest.mark.timeout(120)
def test_a_held_recording_process_exports_the_finished_file_then_ends(tmp_path: Path) -> None:
    d = _run(n=600, seed=9)
    path = tmp_path / "held.rrd"
    rp = RecorderProcess(path, layout="layout2", dataset="test_a")
    _log_in_batches(rp, d, [100], with_sim=True)
    with pytest.raises(RuntimeError, match="still open"):
        rp.export("csv", info={}, rows=[])
    rp.close(hold=True)
    assert rp.samples_logged == 600 and verify_rrd(path)[0]
    assert Path(f"/proc/{rp.pid}").exists()  # held for the export
    with pytest.raises(RuntimeError, match="bad format 'xls'"):  # the child's error, named
        rp.export("xls", info={}, rows=[])
    deadline = time.monotonic() + 20
    while Path(f"/proc/{rp.pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{rp.pid}").exists()  # the export ended it
