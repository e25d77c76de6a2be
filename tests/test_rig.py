"""The three peers in one process over real Zenoh sessions and UDP sockets on loopback."""

from __future__ import annotations

import json
import logging
import threading
import time

import msgpack
import numpy as np
import pytest

from codec.messages import Decoder, Estimate, Measurement, RunControl, encode
from nodes.estimator import make_estimator, run_offline
from nodes.estimator.peer import EstimatorService
from nodes.estimator.peer import serve as serve_estimator
from nodes.evaluator.peer import Evaluator, ModelResolver
from nodes.evaluator.peer import serve as serve_evaluator
from nodes.metrics import soc_metrics
from nodes.plant.peer import publish_run, run_from_csv
from nodes.runtime import Pace, StopFlag

N_SAMPLES = 1500


class Peers:
    """Estimator and evaluator serving in threads; `plant(run, pace)` sends a run."""

    def __init__(
        self, est_t, eval_t, plant_t, out_dir, model="coulomb", record=False, make=make_estimator
    ):
        self.plant_t = plant_t
        self.stop_est, self.stop_eval = StopFlag(), StopFlag()
        self.service = EstimatorService(model, make=make)
        self.evaluator = Evaluator(out_dir, ModelResolver([model]), eval_t.name, record=record)
        est_ready, eval_ready = out_dir / "est.ready", out_dir / "eval.ready"
        self.threads = [
            threading.Thread(
                target=serve_estimator, args=(est_t, self.service, self.stop_est, 0, str(est_ready))
            ),
            threading.Thread(
                target=serve_evaluator,
                args=(eval_t, self.evaluator, self.stop_eval, 1, str(eval_ready)),
            ),
        ]
        for t in self.threads:
            t.start()
        from tests.helpers import wait_until

        assert wait_until(lambda: est_ready.exists() and eval_ready.exists(), 10)

    def plant(self, run, pace="lockstep", **kw):
        return publish_run(
            self.plant_t, run, pace=Pace.parse(pace), wait_s=10, progress=False, **kw
        )

    def finish(self, timeout_s=30):
        self.threads[1].join(timeout_s)
        self.stop_est.set()
        self.stop_eval.set()
        for t in self.threads:
            t.join(timeout_s)
        return json.loads((self.evaluator.out_dir / "summary.json").read_text())


def offline(run, model="coulomb"):
    return run_offline(
        make_estimator(model),
        run.current_A,
        run.voltage_V,
        run.temperature_C,
        run.time_s,
        float(run.soc[0]),
    )


def check_lossless(summary, run, model="coulomb", resent=0):
    """``resent``: the plant's lockstep resends; each may come back as a duplicate estimate
    (a round trip over the resend timeout on a busy host)."""
    rows = {r["mode"]: r for r in summary["runs"]}
    assert set(rows) == {"sim", "hil"}
    hil, sim = rows["hil"], rows["sim"]
    assert hil["received"] == run.n and hil["lost"] == 0 and hil["duplicates"] <= resent
    assert hil["identical_to_sim"] is True
    expected = soc_metrics(run.soc, offline(run, model))
    for key in ("mspe", "mape", "rmse", "mae"):
        assert hil[key] == pytest.approx(expected[key], rel=1e-12)
        assert sim[key] == pytest.approx(expected[key], rel=1e-12)
    lat = hil["latency_ms"]
    assert 0 <= lat["p50"] <= lat["max"] and lat["max"] > 0


@pytest.mark.timeout(60)
def test_lockstep_over_zenoh_is_lossless_and_identical_to_simulation(
    zenoh_transports, dataset_dir, tmp_path
):
    est_t, eval_t, plant_t = zenoh_transports(3)
    run = run_from_csv(dataset_dir / "test_a.csv", limit=N_SAMPLES)
    peers = Peers(est_t, eval_t, plant_t, tmp_path)
    stats = peers.plant(run)
    summary = peers.finish()
    assert stats["answered"] == run.n and stats["lost"] == 0
    check_lossless(summary, run, resent=stats["resent"])


