"""`soc-hil fleet`: a fleet of rigs from one process against the minimal peer and the fleet
estimator (real Zenoh sessions on 127.0.0.1, ports chosen at run time, multicast scouting off),
its seeded traces, its wire bytes and its argument errors."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from codec.messages import Decoder, Measurement, RunControl, encode
from nodes import cli
from nodes.fleet import (
    MINIMAL_PEER,
    FleetConfig,
    measurement_packer,
    plan_fleet,
    rig_names,
    run_fleet,
)
from nodes.launcher import Peer
from nodes.transport import free_tcp_ports
from tests.helpers import estimator_done_stats, sigterm_after

ZENOH = ["--transport", "zenoh", "--mode", "peer", "--no-multicast-scouting"]
FLEET_ESTIMATOR = importlib.util.find_spec("nodes.estimator.fleet_peer") is not None and (
    importlib.util.find_spec("codec.batch") is not None
)
needs_fleet_estimator = pytest.mark.skipif(
    not FLEET_ESTIMATOR, reason="the fleet estimator (soc-hil estimator --rig PATTERN) is absent"
)


def _endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_ports(['x'])['x']}"


@pytest.fixture
def minimal_peer(tmp_path):
    """The minimal peer serving 'fleet-*' (and 'fleetcli-*'); yields its endpoint."""
    ep = _endpoint()
    peer = Peer(
        "minimal",
        ["--rig", "*", "--listen", ep],
        log_dir=tmp_path,
        program=[sys.executable, str(MINIMAL_PEER)],
    )
    try:
        peer.wait_ready(30)
        yield ep
    finally:
        peer.stop()


@pytest.fixture
def fleet_estimator(tmp_path):
    """`soc-hil estimator --rig 'fleet-*' --no-state` (layout 2); yields its endpoint."""
    ep = _endpoint()
    peer = Peer(
        "estimator",
        ["--rig", "fleet-*", "--no-state", "--model", "layout2", *ZENOH, "--listen", ep],
        log_dir=tmp_path,
    )
    try:
        peer.wait_ready(60)
        yield ep
    finally:
        peer.stop()


def _check_complete(s: dict, rigs: int, samples: int) -> None:
    assert s["sent"] == rigs * samples, s
    assert s["answered"] == s["sent"] and s["answered_fraction"] == 1.0, s
    assert s["late"] == 0 and s["unanswered"] == 0, s
    assert s["duplicates"] == 0 and s["unexpected"] == 0 and s["skipped"] == 0, s
    assert s["rigs_all_answered"] == rigs, s
    lat = s["latency_ms"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"] < 2000.0, lat
    assert s["client_cpu_s"] > 0 and s["wall_s"] > 0.9 * samples / s["rate_hz"], s


@pytest.mark.timeout(60)
def test_every_sample_of_a_small_fleet_is_answered_by_the_minimal_peer(minimal_peer):
    cfg = FleetConfig(
        rigs=12, duration_s=2.0, rate_hz=10.0, seed=3, traces=2, connect=(minimal_peer,)
    )
    s = run_fleet(cfg, progress=None)
    _check_complete(s, 12, 20)
    assert s["mode"] == "per-rig" and s["gateway"] is None and s["seed"] == 3
    assert s["models"] == {"minimal": 240}
    assert s["send_lag_ms"]["p50"] < 50.0, s["send_lag_ms"]
    assert len(s["traces"]) == 2 and 0.0 < s["initial_soc"]["min"] <= s["initial_soc"]["max"] < 1


@pytest.mark.timeout(60)
def test_the_command_prints_a_json_summary_and_a_readable_one(minimal_peer):
    proc = subprocess.run(
        [sys.executable, "-m", "nodes.cli", "fleet", "--rigs", "5", "--duration-s", "1",
         "--rig-prefix", "fleetcli", "--traces", "1", "--connect", minimal_peer, "--json"],
        capture_output=True,
        text=True,
        timeout=50,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["rigs"] == 5 and s["rig_prefix"] == "fleetcli" and s["answered"] == 50, s
    assert "answered within 2 s: 50 (100.000 %)" in proc.stderr
    assert "fleet: simulating 1 traces" in proc.stderr  # progress


@pytest.mark.timeout(30)
def test_traces_phases_and_initial_socs_follow_the_seed():
    a, b, c = (plan_fleet(6, seed=s, duration_s=1.0, traces=2) for s in (0, 0, 1))
    assert [t.name for t in a.traces] == [t.name for t in b.traces]
    assert np.array_equal(a.phase, b.phase) and np.array_equal(a.trace_of, b.trace_of)
    assert np.array_equal(a.tick(5)[0], b.tick(5)[0])
    assert [t.name for t in a.traces] != [t.name for t in c.traces]
    assert not np.array_equal(a.phase, c.phase)
    assert not np.allclose(a.initial_soc, c.initial_soc)
    for f in (a, c):
        assert f.names == rig_names(6, "fleet") == [f"fleet-{i:04d}" for i in range(6)]
        assert np.all((f.initial_soc > 0.3) & (f.initial_soc < 0.95)), f.initial_soc
        for k in (0, f.samples - 1):
            cur, volt, temp = f.tick(k)
            assert cur.shape == (6,) and np.all(np.abs(cur) < 1000)
            assert np.all((volt > 40) & (volt < 60)) and np.all((temp > 0) & (temp < 60))
        start = f.start(2)  # a valid run start: the codec takes it
        assert Decoder(RunControl).decode(encode(start)) == start
        assert start.initial_soc == pytest.approx(f.initial_soc[2]) and start.samples == 10
    assert len({a.run_id(0), plan_fleet(1, seed=0, duration_s=1.0, traces=1).run_id(0)}) == 2


def test_the_measurement_bytes_are_the_codecs_canonical_ones():
    pack = measurement_packer()
    msg = Measurement(seq=123456, time_s=12.3, current_A=-45.6, voltage_V=51.2, temperature_C=26.5)
    raw = pack(msg.seq, msg.time_s, msg.current_A, msg.voltage_V, msg.temperature_C)
    assert raw == encode(msg)
    assert Decoder(Measurement).decode(raw) == msg


def test_the_batches_carry_every_rig_and_the_ends_last():
    from codec.batch import decode_measurement_batch

    f = plan_fleet(4, seed=5, duration_s=0.3, traces=1)  # 3 ticks
    starts = f.batch_starts()  # the introduction's (message 0)
    assert [st.rig for st in starts] == f.names and [st.slot for st in starts] == [0, 1, 2, 3]
    assert starts[1].run_control() == f.start(1)
    first, middle, last = (decode_measurement_batch(f.batch_payload(k)) for k in range(3))
    assert not first.starts and not middle.starts and not last.starts
    assert last.ends == (0, 1, 2, 3) and not first.ends and not middle.ends
    for k, m in enumerate((first, middle, last)):
        assert m.seq == k + 1 and list(m.slot) == [0, 1, 2, 3] and list(m.sample) == [k] * 4
        assert np.array_equal(m.current_A, f.tick(k)[0]) and m.n_invalid == 0
        assert np.allclose(m.time_s, (k + 1) * 0.1)


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rigs", "0"], "argument --rigs: '0' must be >= 1"),
        (["--rigs", "many"], "argument --rigs: 'many' is not an integer"),
        (["--rigs", "200000"], "bad --rigs 200000: at most 100000"),
        (["--rigs", "5", "--rate-hz", "0"], "argument --rate-hz: '0' must be > 0"),
        (["--rigs", "5", "--duration-s", "0.01"], "bad --duration-s 0.01: less than one sample"),
        (["--rigs", "5", "--rig-prefix", "fl*"], "argument --rig-prefix: bad rig prefix 'fl*'"),
        (["--rigs", "5", "--gateway", "gw"], "--gateway is an option of --batched"),
        (["--rigs", "5", "--batched", "--gateway", "a/b"], "bad gateway name 'a/b'"),
        (["--rigs", "5", "--deadline-s", "-1"], "argument --deadline-s: '-1' must be > 0"),
    ],
)
def test_bad_arguments_name_the_value(argv, message, capsys):
    extra = [] if "--connect" in argv else ["--connect", "tcp/127.0.0.1:9"]
    assert cli.main(["fleet", *argv, *extra]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]  # one line naming the value
    assert last.startswith("soc-hil fleet: error: ") and message in last, last


def test_a_fleet_needs_an_endpoint(capsys):
    assert cli.main(["fleet", "--rigs", "5"]) == 2
    assert "give --connect ENDPOINT" in capsys.readouterr().err


@needs_fleet_estimator
@pytest.mark.timeout(90)
def test_the_fleet_estimator_answers_every_rig_once_on_its_own_key(fleet_estimator):
    cfg = FleetConfig(rigs=20, duration_s=3.0, seed=1, traces=2, connect=(fleet_estimator,))
    s = run_fleet(cfg, progress=None)
    _check_complete(s, 20, 30)  # an answer on another rig's key would be a duplicate there
    [model] = s["models"]
    assert model.startswith("layout2:") and s["models"][model] == 600
    batched = run_fleet(
        FleetConfig(
            rigs=50, duration_s=2.0, seed=2, traces=2, batched=True, connect=(fleet_estimator,)
        ),
        progress=None,
    )
    _check_complete(batched, 50, 20)
    assert batched["mode"] == "batched" and batched["gateway"] == "fleet-gw"
    assert batched["dropped_by_estimator"] == 0
    assert batched["latency_ms"]["p99"] < 500.0, batched["latency_ms"]


@needs_fleet_estimator
@pytest.mark.timeout(90)
def test_bench_fleet_reports_both_peers_and_the_batched_run(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "nodes.cli", "bench", "fleet", "--rigs-list", "4,8",
         "--fleet-duration-s", "1", "--batched-rigs", "16", "--batched-duration-s", "1"],
        capture_output=True,
        text=True,
        timeout=80,
        cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    for name in ("estimator", "minimal"):
        assert [row["rigs"] for row in r[name]["runs"]] == [4, 8], r[name]
        assert r[name]["largest_all_answered"] == 8, r[name]
        for row in r[name]["runs"]:
            assert row["answered_fraction"] == 1.0 and row["duplicates"] == 0, row
            # /proc counts CPU in 10 ms ticks: a 1 s run of 4 rigs may read 0 for a light peer
            assert row["server_cpu_per_s_per_rig"] >= 0 and row["latency_ms"]["p99"] > 0, row
    assert r["batched"]["rigs"] == 16 and r["batched"]["answered_fraction"] == 1.0, r["batched"]
    assert r["batched"]["target"] == {"all_answered": True, "latency_p99_ms": 50.0}
    assert "bench fleet: minimal: 8 rigs: answered 100.000 %" in proc.stderr


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["bench", "--rigs-list", "3"], "--rigs-list is an option of `soc-hil bench fleet`"),
        (["bench", "fleet", "--minutes", "1"], "--minutes is an option of `soc-hil bench soak`"),
        (["bench", "fleet", "--rigs-list", "10,x"], "argument --rigs-list: '10,x': expected"),
        (["bench", "fleet", "--batched-rigs", "200000"], "bad --batched-rigs 200000: at most"),
    ],
)
def test_bad_bench_fleet_arguments_name_the_value(argv, message, capsys):
    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err


@needs_fleet_estimator
@pytest.mark.timeout(120)
@pytest.mark.parametrize("batched", [True, False], ids=["batched", "per-rig"])
def test_a_fleet_announces_its_rigs_again_to_a_restarted_estimator(tmp_path, batched):
    """The estimator killed with -9 mid-run and started again: it knows none of the fleet's
    rigs, drops their samples, and the fleet sends their run starts again: served from then on
    (a gateway for the rows its answer left out, per-rig clients for unanswered samples)."""
    import threading

    ep = _endpoint()
    args = ["--rig", "fleet-*", "--no-state", "--model", "coulomb", *ZENOH, "--listen", ep]
    verbose = [sys.executable, "-m", "nodes.cli", "-v", "estimator"]  # its summary in its log
    first = Peer("estimator", args, log_dir=tmp_path / "first", program=verbose)
    first.wait_ready(60)
    result: dict = {}
    cfg = FleetConfig(rigs=30, duration_s=14.0, seed=4, traces=2, batched=batched, connect=(ep,))
    client = threading.Thread(target=lambda: result.update(run_fleet(cfg, progress=None)))
    client.start()
    second = None
    try:
        time.sleep(3.0)
        first.proc.kill()
        first.proc.wait()
        second = Peer("estimator", args, log_dir=tmp_path / "second", program=verbose)
        second.wait_ready(60)
        client.join(60)
    finally:
        if second is not None:
            second.stop()
        first.stop()
    assert result["starts_resent"] >= 30, result
    assert result["duplicates"] == 0, result
    if batched:
        assert result["dropped_by_estimator"] > 0, result
    log = second.log_path.read_text()
    stats = estimator_done_stats(log)
    assert stats["runs_started"] == 30, stats  # the rigs' starts, sent again
    assert stats["answered"] >= 30 * 20, stats  # at least 2 s of every rig served again


@pytest.mark.timeout(60)
def test_a_fleet_waiting_for_its_estimator_stops_on_sigterm(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "nodes.cli", "fleet", "--rigs", "2", "--connect", _endpoint(),
         "--wait-s", "40"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    # it simulates its traces, then waits for an estimator that never comes
    err, took_s = sigterm_after(proc, 4.0)
    assert proc.returncode == 130, err
    assert "stopped before the fleet started" in err and "Traceback" not in err, err
    assert took_s < 5.0
