"""Shared fixtures: transports connected on loopback with ports chosen at run time.

Zenoh sessions listen on ``tcp/127.0.0.1:0`` (the bound port is read back from the admin space),
connect to each other in a full mesh and never scout by multicast, and each test gets its own rig
name, so concurrent test runs on one machine cannot hear each other.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.helpers import Inbox, unique_rig, wait_until


@pytest.fixture
def collector() -> Callable[..., Inbox]:
    return Inbox


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory) -> Path:
    """The default-seed datasets (train, test_a, test_b), generated once per test session."""
    from nodes.plant.datasets import generate

    out = tmp_path_factory.mktemp("data")
    generate(out, seed=0, progress=False)
    return out


@pytest.fixture(scope="session")
def datasets(dataset_dir) -> dict:
    """name -> `nodes.dataset.Dataset` of :func:`dataset_dir` (read-only: do not modify)."""
    from nodes.dataset import load_csv
    from nodes.plant.datasets import DATASET_NAMES

    return {name: load_csv(dataset_dir / f"{name}.csv") for name in DATASET_NAMES}


@pytest.fixture
def rig() -> str:
    return unique_rig()


@pytest.fixture
def zenoh_transports(rig) -> Iterator[Callable[..., list]]:
    """Factory ``make(n=2, rig=<this test's rig>)`` -> n `ZenohTransport` in peer mode, connected
    in a full mesh on loopback (multicast scouting off). All are closed at teardown."""
    from nodes.transport.zenoh import ZenohTransport, zenoh_config

    opened: list[ZenohTransport] = []

    def make(n: int = 2, rig: str = rig) -> list[ZenohTransport]:
        group: list[ZenohTransport] = []
        locators: list[str] = []
        for _ in range(n):
            conf = zenoh_config(
                mode="peer",
                listen=["tcp/127.0.0.1:0"],
                connect=locators,
                multicast_scouting=False,
                adminspace=True,
            )
            conf.insert_json5("scouting/gossip/enabled", "false")
            t = ZenohTransport(conf, rig=rig)
            opened.append(t)
            group.append(t)
            locators = [*locators, *t.locators()]
        assert wait_until(lambda: all(len(t.peers()) >= n - 1 for t in group)), (
            "zenoh sessions did not connect"
        )
        return group

    yield make
    for t in opened:
        t.close()


@pytest.fixture
def zenoh_pair(zenoh_transports):
    """Two connected `ZenohTransport` (a, b) on loopback."""
    return tuple(zenoh_transports(2))


@pytest.fixture
def udp_base() -> int:
    """A --udp-port-base whose default ports are free now."""
    from nodes.transport.local import free_udp_port_base

    return free_udp_port_base()


@pytest.fixture
def udp_transports(udp_base) -> Iterator[Callable[..., object]]:
    """Factory ``make(role, only_to=())`` -> `UdpTransport` with the role's one-machine defaults
    on 127.0.0.1 from a free port base; `only_to` roles restrict where published streams go
    (e.g. a plant that sends measurements to the estimator only). Closed at teardown."""
    from nodes.transport.cli import udp_defaults
    from nodes.transport.udp import UdpTransport

    opened: list[UdpTransport] = []

    def make(role: str, only_to: tuple[str, ...] = ()) -> UdpTransport:
        listen, peers = udp_defaults(role, udp_base)
        if only_to:
            keep = {a for r in only_to for a in udp_defaults(r, udp_base)[0].values()}
            for stream, addrs in peers.items():
                if stream not in listen:
                    peers[stream] = [a for a in addrs if a in keep]
        t = UdpTransport(listen, peers)
        opened.append(t)
        return t

    yield make
    for t in opened:
        t.close()