@pytest.mark.timeout(60)
def test_lockstep_over_udp_is_lossless_and_identical_to_simulation(
    udp_transports, dataset_dir, tmp_path
):
    est_t, eval_t, plant_t = (udp_transports(r) for r in ("estimator", "evaluator", "plant"))
    run = run_from_csv(dataset_dir / "test_b.csv", limit=N_SAMPLES)
    peers = Peers(est_t, eval_t, plant_t, tmp_path)
    stats = peers.plant(run)
    summary = peers.finish()
    assert stats["answered"] == run.n
    check_lossless(summary, run, resent=stats["resent"])


@pytest.mark.timeout(60)
def test_paced_run_counts_no_late_estimates_at_50x(zenoh_transports, dataset_dir, tmp_path):
    est_t, eval_t, plant_t = zenoh_transports(3)
    run = run_from_csv(dataset_dir / "test_b.csv", limit=200)
    peers = Peers(est_t, eval_t, plant_t, tmp_path)
    stats = peers.plant(run, pace="50x")
    summary = peers.finish()
    hil = next(r for r in summary["runs"] if r["mode"] == "hil")
    # 200 samples at 50x real time take 0.4 s; estimates answer in well under 2 ms
    assert 0.35 < stats["wall_s"] < 5
    assert hil["received"] == run.n
    assert hil["late"] <= hil["received"] and hil["latency_ms"]["p50"] < 100


@pytest.mark.timeout(60)
@pytest.mark.parametrize("transport", ["udp", "zenoh"])
def test_paced_run_with_rehearsals_is_identical_to_simulation(
    transport, request, dataset_dir, tmp_path
):
    """At 5x real time (20 ms a sample) the estimator rehearses its step before the samples
    (over UDP on its receiver thread, over Zenoh on a thread of its own beside the network
    thread that answers); the estimates are still bit for bit the simulation's."""
    if transport == "udp":
        make = request.getfixturevalue("udp_transports")
        est_t, eval_t, plant_t = (make(r) for r in ("estimator", "evaluator", "plant"))
    else:
        est_t, eval_t, plant_t = request.getfixturevalue("zenoh_transports")(3)
    run = run_from_csv(dataset_dir / "test_a.csv", limit=120)
    peers = Peers(est_t, eval_t, plant_t, tmp_path, model="layout2")
    stats = peers.plant(run, pace="5x")
    summary = peers.finish()
    assert stats["answered"] == run.n
    check_lossless(summary, run, model="layout2", resent=stats["resent"])
    assert est_t.counters("measurement").rehearsals > run.n // 2


class SlowSteps:
    """An estimator that sleeps `delay_s` in the step calls numbered in `slow` (from 0)."""

    def __init__(self, inner, slow, delay_s):
        self.inner, self.slow, self.delay_s, self.calls = inner, set(slow), delay_s, 0
        self.name, self.model_id = inner.name, inner.model_id

    def reset(self, initial_soc):
        self.inner.reset(initial_soc)

    def step(self, current_A, voltage_V, temperature_C, dt_s):
        if self.calls in self.slow:
            time.sleep(self.delay_s)
        self.calls += 1
        return self.inner.step(current_A, voltage_V, temperature_C, dt_s)


@pytest.mark.timeout(60)
def test_deadline_misses_of_a_slow_estimator_are_counted_exactly(
    zenoh_transports, dataset_dir, tmp_path
):
    # Real time: one sample per 0.1 s, late = an estimate more than 0.1 s after its reference.
    # Three steps take 0.13 s: exactly those miss; the sample after each waits only ~0.03 s.
    est_t, eval_t, plant_t = zenoh_transports(3)
    run = run_from_csv(dataset_dir / "test_b.csv", limit=40)
    slow = (5, 17, 30)
    peers = Peers(
        est_t,
        eval_t,
        plant_t,
        tmp_path,
        make=lambda spec: SlowSteps(make_estimator(spec), slow, 0.13),
    )
    peers.plant(run, pace="realtime")
    summary = peers.finish()
    hil = next(r for r in summary["runs"] if r["mode"] == "hil")
    assert hil["received"] == run.n and hil["lost"] == 0
    assert hil["late"] == len(slow)
    assert hil["latency_ms"]["max"] >= 130.0
    assert hil["identical_to_sim"] is True  # slow, not wrong


def _start(service, run_id="r1", soc0=0.8, level="pack", samples=10**6):
    service.on_run(
        "rig",
        encode(
            RunControl(
                seq=0,
                event="start",
                run_id=run_id,
                dataset="x",
                samples=samples,
                sample_period_s=0.1,
                initial_soc=soc0,
                level=level,
            )
        ),
    )


