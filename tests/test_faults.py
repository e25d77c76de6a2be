"""Faults, with real processes and sockets: lossy links through the impairing relay, an estimator
killed and restarted, a plant killed, an evaluator killed and restarted."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from nodes.evaluator.recorder import read_columns, verify_rrd
from nodes.launcher import Peer
from nodes.relay import ImpairingRelay
from nodes.transport import free_tcp_ports, free_udp_port_base

pytestmark = pytest.mark.timeout(180)


def udp(base: int) -> list[str]:
    return ["--transport", "udp", "--udp-port-base", str(base)]


def rows_of(out: Path) -> tuple[dict, dict]:
    rows = json.loads((out / "summary.json").read_text())["runs"]
    return (
        next(r for r in rows if r["mode"] == "sim"),
        next(r for r in rows if r["mode"] == "hil"),
    )


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.fixture
def peers(tmp_path):
    """Start peers as processes; all of them are stopped (or killed) at the end."""
    started: list[Peer] = []

    def start(role: str, *args: str, ready: bool = True) -> Peer:
        p = Peer(role, [str(a) for a in args], log_dir=tmp_path / "logs")
        started.append(p)
        if ready:
            p.wait_ready()
        return p

    yield start
    for p in started:
        if p.proc.poll() is None:
            p.proc.kill()
            p.proc.wait()


def test_lockstep_through_a_lossy_link_loses_nothing(peers, dataset_dir, tmp_path):
    """5 % loss and 2 % duplication both ways between plant and estimator: the resend timer
    recovers every sample and HIL equals the simulation bit for bit."""
    base = free_udp_port_base()
    out = tmp_path / "run"
    stats = tmp_path / "plant.json"
    with (
        ImpairingRelay(("127.0.0.1", base), drop=0.05, duplicate=0.02, seed=1) as to_est,
        ImpairingRelay(("127.0.0.1", base + 20), drop=0.05, duplicate=0.02, seed=2) as to_plant,
    ):
        ev = peers("evaluator", "--out", out, "--runs", 1, "--model", "layout2", *udp(base))
        peers("estimator", "--model", "layout2", "--no-state", *udp(base),
              "--udp-peer", f"estimate=127.0.0.1:{to_plant.address[1]}",
              "--udp-peer", f"estimate=127.0.0.1:{base + 11}")  # fmt: skip
        plant = peers("plant", "--data", dataset_dir / "test_a.csv", "--pace", "lockstep",
                      "--limit", 2000, "--no-progress", "--stats-json", stats, *udp(base),
                      "--udp-peer", f"measurement=127.0.0.1:{to_est.address[1]}",
                      "--udp-peer", f"measurement=127.0.0.1:{base + 13}", ready=False)  # fmt: skip
        assert plant.wait(150) == 0, plant.tail()
        assert ev.wait(60) == 0, ev.tail()
        lost_legs = to_est.counters.dropped + to_plant.counters.dropped
    _, hil = rows_of(out)
    assert (hil["received"], hil["lost"]) == (2000, 0)
    assert hil["identical_to_sim"] is True
    plant_stats = json.loads(stats.read_text())
    assert lost_legs > 100  # the link really lost datagrams, and resends made them good
    assert plant_stats["resent"] > 100 and plant_stats["lost"] == 0


def test_estimates_for_samples_not_sent_yet_do_not_stall_lockstep(peers, dataset_dir, tmp_path):
    """A stranger on the loopback floods the plant with valid estimates for samples ahead of
    the run: they are counted and ignored; every real answer still counts, nothing is lost."""
    import socket
    import threading

    from codec.messages import Estimate, encode_fields

    base = free_udp_port_base()
    stats = tmp_path / "plant.json"
    n = 1000
    peers("estimator", "--model", "coulomb", "--no-state", *udp(base))
    stop = threading.Event()

    def forge() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            k = 0
            while not stop.is_set():
                seq = (3, 17, n - 1, 10**6)[k % 4]
                payload = encode_fields(Estimate, seq, seq * 0.1, 0.5, "forged", 1.0)
                sock.sendto(payload, ("127.0.0.1", base + 20))
                k += 1
                time.sleep(0.002)

    forger = threading.Thread(target=forge, daemon=True)
    forger.start()
    try:
        plant = peers("plant", "--data", dataset_dir / "test_a.csv", "--pace", "lockstep",
                      "--limit", n, "--no-progress", "--stats-json", stats,
                      "--without-evaluator", *udp(base), ready=False)  # fmt: skip
        assert plant.wait(60) == 0, plant.tail()
    finally:
        stop.set()
        forger.join(5)
    got = json.loads(stats.read_text())
    assert (got["sent"], got["answered"], got["lost"]) == (n, n, 0), got
    assert got["unsent"] > 0
    assert "not sent yet" in plant.tail()


def test_paced_counts_through_a_lossy_link_are_exact(peers, dataset_dir, tmp_path):
    """At 20x (no resends): lost = dropped + arrived after a newer sample; duplicates = the
    duplicated datagrams."""
    base = free_udp_port_base()
    out = tmp_path / "run"
    with ImpairingRelay(
        ("127.0.0.1", base), drop=0.05, duplicate=0.02, reorder=0.02, seed=7
    ) as to_est:
        ev = peers("evaluator", "--out", out, "--runs", 1, "--model", "layout2", *udp(base))
        peers("estimator", "--model", "layout2", "--no-state", *udp(base))
        plant = peers("plant", "--data", dataset_dir / "test_b.csv", "--pace", "20x",
                      "--limit", 1500, "--no-progress", *udp(base),
                      "--udp-peer", f"measurement=127.0.0.1:{to_est.address[1]}",
                      "--udp-peer", f"measurement=127.0.0.1:{base + 13}", ready=False)  # fmt: skip
        assert plant.wait(150) == 0, plant.tail()
        assert ev.wait(60) == 0, ev.tail()
        c = to_est.counters
        never_sent = c.received + c.duplicated - c.dropped - c.forwarded  # still held back
    _, hil = rows_of(out)
    assert c.dropped > 30 and c.duplicated > 10 and c.late > 10
    assert hil["lost"] == c.dropped + c.late + never_sent
    assert hil["duplicates"] == c.duplicated
    assert hil["received"] == 1500 - hil["lost"]


def _state_seq(path: Path) -> int:
    try:
        return int(json.loads(path.read_text())["seq"])
    except (OSError, ValueError, KeyError):
        return -1


@pytest.mark.parametrize("transport", ["udp", "zenoh"])
def test_a_restarted_estimator_resumes_the_run(peers, dataset_dir, tmp_path, transport):
    """kill -9 mid-run, start it again: it resumes from its stored SOC at the plant's next
    announcement; the missed samples are counted exactly, the estimates after stay close."""
    out, state = tmp_path / "run", tmp_path / "state"
    stats = tmp_path / "plant.json"
    if transport == "udp":
        base = free_udp_port_base()
        ev_t = est_t = plant_t = udp(base)
    else:  # the estimator connects to the others, so a restarted one finds them again
        p_ev, p_plant = free_tcp_ports(("evaluator", "plant")).values()
        common = ["--transport", "zenoh", "--mode", "peer", "--no-multicast-scouting"]
        ev_t = [*common, "--listen", f"tcp/127.0.0.1:{p_ev}"]
        plant_t = [*common, "--listen", f"tcp/127.0.0.1:{p_plant}",
                   "--connect", f"tcp/127.0.0.1:{p_ev}"]  # fmt: skip
        est_t = [*common, "--connect", f"tcp/127.0.0.1:{p_ev}",
                 "--connect", f"tcp/127.0.0.1:{p_plant}"]  # fmt: skip
    est_args = ["--model", "layout2", "--state-dir", state, *est_t]
    ev = peers("evaluator", "--out", out, "--runs", 1, "--model", "layout2", *ev_t)
    est = peers("estimator", *est_args)
    plant = peers("plant", "--data", dataset_dir / "test_a.csv", "--pace", "10x", "--limit", 3000,
                  "--no-progress", "--stats-json", stats, *plant_t, ready=False)  # fmt: skip
    state_file = state / "default.json"
    wait_for(lambda: _state_seq(state_file) >= 1100, 60, "the estimator's stored state")
    est.proc.kill()  # kill -9: no chance to store anything more
    est.proc.wait()
    killed_at = _state_seq(state_file)
    time.sleep(0.3)
    est2 = peers("estimator", *est_args)
    assert plant.wait(150) == 0, plant.tail()
    assert ev.wait(60) == 0, ev.tail()
    est2.stop()
    assert "resumed from the stored SOC" in est2.log_path.read_text()
    _, hil = rows_of(out)
    plant_stats = json.loads(stats.read_text())
    # at 100 samples/s: the restart (Python, numpy, the transport) and the next announcement
    assert 0 < hil["lost"] < 500
    assert hil["received"] + hil["lost"] == 3000
    # two observers agree on what was answered: the evaluator and the plant
    assert plant_stats["answered"] == hil["received"]
    cols = read_columns(out / "layout2_test_a.rrd")
    seq, _, soc_hil = cols["soc/hil"]
    assert seq.size == hil["received"]
    ref_seq, _, ref = cols["soc/reference"]
    after = seq > killed_at
    assert after.sum() > 1000
    err = np.abs(soc_hil[after] - ref[np.searchsorted(ref_seq, seq[after])])
    assert err.max() < 0.01


@pytest.mark.parametrize("transport", ["udp", "zenoh"])
def test_a_killed_plant_aborts_the_run_and_nobody_hangs(peers, dataset_dir, tmp_path, transport):
    out = tmp_path / "run"
    if transport == "udp":
        base = free_udp_port_base()
        ev_t = est_t = plant_t = udp(base)
    else:
        p_ev, p_est = free_tcp_ports(("evaluator", "estimator")).values()
        common = ["--transport", "zenoh", "--mode", "peer", "--no-multicast-scouting"]
        ev_t = [*common, "--listen", f"tcp/127.0.0.1:{p_ev}"]
        est_t = [*common, "--listen", f"tcp/127.0.0.1:{p_est}", "--connect",
                 f"tcp/127.0.0.1:{p_ev}"]  # fmt: skip
        plant_t = [*common, "--connect", f"tcp/127.0.0.1:{p_ev}", "--connect",
                   f"tcp/127.0.0.1:{p_est}"]  # fmt: skip
    ev = peers("evaluator", "--out", out, "--runs", 1, "--model", "layout1", *ev_t)
    est = peers("estimator", "--model", "layout1", "--no-state", "--runs", 1, *est_t)
    plant = peers("plant", "--data", dataset_dir / "test_b.csv", "--pace", "10x",
                  "--no-progress", *plant_t, ready=False)  # fmt: skip
    wait_for(lambda: (out / "layout1_test_b.rrd").exists(), 60, "the run's recording")
    time.sleep(2.0)
    plant.proc.kill()
    plant.proc.wait()
    t_kill = time.monotonic()
    assert ev.wait(30) == 0, ev.tail()
    assert est.wait(30) == 0, est.tail()
    noticed_s = time.monotonic() - t_kill
    sim, hil = rows_of(out)
    for row in (sim, hil):
        assert row["aborted"] is True
    reason = "liveliness" if transport == "zenoh" else "silent"
    assert reason in hil["abort_reason"]
    # the estimator ends its side of the run by the same rule: while the token is gone, only
    # the token decides (its silence timer fires at the same moment)
    est_log = est.log_path.read_text(errors="replace")
    assert f"ended: its plant {'left' if transport == 'zenoh' else 'fell silent'}" in est_log
    assert ("fell silent" in est_log) == (transport == "udp"), est_log[-2000:]
    assert 100 < hil["received"] < 18000 and hil["identical_to_sim"] is False
    assert noticed_s < 15


def test_a_killed_evaluator_leaves_its_files_and_a_new_one_joins(peers, dataset_dir, tmp_path):
    base = free_udp_port_base()
    first, second = tmp_path / "first", tmp_path / "second"
    ev = peers("evaluator", "--out", first, "--runs", 0, "--model", "layout2", *udp(base))
    peers("estimator", "--model", "layout2", "--no-state", *udp(base))
    run_a = peers("plant", "--data", dataset_dir / "test_a.csv", "--pace", "lockstep",
                  "--limit", 500, "--no-progress", *udp(base), ready=False)  # fmt: skip
    assert run_a.wait(60) == 0, run_a.tail()
    wait_for(lambda: (first / "summary.json").exists(), 30, "the first run's summary")
    run_b = peers("plant", "--data", dataset_dir / "test_b.csv", "--pace", "20x", "--limit", 3000,
                  "--run-id", "run-b", "--no-progress", *udp(base), ready=False)  # fmt: skip
    time.sleep(4.0)  # run b in progress, its recording growing
    ev.proc.kill()
    ev.proc.wait()
    # the finished run's rows survive, the summary is whole JSON
    summary = json.loads((first / "summary.json").read_text())
    assert {r["dataset"] for r in summary["runs"]} == {"test_a"}
    # the interrupted recording's process outlives the evaluator and finishes the file (it is
    # still writing its last batches now): footer written, it verifies, it holds the run so far
    rrd = first / "layout2_test_b.rrd"
    # (each verify runs the rerun CLI: ask twice a second, not fifty times)
    wait_for(lambda: time.sleep(0.5) or verify_rrd(rrd)[0], 60, "the orphaned recording's footer")
    seq, _, soc = read_columns(rrd)["soc/reference"]
    assert seq.size > 100
    # a new evaluator (new folder) scores the run in progress from the next announcement on
    peers("evaluator", "--out", second, "--runs", 1, "--model", "layout2", *udp(base))
    assert run_b.wait(60) == 0, run_b.tail()
    wait_for(lambda: (second / "summary.json").exists(), 30, "the second evaluator's summary")
    sim, hil = rows_of(second)
    assert hil["run_id"] == "run-b" and hil["aborted"] is False
    assert 0 < hil["received"] < 3000 and hil["received"] + hil["lost"] == 3000


_ROUTER = """
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:" + sys.argv[1]]))
with zenoh.open(c):
    print("up", flush=True)
    time.sleep(3600)
