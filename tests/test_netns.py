"""Peers on separate network hosts (`tests.netns`, root only): the helper itself, and a lockstep
run over raw UDP with the plant, the estimator and the evaluator each on a host of its own."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from nodes.launcher import Peer
from nodes.transport.cli import DEFAULT_UDP_PORT_BASE, UDP_PORT_OFFSETS, UDP_PUBLISHER_ROLE
from tests.netns import host_networks, network_hosts

_SERVER = textwrap.dedent(
    """
    import socket, sys
    s = socket.create_server((sys.argv[1], 7000))
    print("ready", flush=True)
    conn, addr = s.accept()
    print(addr[0], flush=True)
    """
)
_CLIENT = textwrap.dedent(
    """
    import socket, sys
    socket.create_connection((sys.argv[1], 7000), 5).close()
    try:
        socket.create_connection(("127.0.0.1", 7000), 5)  # not the server's loopback
    except ConnectionRefusedError:
        print("own loopback", flush=True)
    """
)


@pytest.mark.timeout(60)
def test_network_hosts_are_hosts_of_their_own_and_leave_nothing_behind():
    with network_hosts(["a", "b"]) as net:
        names = set(net.ns.values())
        assert {str(net.subnet.network_address + i) for i in (1, 2)} == set(net.ip.values())
        assert not any(net.subnet.overlaps(n) for n in host_networks())  # the host has no route
        server = net.run("b", [sys.executable, "-c", _SERVER, net.ip["b"]], stdout=subprocess.PIPE)
        assert server.stdout.readline() == b"ready\n"
        client = net.run("a", [sys.executable, "-c", _CLIENT, net.ip["b"]], stdout=subprocess.PIPE)
        assert client.communicate(timeout=20)[0] == b"own loopback\n"
        assert server.communicate(timeout=20)[0].decode().strip() == net.ip["a"]
        sleeper = net.run("a", ["sleep", "600"])
    assert sleeper.returncode is not None  # ended at the end of the block
    after = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not names & set(after.split())


def udp_host_args(role: str, ip: dict[str, str], base: int = DEFAULT_UDP_PORT_BASE) -> list[str]:
    """UDP options of `role` with each role at its own address ``ip[role]``: a received stream
    listens on its port there and accepts only its publisher's address, a sent stream goes to
    each receiver's address and port (what docs/transports.md "Multi-host deployment" shows)."""
    args = ["--transport", "udp"]
    for (listener, stream), offset in UDP_PORT_OFFSETS.items():
        publisher, port = UDP_PUBLISHER_ROLE[stream], base + offset
        if listener == role:
            args += ["--udp-listen", f"{stream}={ip[role]}:{port}"]
            args += ["--udp-peer", f"{stream}={ip[publisher]}:0"]
        if publisher == role:
            args += ["--udp-peer", f"{stream}={ip[listener]}:{port}"]
    return args


@pytest.mark.timeout(120)
def test_lockstep_over_udp_across_network_hosts_is_identical_to_simulation(dataset_dir, tmp_path):
    n, logs, out = 1500, tmp_path / "logs", tmp_path / "run"
    with network_hosts(["plant", "estimator", "evaluator"]) as net:

        def peer(role: str, args: list[str]) -> Peer:
            program = [*net.prefix(role), sys.executable, "-m", "nodes.cli", role]
            return Peer(role, [*args, *udp_host_args(role, net.ip)], log_dir=logs, program=program)

        peers: list[Peer] = []
        try:
            ev = peer("evaluator", ["--out", str(out), "--model", "coulomb", "--runs", "1"])
            peers.append(ev)
            est = peer("estimator", ["--model", "coulomb", "--runs", "1"])
            peers.append(est)
            ev.wait_ready()
            est.wait_ready()
            data = ["--data", str(dataset_dir / "test_a.csv"), "--limit", str(n)]
            plant = peer("plant", [*data, "--pace", "lockstep", "--no-progress"])
            peers.append(plant)
            assert plant.wait(90) == 0, plant.tail(30)
            assert ev.wait(60) == 0, ev.tail(30)
        finally:
            for p in reversed(peers):
                p.stop()
    rows = json.loads((out / "summary.json").read_text())["runs"]
    (h,) = [r for r in rows if r["mode"] == "hil"]
    assert (h["samples"], h["received"], h["lost"]) == (n, n, 0), h
    assert h["identical_to_sim"] is True and h["transport"] == "udp"