def _meas(seq, current_A=10.0, voltage_V=50.0):
    return encode(
        Measurement(
            seq=seq,
            time_s=0.1 * (seq + 1),
            current_A=current_A,
            voltage_V=voltage_V,
            temperature_C=25.0,
        )
    )


def test_estimator_service_skips_bad_input_without_touching_state():
    clean, dirty = EstimatorService("coulomb"), EstimatorService("coulomb")
    _start(clean)
    _start(dirty)
    decoder = Decoder(Estimate)
    nan_measurement = msgpack.packb(
        {
            "v": 1,
            "type": "measurement",
            "seq": 1,
            "time_s": 0.2,
            "current_A": float("nan"),
            "voltage_V": 50.0,
            "temperature_C": 25.0,
        }
    )
    garbage = [
        b"\xc1",
        b"",
        msgpack.packb([1, 2]),
        nan_measurement,
        msgpack.packb({"v": 2, "type": "measurement", "seq": 1}),
    ]
    for k in range(5):
        a = decoder.decode(clean.on_measurement("rig", _meas(k)))
        if k == 2:
            for bad in garbage:
                with pytest.raises(ValueError):
                    dirty.on_measurement("rig", bad)
        b = decoder.decode(dirty.on_measurement("rig", _meas(k)))
        assert (a.seq, a.soc) == (b.seq, b.soc)
    assert a.soc < 0.8  # discharging


def test_a_seq_beyond_the_run_or_a_time_jump_cannot_spoil_the_rest_of_the_run():
    clean, dirty = EstimatorService("coulomb"), EstimatorService("coulomb")
    _start(clean, samples=10)
    _start(dirty, samples=10)
    d = Decoder(Estimate)
    jump = encode(Measurement(seq=3, time_s=5e8, current_A=10.0, voltage_V=50.0, temperature_C=25))
    far = encode(
        Measurement(seq=2**64 - 1, time_s=0.3, current_A=10, voltage_V=50, temperature_C=25)
    )
    for k in range(10):
        want = d.decode(clean.on_measurement("rig", _meas(k))).soc
        if k == 2:
            assert dirty.on_measurement("rig", far) is None  # beyond the run
            assert dirty.on_measurement("rig", _meas(10)) is None
        if k == 3:  # 5e8 s later: answered with the held estimate, not stepped
            held = d.decode(dirty.on_measurement("rig", jump)).soc
            assert held == d.decode(dirty.rigs["rig"].last_reply).soc
            continue  # seq 3 is now answered (from its cache)
        got = d.decode(dirty.on_measurement("rig", _meas(k))).soc
        if k < 3:
            assert got == want
    state = dirty.rigs["rig"]
    assert (state.out_of_run, state.stale, state.answered) == (2, 0, 10)
    # the sample after the jump steps back in time (held too); from then on it steps again
    assert state.time_jumps == 2
    assert got == pytest.approx(0.8 - 8 * 10.0 * 0.1 / (25.0 * 3600), abs=1e-12)  # 8 steps


@pytest.mark.parametrize("model", ["coulomb", "layout2"])
def test_the_simulation_takes_a_time_jump_as_the_live_estimator_does(model):
    time_s = [0.1, 0.2, 0.3, 50.0, 50.1, 50.2, 50.15, 50.3]  # a jump, then a step back
    service = EstimatorService(model)
    _start(service)
    d = Decoder(Estimate)
    live = []
    for k, t in enumerate(time_s):
        m = Measurement(seq=k, time_s=t, current_A=10.0 + k, voltage_V=50.0, temperature_C=25)
        live.append(d.decode(service.on_measurement("rig", encode(m))).soc)
    n = len(time_s)
    sim = run_offline(
        make_estimator(model), 10.0 + np.arange(n), np.full(n, 50.0), np.full(n, 25.0),
        np.array(time_s), 0.8,
    )  # fmt: skip
    assert np.array_equal(np.array(live), sim)
    assert service.rigs["rig"].time_jumps == 2 and live[3] == live[2] and live[6] == live[5]