"""


def _router(port: int):
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-c", _ROUTER, str(port)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "up"
    return proc


def test_lockstep_survives_a_router_restart(peers, dataset_dir, tmp_path):
    """Router and clients: the router is killed mid-run and started again; the clients
    reconnect by themselves and the lockstep run goes on, losing nothing."""
    (port,) = free_tcp_ports(("router",)).values()
    router = _router(port)
    out, stats = tmp_path / "run", tmp_path / "plant.json"
    client = ["--transport", "zenoh", "--mode", "client", "--no-multicast-scouting",
              "--connect", f"tcp/127.0.0.1:{port}"]  # fmt: skip
    try:
        ev = peers("evaluator", "--out", out, "--runs", 1, "--model", "layout1", *client)
        peers("estimator", "--model", "layout1", "--no-state", *client)
        plant = peers("plant", "--data", dataset_dir / "test_a.csv", "--pace", "lockstep",
                      "--no-progress", "--stats-json", stats, *client, ready=False)  # fmt: skip
        wait_for(lambda: (out / "layout1_test_a.rrd").exists(), 60, "the run's recording")
        time.sleep(1.0)
        router.kill()
        router.wait()
        time.sleep(1.0)
        router = _router(port)
        assert plant.wait(150) == 0, plant.tail()
        assert ev.wait(60) == 0, ev.tail()
    finally:
        router.kill()
        router.wait()
    _, hil = rows_of(out)
    plant_stats = json.loads(stats.read_text())
    assert plant_stats["resent"] > 0  # the outage happened mid-run
    assert (hil["received"], hil["lost"]) == (18000, 0)
    assert hil["identical_to_sim"] is True and hil["aborted"] is False


@pytest.mark.timeout(10)
def test_resend_timer_follows_the_round_trip():
    from nodes.plant.peer import ResendTimer

    t = ResendTimer(0.02, 1.0)
    assert t.timeout() == 1.0  # before any round trip
    for _ in range(50):
        t.update(0.001)  # a fast link: the floor
    assert t.timeout() == 0.02 and t.timeout(1) == 0.04 and t.timeout(10) == 1.0
    for _ in range(200):
        t.update(0.0217)  # a slow, steady estimator: never just above its round trip
    assert 2 * 0.0217 * 0.99 <= t.timeout() <= 0.06
    t.update(0.5)  # a spike widens it at once
    assert t.timeout() > 0.5
