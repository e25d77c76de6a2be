"""Generated C (`soc-hil export-c`): compiled with the system cc, against the Python runtime.

- replay over all of test A and B equals the runtime to ≤ 1e-9, and bit for bit a scalar
  reference of the same arithmetic with libm's tanh (sequential sums, ``math.tanh``);
- the wire decoder accepts and rejects exactly what ``codec.Decoder`` does, values bit for bit;
- the C estimator peer over real UDP sockets: canonical estimate bytes, resends, stale samples,
  hostile datagrams, strangers, a run of the other level;
- a lockstep HIL run (plant and evaluator as subprocesses) with the C estimator: nothing lost.
"""

from __future__ import annotations

import contextlib
import json
import math
import platform
import random
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from codec import DecodeError, Decoder, Estimate, Measurement, RunControl, encode
from nodes.dataset import load_csv, sample_dt_s
from nodes.estimator import make_estimator, run_offline
from nodes.estimator.export_c import build, build_estimator, find_cc, write_sources
from nodes.estimator.narx import NarxEstimator
from nodes.launcher import Peer
from nodes.transport import free_udp_port_base

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(find_cc() is None, reason="no C compiler (cc) on this machine"),
]

ROOT = Path(__file__).resolve().parents[1]
MEASURED = ROOT / "tests" / "data" / "lg_hg2_551_US06_excerpt.csv"


@pytest.fixture(scope="module")
def programs(tmp_path_factory) -> dict[str, Path]:
    """spec -> built soc_hil_estimator (both NARX pack layouts, a cell model, coulomb)."""
    out = {}
    cc = find_cc()
    for spec in ("layout1", "layout2", "lg_hg2_layout1", "coulomb"):
        d = tmp_path_factory.mktemp(f"c_{spec}")
        write_sources(build_estimator(spec, "pack", None), d)
        out[spec] = build(d, cc)
    fast = tmp_path_factory.mktemp("c_layout2_fast")
    write_sources(build_estimator("layout2", "pack", None), fast)
    out["layout2_fast"] = build(fast, cc, fast_tanh=True)
    return out