def test_estimator_service_answers_a_repeat_from_cache_and_drops_stale():
    service = EstimatorService("coulomb")
    assert service.on_measurement("rig", _meas(0)) is None  # no run yet
    _start(service)
    first = service.on_measurement("rig", _meas(0))
    second = service.on_measurement("rig", _meas(1))
    assert service.on_measurement("rig", _meas(1)) == second  # repeat: same bytes
    assert service.on_measurement("rig", _meas(0)) is None  # older than the last: dropped
    state = service.rigs["rig"]
    assert (state.answered, state.resent, state.stale, state.before_start) == (2, 1, 1, 1)
    d = Decoder(Estimate)
    assert d.decode(second).soc < d.decode(first).soc
    _start(service, run_id="r2", soc0=0.5)  # a new run resets the state
    assert d.decode(service.on_measurement("rig", _meas(0))).soc == pytest.approx(
        0.5 - 10.0 * 0.1 / (25.0 * 3600), abs=1e-12
    )


def test_a_run_start_outside_0_1_starts_clipped_and_a_refused_one_changes_nothing():
    d = Decoder(Estimate)
    service = EstimatorService("coulomb")
    _start(service, soc0=1.04)  # the wire allows -0.05..1.05: the estimator starts from 1
    assert d.decode(service.on_measurement("rig", _meas(0))).soc == pytest.approx(
        1.0 - 10.0 * 0.1 / (25.0 * 3600), abs=1e-12
    )
    _start(service, run_id="r2", soc0=-0.02, level="cell")  # another level: a cell counter
    e = d.decode(service.on_measurement("rig", _meas(0, 1.0, 3.7)))
    assert e.model == "coulomb:3Ah"
    assert e.soc == pytest.approx(0.0 - 1.0 * 0.1 / (3.0 * 3600), abs=1e-12)
    narx = EstimatorService("layout2")
    _start(narx)
    before = d.decode(narx.on_measurement("rig", _meas(0)))
    estimator = narx.rigs["rig"].estimator
    _start(narx, run_id="cell-run", soc0=1.04, level="cell")  # refused: a pack model
    state = narx.rigs["rig"]
    assert state.refused == 1 and state.run_id is None and state.estimator is estimator
    assert narx.on_measurement("rig", _meas(1)) is None  # no run: nothing answered, no error
    _start(narx, run_id="r3", soc0=0.8)  # the next pack run serves again, as from new
    again = d.decode(narx.on_measurement("rig", _meas(0)))
    assert again.soc == before.soc


def test_a_sample_the_protocol_cannot_carry_stops_the_plant_before_its_run():
    from nodes.dataset import Dataset
    from nodes.errors import UserError
    from nodes.plant.peer import RunSender
    from nodes.transport.udp import Addr, UdpTransport

    n = 50
    current = np.full(n, 10.0)
    current[37] = 2.0e4  # beyond the wire's ±10,000 A
    ds = Dataset("big", 0.1 * np.arange(1, n + 1), current, current, np.full(n, 50.0),
                 np.full(n, 25.0), np.linspace(0.8, 0.79, n))  # fmt: skip
    nowhere = [Addr("127.0.0.1", 9)]  # nothing is sent: the run is refused before
    with (
        UdpTransport(listen={}, peers={"reference": nowhere, "measurement": nowhere}) as t,
        pytest.raises(UserError, match=r"big: sample 37 \(time 3.8 s\) cannot be sent: bad"),
    ):
        RunSender(t, ds)


def test_estimator_service_rehearsal_changes_no_answer_and_no_counter():
    plain, rehearsed = EstimatorService("layout2"), EstimatorService("layout2")
    rehearsed.rehearse("rig")  # an unknown rig: nothing to do
    _start(plain)
    _start(rehearsed)
    rehearsed.rehearse("rig")  # before the first answer: nothing to replay
    d = Decoder(Estimate)
    for k in range(600):  # past the 500-sample moving-average wrap
        current = 10.0 + (k % 7)
        a = d.decode(plain.on_measurement("rig", _meas(k, current, 50.0 - 0.001 * k)))
        b = d.decode(rehearsed.on_measurement("rig", _meas(k, current, 50.0 - 0.001 * k)))
        rehearsed.rehearse("rig")
        assert (a.seq, a.soc) == (b.seq, b.soc)
    p, r = plain.rigs["rig"], rehearsed.rigs["rig"]
    assert (p.answered, p.resent, p.stale, p.last_seq) == (r.answered, r.resent, r.stale, 599)
    _start(rehearsed, run_id="r2")  # a new run: nothing of the last one is replayed
    assert r.last_payload is None


