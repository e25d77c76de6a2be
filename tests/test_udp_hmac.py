"""Raw UDP with a shared key (--udp-key-file): every datagram carries an HMAC-SHA256 tag and a
keyed receiver drops what is untagged or wrongly tagged. Real sockets on loopback."""

from __future__ import annotations

import hashlib
import hmac
import json
import socket
import threading
from pathlib import Path

import pytest

from codec import MAX_PAYLOAD_BYTES, Decoder, Estimate, Measurement, RunControl, encode
from nodes import cli
from nodes.launcher import LocalRig, Peer
from nodes.transport import UDP_PORT_OFFSETS, udp_defaults
from nodes.transport.udp import TAG_BYTES, Addr, UdpTransport, read_key_file
from tests.helpers import Inbox, wait_until

pytestmark = pytest.mark.timeout(30)

KEY = b"k" * 32
M0 = Measurement(0, 0.0, 12.5, 50.1, 25.0)


def _tag(key: bytes, payload: bytes) -> bytes:
    return hmac.new(key, payload, hashlib.sha256).digest()


def send_raw(data: bytes, target: Addr) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, (target.host, target.port))


def _pair(udp_base: int, plant_key: bytes | None, estimator_key: bytes | None):
    """A plant sending measurements only to an estimator (their one-machine defaults)."""
    listen, peers = udp_defaults("plant", udp_base)
    est_listen, est_peers = udp_defaults("estimator", udp_base)
    peers["measurement"] = [est_listen["measurement"]]
    plant = UdpTransport(listen, peers, key=plant_key)
    estimator = UdpTransport(est_listen, est_peers, key=estimator_key)
    return plant, estimator


def test_tagged_round_trip_and_wire_format(udp_base):
    plant, estimator = _pair(udp_base, KEY, KEY)
    with plant, estimator:
        got = Inbox(Decoder(Measurement))
        estimator.subscribe("measurement", got)
        assert plant.wait_for_subscribers("measurement", 5)  # tagged probes, tagged answers
        big = Estimate(1, 0.0, 0.5, "m" * 128, 1.0)
        plant.publisher("measurement").put(encode(M0))
        assert got.wait(1)
        assert got.messages == [M0]
        c = estimator.counters("measurement")
        assert (c.received, c.bad_tag) == (1, 0) and c.probes >= 1
        # what goes on the wire: payload || HMAC-SHA256(key, payload)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sniff:
            sniff.bind(("127.0.0.1", 0))
            probe = UdpTransport(peers={"estimate": [Addr(*sniff.getsockname())]}, key=KEY)
            with probe:
                probe.publisher("estimate").put(encode(big))
                sniff.settimeout(5)
                data = sniff.recv(4096)
        assert data == encode(big) + _tag(KEY, encode(big))
        assert len(data) == len(encode(big)) + TAG_BYTES == len(encode(big)) + 32


def test_a_full_size_message_and_its_tag_fit_the_receiver(udp_base):
    plant, estimator = _pair(udp_base, KEY, KEY)
    with plant, estimator:
        seen: list[bytes] = []
        estimator.subscribe("measurement", seen.append)
        target = estimator.bound_address("measurement")
        full = b"\x01" * MAX_PAYLOAD_BYTES
        plant.publisher("measurement").put(full)  # 1024 + 32 bytes on the wire
        over = b"\x02" * (MAX_PAYLOAD_BYTES + 1)
        send_raw(over + _tag(KEY, over), target)
        send_raw(b"\x03" * 60_000, target)
        with pytest.raises(ValueError, match="exceeds"):
            plant.publisher("measurement").put(over)
        c = estimator.counters("measurement")
        assert wait_until(lambda: len(seen) == 1 and c.oversized == 2), c
        assert seen == [full] and c.bad_tag == 0


@pytest.mark.parametrize(
    ("sender_key", "why"), [(b"w" * 32, "wrong key"), (None, "untagged sender")]
)
def test_a_keyed_receiver_drops_and_counts_bad_tags(udp_base, sender_key, why):
    plant, estimator = _pair(udp_base, sender_key, KEY)
    with plant, estimator:
        got = Inbox(Decoder(Measurement))
        estimator.subscribe("measurement", got)
        target = estimator.bound_address("measurement")
        # its probes are not answered: a peer with the wrong key fails at start-up
        assert plant.wait_for_subscribers("measurement", 0.3) is False, why
        for i in range(5):
            plant.publisher("measurement").put(encode(Measurement(i, 0.0, 1.0, 48.0, 25.0)))
        payload = encode(M0)
        send_raw(payload + _tag(KEY, payload)[:-1] + b"\x00", target)  # one bit of the tag off
        send_raw(b"\x00" * 7, target)  # shorter than a tag
        send_raw(payload + _tag(KEY, payload), target)  # the right key: accepted
        assert got.wait(1)
        c = estimator.counters("measurement")
        assert wait_until(lambda: c.bad_tag >= 5 + 2), c
        assert got.messages == [M0] and c.received == 1 and c.rejected == 0
        assert c.probes == 0  # the untagged or wrongly tagged probes were dropped as bad tags


def test_a_tagged_datagram_to_an_unkeyed_receiver_is_rejected_by_the_codec(udp_base):
    plant, estimator = _pair(udp_base, KEY, None)
    with plant, estimator:
        got = Inbox(Decoder(Measurement))
        estimator.subscribe("measurement", got)
        plant.publisher("measurement").put(encode(M0))
        c = estimator.counters("measurement")
        assert wait_until(lambda: c.rejected == 1), c
        assert got.messages == []