def replay(program: Path, csv: Path, *extra: str) -> np.ndarray:
    proc = subprocess.run(
        [str(program), "--replay", str(csv), *extra], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    return np.array([float(x) for x in proc.stdout.split()])


def scalar_reference(est: NarxEstimator, ds) -> np.ndarray:
    """The runtime's step with the network evaluated as the C does it: sums in index order and
    libm's tanh (``math.tanh``) instead of BLAS and numpy's tanh kernels."""
    W1, b1, W2 = est._W1.tolist(), est._b1.tolist(), est._W2.tolist()

    def forward(z) -> float:
        out = 0.0
        for h in range(len(W1)):
            a = 0.0
            for w, x in zip(W1[h], z, strict=True):
                a += w * x
            out += math.tanh(a + b1[h]) * W2[h]
        return out

    # the regressors the runtime builds are observed through its z buffer: step it, then
    # recompute the network output from the same z and the previous output history
    est.reset(float(ds.soc[0]))
    out = np.empty(ds.n)
    rows = zip(
        ds.current_A.tolist(),
        ds.voltage_V.tolist(),
        ds.temperature_C.tolist(),
        sample_dt_s(ds.time_s).tolist(),
        strict=True,
    )
    for k, (i, v, t, dt) in enumerate(rows):
        est.step(i, v, t, dt)
        ys = forward(est._z.tolist()) + est._b2
        est._yhist[0] = ys  # replace the runtime's output by the scalar one, fed back alike
        est._soc = (ys + 1.0) * ((est._ymax - est._ymin) / 2.0) + est._ymin
        out[k] = est._soc
    return out


@pytest.mark.parametrize("layout", ["layout1", "layout2"])
@pytest.mark.parametrize("name", ["test_a", "test_b"])
def test_replay_equals_the_python_runtime(programs, datasets, dataset_dir, layout, name):
    ds = datasets[name]
    py = run_offline(
        make_estimator(layout), ds.current_A, ds.voltage_V, ds.temperature_C, ds.time_s, ds.soc[0]
    )
    c = replay(programs[layout], dataset_dir / f"{name}.csv")
    assert c.shape == py.shape == (ds.n,)
    assert np.max(np.abs(c - py)) <= 1e-9
    # the same arithmetic with the same libm: bit for bit
    ref = scalar_reference(make_estimator(layout), ds)
    np.testing.assert_array_equal(c, ref, err_msg=f"libc {platform.libc_ver()}")
    # the fast tanh stays as close to the runtime
    fast = replay(programs["layout2_fast"], dataset_dir / f"{name}.csv")
    if layout == "layout2":
        assert np.max(np.abs(fast - py)) <= 1e-9


def test_coulomb_replay_is_bit_for_bit(programs, datasets, dataset_dir):
    ds = datasets["test_b"]
    py = run_offline(
        make_estimator("coulomb"), ds.current_A, ds.voltage_V, ds.temperature_C, ds.time_s, 0.55
    )
    c = replay(programs["coulomb"], dataset_dir / "test_b.csv", "--initial-soc", "0.55")
    np.testing.assert_array_equal(c, py)


def test_cell_model_replays_the_estimates_file_of_evaluate(programs, tmp_path):
    """Irregular measured steps, dt-weighted current and a sensor offset, through the file of
    ``soc-hil evaluate --estimates-out``."""
    out = tmp_path / "est.csv"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "nodes.cli",
            "evaluate",
            "--model",
            "lg_hg2_layout1",
            "--data",
            str(MEASURED),
            "--current-offset-A",
            "0.03",
            "--estimates-out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    cols = np.genfromtxt(out, delimiter=",", names=True)
    ds = load_csv(MEASURED)
    assert cols.size == ds.n
    np.testing.assert_array_equal(cols["current_A"], ds.current_A + 0.03)
    np.testing.assert_array_equal(cols["dt_s"], sample_dt_s(ds.time_s))
    c = replay(programs["lg_hg2_layout1"], out)
    assert np.max(np.abs(c - cols["soc_estimate"])) <= 1e-9


def test_replay_errors_name_the_problem(programs, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,current_A,voltage_V\n0,1,50\n")
    proc = subprocess.run(
        [str(programs["layout2"]), "--replay", str(bad)], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "no column temperature_C" in proc.stderr
    proc = subprocess.run([str(programs["layout2"]), "--frobnicate", "1"], capture_output=True)
    assert proc.returncode == 2 and b"unknown option --frobnicate" in proc.stderr
    proc = subprocess.run([str(programs["layout2"]), "--frobnicate"], capture_output=True)
    assert proc.returncode == 2 and b"unknown option --frobnicate" in proc.stderr
    head = "time_s,current_A,voltage_V,temperature_C,soc,dt_s\n"
    for rows, needle in (
        ("", "has no data rows"),  # was a crash
        ("0.1,1,50,25,0.8,0.1\n0.2,nan,50,25,0.8,0.1\n", "row 2: current_A is not finite"),
        ("0.1,1,50,25,0.8,0.1\n0.1,1,50,25,0.8,0.1\n", "row 2: time_s does not increase"),
        ("0.1,1,50,25,0.8,0.1\n0.2,1,50,25,0.8,0\n", "row 2: dt_s must be > 0"),
        ("0.1,1,3.7,25,0.8,0.1\n0.2,1,3.7,25,0.8,0.1\n", "a cell-level file and model layout2"),
    ):
        bad.write_text(head + rows)
        for mode in ("--replay", "--bench"):
            proc = subprocess.run(
                [str(programs["layout2"]), mode, str(bad)], capture_output=True, text=True
            )
            assert proc.returncode == 2 and needle in proc.stderr, (rows, proc.stderr)
    gap = "".join(f"{0.1 * k:.1f},1,50,25,0.8\n" for k in range(1, 6)) + "9.0,1,50,25,0.8\n"
    bad.write_text("time_s,current_A,voltage_V,temperature_C,soc\n" + gap)  # as the Python reader
    proc = subprocess.run([str(programs["layout2"]), "--replay", str(bad)], capture_output=True)
    assert proc.returncode == 2 and b"row 6: a gap of 8.5" in proc.stderr, proc.stderr
    for extra, needle in (
        (["--udp-port-base", "47100"], b"--udp-port-base is an option of the UDP peer"),
        (["--replay", str(bad)], b"--replay given twice"),
    ):
        proc = subprocess.run(
            [str(programs["layout2"]), "--replay", str(bad), *extra], capture_output=True
        )
        assert proc.returncode == 2 and needle in proc.stderr, proc.stderr
    for flag, value in (("--runs", "1.5"), ("--runs", "1e30"), ("--udp-port-base", "47100.9"),
                        ("--rig", "a/b")):  # fmt: skip
        proc = subprocess.run([str(programs["layout2"]), flag, value], capture_output=True)
        assert proc.returncode == 2 and f"bad {flag} {value}".encode() in proc.stderr


def test_replay_reads_columns_by_position_with_an_unnamed_index(programs, dataset_dir, tmp_path):
    """A CSV written with an index column (pandas' to_csv): the header starts with an empty
    name, and every column is found where it is."""
    rows = (dataset_dir / "test_a.csv").read_text().splitlines()[:501]
    indexed = tmp_path / "indexed.csv"
    indexed.write_text("\n".join(f"{'' if k == 0 else k - 1},{r}" for k, r in enumerate(rows)))
    plain = tmp_path / "plain.csv"
    plain.write_text("\n".join(rows) + "\n")
    np.testing.assert_array_equal(
        replay(programs["layout2"], indexed), replay(programs["layout2"], plain)
    )


# --- the wire decoder --------------------------------------------------------------------------


def _corpus(rng: random.Random) -> list[bytes]:
    """Valid messages in many msgpack encodings, invalid ones of every rule, and mutations."""
    good_m = [
        encode(Measurement(7, 0.7, -12.5, 50.25, 25.0)),
        encode(Measurement(2**64 - 1, 1e9, 1e-300, 0.0, -273.15)),
    ]
    good_r = [
        encode(RunControl(0, "start", "r1", "test_a", 100, 0.1, 0.8)),
        encode(RunControl(3, "end", "x" * 128, "", 0, 3600.0, 0.0, "cell")),
    ]
    base_m = {"v": 1, "type": "measurement", "seq": 1, "time_s": 0.1}
    base_m |= {"current_A": 3.0, "voltage_V": 48.0, "temperature_C": 25.0}
    base_r = {"v": 1, "type": "run", "seq": 0, "event": "start", "run_id": "r", "dataset": "d"}
    base_r |= {"samples": 1, "sample_period_s": 0.1, "initial_soc": 0.5}
    maps = []
    for base in (base_m, base_r):
        maps.append(base)
        maps.append(dict(reversed(base.items())))
        for k in base:
            maps.append({kk: vv for kk, vv in base.items() if kk != k})  # each field missing
            for bad in (
                None,
                True,
                "3",
                b"3",
                -1,
                2**64 - 1,
                1.5,
                float("nan"),
                float("inf"),
                1e300,
                -1e300,
                [1],
                {"a": 1},
                "",
                "x" * 129,
                "é",
                "\x01",
                0,
                2,
            ):
                maps.append(base | {k: bad})
        maps.append(base | {"extra": [1, {"k": b"b", "n": None}], b"bin": 1.0})
        maps.append(base | {"extra": msgpack.ExtType(5, b"abc")})
        maps.append(base | {"level": "cell"} | {"level": "pack"})
        maps.append(base | {"level": "bus"})
        maps.append(base | {"type": "estimate"})
        maps.append(base | {"type": "nope"})
        maps.append(base | {"v": 1.0})
    out = list(good_m + good_r)
    for m in maps:
        out.append(msgpack.packb(m, use_bin_type=True))
        with contextlib.suppress(OverflowError):  # float32 on the wire where the values fit
            out.append(msgpack.packb(m, use_bin_type=True, use_single_float=True))
    ts = msgpack.Timestamp(1, 5).to_bytes()
    with_t = msgpack.packb(base_m | {"t": 0})[:-1]  # ends with the key "t": its value follows
    out += [
        b"",
        b"\xc1",
        b"\x93\x01\x02\x03",
        b"\x81\x01\x02",  # int map key
        good_m[0] + b"\x00",  # extra data
        with_t + b"\xd7\xff" + ts,  # a timestamp (ext -1)
        with_t + b"\xc7\x05\xff" + b"\x00" * 5,  # a timestamp of a bad length
        with_t + b"\xd7\xff" + b"\xff" * 8,  # nanoseconds ≥ 1e9
        msgpack.packb(base_m)[:-1] + b"\xd9\x01\xff",  # non-UTF-8 string value
        b"\x81\xa1\xff\x01",  # non-UTF-8 key
        msgpack.packb(base_m | {"n": {1: 2}}),  # int key in a nested map
        struct.pack(">B", 0x88) + msgpack.packb(base_m)[1:] + b"\xa1v\x02",  # duplicate v, last
    ]
    for seed_msg in good_m + good_r:
        for cut in range(len(seed_msg)):
            out.append(seed_msg[:cut])
        for _ in range(300):
            b = bytearray(seed_msg)
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            out.append(bytes(b))
    out += [rng.randbytes(rng.randint(0, 64)) for _ in range(300)]
    return out


def _python_view(msg) -> str:
    if isinstance(msg, Measurement):
        return (
            f"ok measurement seq={msg.seq} time_s={msg.time_s!r} current_A={msg.current_A!r} "
            f"voltage_V={msg.voltage_V!r} temperature_C={msg.temperature_C!r}"
        )
    return (
        f"ok run seq={msg.seq} event={msg.event} run_id={msg.run_id} dataset={msg.dataset} "
        f"samples={msg.samples} sample_period_s={msg.sample_period_s!r} "
        f"initial_soc={msg.initial_soc!r} level={msg.level}"
    )


def _normalise(line: str) -> str:
    """C's %.17g floats as Python reprs, so both views compare as text."""
    parts = []
    for item in line.split(" "):
        key, eq, value = item.partition("=")
        if eq and key in (
            "time_s",
            "current_A",
            "voltage_V",
            "temperature_C",
            "sample_period_s",
            "initial_soc",
        ):
            value = repr(float(value))
        parts.append(key + eq + value)
    return " ".join(parts)


@pytest.mark.parametrize("stream", ["measurement", "run"])
def test_decoder_accepts_and_rejects_like_python(programs, stream):
    corpus = _corpus(random.Random(11))
    proc = subprocess.run(
        [str(programs["layout2"]), "--decode", stream],
        input="".join(p.hex() + "\n" for p in corpus),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == len(corpus)
    decoder = Decoder(Measurement if stream == "measurement" else RunControl)
    accepted = 0
    for payload, line in zip(corpus, lines, strict=True):
        try:
            expected = _python_view(decoder.decode(payload))
        except DecodeError:
            assert line.startswith("error: "), (payload.hex(), line)
            continue
        accepted += 1
        assert _normalise(line) == expected, payload.hex()
    assert accepted > 50  # the corpus exercises both sides


# --- the UDP peer ------------------------------------------------------------------------------


class CPeer:
    """The C estimator peer on port base ``base``, our sockets as the plant and the evaluator."""

    def __init__(self, program: Path, base: int, tmp: Path, *extra: str) -> None:
        self.base = base
        self.evaluator = self._bind(base + 11)
        self.plant = self._bind(base + 20)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.bind(("127.0.0.1", 0))
        ready = tmp / f"ready-{base}"
        self.proc = subprocess.Popen(
            [str(program), "--udp-port-base", str(base), "--ready-file", str(ready), *extra],
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 10
        while not ready.exists():
            assert self.proc.poll() is None, self.proc.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.01)

    @staticmethod
    def _bind(port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", port))
        s.settimeout(2.0)
        return s

    def run(self, msg: RunControl) -> None:
        self.tx.sendto(encode(msg), ("127.0.0.1", self.base + 1))

    def send(self, payload: bytes, sock: socket.socket | None = None) -> None:
        (sock or self.tx).sendto(payload, ("127.0.0.1", self.base))

    def reply(self, timeout_s: float = 2.0) -> bytes | None:
        self.plant.settimeout(timeout_s)
        try:
            data = self.plant.recv(2048)
        except TimeoutError:
            return None
        assert self.evaluator.recv(2048) == data  # the estimate goes to both
        return data

    def stop(self) -> dict:
        self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=10)
        assert self.proc.returncode == 0, err
        line = next(ln for ln in err.splitlines() if "estimator done:" in ln)
        return json.loads(line.split("estimator done:", 1)[1])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for s in (self.evaluator, self.plant, self.tx):
            s.close()


@pytest.fixture
def c_peer(programs, tmp_path):
    peers = []

    def start(spec: str = "layout2", *extra: str) -> CPeer:
        p = CPeer(programs[spec], free_udp_port_base(), tmp_path, *extra)
        peers.append(p)
        return p

    yield start
    for p in peers:
        p.close()


def _hostile(rng: random.Random) -> list[bytes]:
    # an empty datagram is a subscriber probe, not a message
    return [p for p in _corpus(rng) if p and not _decodes(p)][:3000]


def _decodes(payload: bytes) -> bool:
    try:
        Decoder(Measurement).decode(payload)
    except DecodeError:
        return False
    return True


def test_udp_peer_answers_like_the_python_estimator(c_peer, datasets):
    ds = datasets["test_a"].head(400)
    peer = c_peer("layout2")
    ref = make_estimator("layout2")
    ref.reset(0.8)
    peer.run(RunControl(0, "start", "run-c", "test_a", ds.n + 3, 0.1, 0.8))
    time.sleep(0.05)
    dt = sample_dt_s(ds.time_s)
    hostile = _hostile(random.Random(3))
    dec = Decoder(Estimate)
    for k in range(ds.n):
        m = Measurement(
            k,
            float(ds.time_s[k]),
            float(ds.current_A[k]),
            float(ds.voltage_V[k]),
            float(ds.temperature_C[k]),
        )
        if k == 100:  # garbage in the middle of the run touches nothing
            for p in hostile:
                peer.send(p)
        peer.send(encode(m))
        data = peer.reply()
        assert data is not None, f"no answer to seq {k}"
        est = dec.decode(data)
        # canonical bytes, as the Python encoder writes them
        assert data == encode(est)
        assert (est.seq, est.time_s, est.model) == (k, m.time_s, ref.model_id)
        py = ref.step(m.current_A, m.voltage_V, m.temperature_C, 0.1 if k == 0 else dt[k])
        assert abs(est.soc - py) <= 1e-12
        if k == 200:  # a lockstep resend is answered from cache; an older sample is dropped
            peer.send(encode(m))
            assert peer.reply() == data
            peer.send(encode(Measurement(k - 1, 0.0, 0.0, 50.0, 25.0)))
            assert peer.reply(timeout_s=0.2) is None
            # a seq beyond the run is dropped (it would make the rest of the run stale)
            peer.send(encode(Measurement(ds.n + 3, 0.0, 0.0, 50.0, 25.0)))
            assert peer.reply(timeout_s=0.2) is None
    # a time jump is answered with the held estimate, and so is the sample after it (back in
    # time); the next steps again: as the Python peer does
    t = float(ds.time_s[-1])
    socs = []
    for seq, time_s in ((ds.n, 5e8), (ds.n + 1, t + 0.1), (ds.n + 2, t + 0.2)):
        peer.send(encode(Measurement(seq, time_s, 10.0, 50.0, 25.0)))
        socs.append(dec.decode(peer.reply()).soc)
    assert socs[0] == socs[1] == est.soc != socs[2]
    stats = peer.stop()
    assert stats["answered"] == ds.n + 3
    assert stats["resent"] == 1 and stats["stale"] == 1
    assert stats["out_of_run"] == 1 and stats["time_jumps"] == 2
    assert stats["malformed"] + stats["oversized"] == len(hostile) > 1000


def test_udp_peer_filters_sources_and_refuses_the_other_level(c_peer, programs):
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    allowed = sink.getsockname()[1]
    peer = c_peer("layout2", "--udp-peer", f"measurement=127.0.0.1:{allowed}")
    peer.run(RunControl(0, "start", "cell-run", "x", 10, 1.0, 0.5, "cell"))
    time.sleep(0.05)
    peer.send(encode(Measurement(0, 0.0, 1.0, 3.7, 25.0)), sink)
    assert peer.reply(timeout_s=0.3) is None  # refused: a pack model, a cell run
    peer.run(RunControl(1, "start", "pack-run", "x", 10, 0.1, 0.5))
    time.sleep(0.05)
    peer.send(encode(Measurement(0, 0.0, 1.0, 50.0, 25.0)))  # from a stranger's port
    assert peer.reply(timeout_s=0.3) is None
    peer.send(encode(Measurement(0, 0.0, 1.0, 50.0, 25.0)), sink)
    assert peer.reply() is not None
    stats = peer.stop()
    sink.close()
    assert stats["refused_runs"] == 1 and stats["strangers"] == 1
    assert stats["before_start"] == 1 and stats["answered"] == 1


@pytest.mark.timeout(180)
def test_lockstep_hil_over_udp_with_the_c_estimator(programs, dataset_dir, tmp_path):
    base = free_udp_port_base()
    out = tmp_path / "run"
    udp = ["--transport", "udp", "--udp-port-base", str(base)]
    logs = tmp_path / "logs"
    evaluator = Peer(
        "evaluator", ["--out", str(out), "--runs", "1", "--model", "layout2", *udp], log_dir=logs
    )
    estimator = Peer(
        "estimator",
        ["--udp-port-base", str(base), "--runs", "1"],
        log_dir=logs,
        program=[str(programs["layout2"])],
    )
    try:
        evaluator.wait_ready()
        estimator.wait_ready()
        plant_args = ["--data", str(dataset_dir / "test_a.csv"), "--pace", "lockstep",
                      "--limit", "2000", "--no-progress",
                      "--stats-json", str(tmp_path / "plant.json"), *udp]  # fmt: skip
        plant = Peer("plant", plant_args, log_dir=logs)
        assert plant.wait(120) == 0, plant.tail()
        assert evaluator.wait(60) == 0, evaluator.tail()
        assert estimator.wait(10) == 0, estimator.tail()
    finally:
        for peer in (evaluator, estimator):
            peer.stop()
    rows = json.loads((out / "summary.json").read_text())["runs"]
    sim = next(r for r in rows if r["mode"] == "sim")
    hil = next(r for r in rows if r["mode"] == "hil")
    assert (hil["received"], hil["lost"]) == (2000, 0)
    # a round trip over the 20 ms resend floor on a busy host comes back as a duplicate
    assert hil["duplicates"] <= json.loads((tmp_path / "plant.json").read_text())["resent"]
    assert hil["model"] == make_estimator("layout2").model_id
    assert hil["max_abs_diff_to_sim"] <= 1e-9
    for metric in ("mape", "rmse", "mspe", "mae"):
        assert hil[metric] == pytest.approx(sim[metric], rel=1e-9, abs=1e-15)


@pytest.mark.timeout(180)
def test_demo_runs_the_generated_estimator_in_the_loop(programs, dataset_dir, tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "nodes.cli", "demo", "--transport", "udp", "--layouts",
           "layout1", "--estimator-program", f"layout1={programs['layout1']}", "--data-dir",
           str(dataset_dir), "--limit", "1500", "--out", str(out), "--no-report"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=170)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads((out / "summary.json").read_text())["runs"]
    hil = [r for r in rows if r["mode"] == "hil"]
    assert len(hil) == 2
    for r in hil:
        assert (r["received"], r["lost"]) == (1500, 0)
        assert r["max_abs_diff_to_sim"] <= 1e-9
    # a program of another model is refused before anything starts
    wrong = [
        *cmd[:6],
        "--layouts",
        "layout2",
        "--estimator-program",
        f"layout2={programs['layout1']}",
    ]
    proc = subprocess.run(wrong, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "it is the estimator layout1:" in proc.stderr and "not layout2:" in proc.stderr