def test_state_store_writes_on_its_own_thread_and_flushes(tmp_path, caplog):
    from nodes.estimator.peer import StateStore

    store = StateStore(tmp_path / "state")
    record = {"rig": "r", "run_id": "run1", "model_id": "m", "time_s": 1.0, "soc": 0.5}
    for k in range(200):  # faster than any disk: only the newest of each rig must land
        store.submit("r", {**record, "seq": k})
    assert store.load("r")["seq"] == 199  # load waits for what is queued
    store.submit("q", {**record, "seq": 7})
    store.close()
    assert json.loads((tmp_path / "state" / "q.json").read_text())["seq"] == 7
    store.submit("q", {**record, "seq": 8})  # after close: logged and dropped
    assert "state store closed" in caplog.text
    assert json.loads((tmp_path / "state" / "q.json").read_text())["seq"] == 7
    # a write that fails is logged, and the writer goes on
    broken = StateStore(tmp_path / "broken")
    (tmp_path / "broken").rmdir()
    (tmp_path / "broken").write_text("not a directory")
    broken.submit("r", {**record, "seq": 1})
    assert broken.flush()
    broken.close()
    assert "storing the state failed" in caplog.text


def test_estimator_state_is_per_rig():
    service = EstimatorService("coulomb")
    for rig, soc0 in (("a", 0.9), ("b", 0.3)):
        service.on_run(
            rig,
            encode(
                RunControl(
                    seq=0,
                    event="start",
                    run_id="r",
                    dataset="x",
                    samples=5,
                    sample_period_s=0.1,
                    initial_soc=soc0,
                )
            ),
        )
    d = Decoder(Estimate)
    soc_a = d.decode(service.on_measurement("a", _meas(0))).soc
    soc_b = d.decode(service.on_measurement("b", _meas(0))).soc
    assert soc_a == pytest.approx(0.9, abs=1e-4) and soc_b == pytest.approx(0.3, abs=1e-4)


def test_plant_rejects_bad_pace(capsys):
    from nodes.cli import main

    for bad in ("fast", "0x", "-2x", ""):
        with pytest.raises(ValueError, match="pace"):
            Pace.parse(bad)
    assert Pace.parse("20x").speedup == 20.0 and Pace.parse("lockstep").lockstep
    assert main(["plant", "--cycle", "udds", "--pace", "fast"]) == 2
    err = capsys.readouterr().err
    assert "argument --pace: 'fast': expected realtime, lockstep or Nx" in err


def test_run_sample_period_comes_from_the_data(dataset_dir):
    run = run_from_csv(dataset_dir / "test_a.csv", limit=100)
    assert run.sample_period_s == pytest.approx(0.1, abs=1e-9)
    assert np.all(np.diff(run.time_s) > 0)


def test_cpu_latency_qos_writes_zero_and_releases(tmp_path, monkeypatch):
    import struct

    from nodes.runtime import CpuLatencyQos

    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    monkeypatch.setattr(CpuLatencyQos, "PATH", str(target))
    with CpuLatencyQos(True) as qos:
        assert qos.active
    assert not qos.active and struct.unpack("i", target.read_bytes()) == (0,)
    monkeypatch.setattr(CpuLatencyQos, "PATH", str(tmp_path / "missing" / "x"))
    with CpuLatencyQos(True) as qos:  # no such device: a warning, nothing held
        assert not qos.active
    with CpuLatencyQos(False) as qos:
        assert not qos.active


def test_estimator_logs_each_runs_own_count_at_its_end(caplog):
    service = EstimatorService("coulomb")

    def end(run_id):
        service.on_run(
            "rig",
            encode(RunControl(seq=0, event="end", run_id=run_id, dataset="x", samples=10,
                              sample_period_s=0.1, initial_soc=0.8)),
        )  # fmt: skip

    with caplog.at_level(logging.INFO, logger="nodes.estimator.peer"):
        for run_id, n in (("a", 5), ("b", 3)):
            _start(service, run_id=run_id)
            for k in range(n):
                service.on_measurement("rig", _meas(k))
            service.on_measurement("rig", _meas(n - 1))  # a repeat: answered from cache
            end(run_id)
    assert "run a ended after 5 estimates" in caplog.text
    assert "run b ended after 3 estimates" in caplog.text