def test_key_file_format(tmp_path, capsys):
    f = tmp_path / "rig.key"
    f.write_text("  0123456789abcdef0123456789abcdef\n")
    f.chmod(0o600)
    assert read_key_file(f) == b"0123456789abcdef0123456789abcdef"
    f.write_text("short\n")
    with pytest.raises(ValueError, match="key of 5 bytes, expected at least 16"):
        read_key_file(f)
    with pytest.raises(FileNotFoundError, match="nope.key"):
        read_key_file(tmp_path / "nope.key")
    assert cli.main(["estimator", "--transport", "udp", "--udp-key-file", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(f) in err and "at least 16" in err
    assert cli.main(["estimator", "--udp-key-file", str(f)]) == 2  # zenoh: a mistake
    assert "--udp-key-file is for --transport udp" in capsys.readouterr().err


def _rogue(base: int, stop: threading.Event, sent: list[int]) -> None:
    """Untagged, well-formed messages into every listener of the rig, from loopback (which the
    one-machine source filter accepts): without the key they would be taken."""
    listeners = [(s, Addr("127.0.0.1", base + off)) for (_r, s), off in UDP_PORT_OFFSETS.items()]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        k = 0
        while not stop.is_set():
            for stream, target in listeners:
                msg = {
                    "measurement": Measurement(k % 1500, 0.1 * k, 500.0, 10.0, 90.0),
                    "run": RunControl(0, "start", f"rogue-{k}", "rogue", 10, 0.1, 0.2),
                    "estimate": Estimate(k % 1500, 0.1 * k, 0.0, "rogue:0", 1.0),
                }.get(stream)
                if msg is not None:
                    s.sendto(encode(msg), (target.host, target.port))
                    sent[0] += 1
            k += 1
            stop.wait(0.005)


@pytest.mark.timeout(120)
def test_lockstep_rig_over_udp_with_keys_on_all_three_peers(dataset_dir, tmp_path):
    """Three peers as subprocesses, each with --udp-key-file; an unkeyed stranger injects
    messages into every port during the run; the run is the simulation, bit for bit."""
    key_file = tmp_path / "rig.key"
    key_file.write_text("9f1c3b7a5e2d4c6b8a0f1e3d5c7b9a1f2e4d6c8b0a9f7e5d3c1b\n")
    key_file.chmod(0o600)
    rig, n = LocalRig("udp", rig="hmac-test"), 1500
    keyed = ["--udp-key-file", str(key_file)]
    logs, out = tmp_path / "logs", tmp_path / "run"
    base = int(rig.args("plant")[rig.args("plant").index("--udp-port-base") + 1])
    peers: list[Peer] = []
    stop, sent = threading.Event(), [0]
    rogue = threading.Thread(target=_rogue, args=(base, stop, sent), daemon=True)
    try:
        ev = Peer(
            "evaluator",
            [
                "--out",
                str(out),
                "--model",
                "coulomb",
                "--runs",
                "1",
                *rig.args("evaluator"),
                *keyed,
            ],
            log_dir=logs,
        )
        peers.append(ev)
        est = Peer(
            "estimator",
            ["--model", "coulomb", "--runs", "1", *rig.args("estimator"), *keyed],
            log_dir=logs,
        )
        peers.append(est)
        ev.wait_ready()
        est.wait_ready()
        rogue.start()
        plant = Peer(
            "plant",
            [
                "--data",
                str(dataset_dir / "test_b.csv"),
                "--limit",
                str(n),
                "--pace",
                "lockstep",
                "--no-progress",
                *rig.args("plant"),
                *keyed,
            ],
            log_dir=logs,
        )
        peers.append(plant)
        assert plant.wait(90) == 0, plant.tail(30)
        assert ev.wait(60) == 0, ev.tail(30)
    finally:
        stop.set()
        rogue.join(5)
        for p in reversed(peers):
            p.stop()
    rows = json.loads((out / "summary.json").read_text())["runs"]
    (h,) = [r for r in rows if r["mode"] == "hil"]
    # (a resend of lockstep, when the flood delays an answer, shows as a duplicate: harmless)
    assert (h["samples"], h["received"], h["lost"]) == (n, n, 0), h
    assert h["identical_to_sim"] is True and h["transport"] == "udp"
    assert sent[0] > 100
    logs_text = "".join(Path(p.log_path).read_text() for p in peers)
    assert "missing or wrong tag" in logs_text  # the receivers said why they dropped them


@pytest.mark.parametrize("plant_key", [KEY, b"w" * 32], ids=["same key", "wrong key"])
def test_a_plant_without_evaluator_waits_for_one_listener_that_answers(udp_base, plant_key):
    """Without an evaluator the plant's probe needs one answer of the measurement stream's
    listeners (the estimator), not all: a peer with the wrong key still never answers."""
    anyone = {"measurement": [Addr("127.0.0.1", 0)]}  # accepted sources: any port
    estimator = UdpTransport({"measurement": Addr("127.0.0.1", udp_base)}, anyone, key=KEY)
    silent = Addr("127.0.0.1", udp_base + 13)  # an evaluator's port, nobody there
    peers = {"measurement": [Addr("127.0.0.1", udp_base), silent]}
    with estimator, UdpTransport({}, peers, key=plant_key) as plant:
        estimator.subscribe("measurement", lambda payload: None)
        assert plant.wait_for_subscribers("measurement", 0.5, every=False) is (plant_key == KEY)
        assert plant.wait_for_subscribers("measurement", 0.3) is False  # every: the silent one
