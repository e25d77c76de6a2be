"""Zenoh and raw-UDP transports behind one small interface.

Open one for a role from parsed options and use it as a context manager::

    parser = argparse.ArgumentParser(); add_transport_args(parser); args = parser.parse_args()
    with open_transport(args, "estimator") as t:
        t.declare_alive("estimator")
        t.subscribe("measurement", on_payload, latest_only=False)
        pub = t.publisher("estimate")
        t.wait_for_subscribers("estimate", timeout_s=10)
        pub.put(codec.encode(msg))

Zenoh is imported only when a Zenoh transport is opened. Security (mutual TLS through a router
with access control, user/password, HMAC-tagged UDP): `nodes.transport.security`,
`nodes.transport.certs`, `nodes.transport.router` and docs/transports.md, "Security".
"""

from nodes.transport.base import Publisher, StreamCounters, Transport
from nodes.transport.cli import (
    DEFAULT_UDP_PORT_BASE,
    TRANSPORTS,
    UDP_PORT_OFFSETS,
    add_transport_args,
    open_transport,
    parse_transport_args,
    transport_args,
    udp_config_from_args,
    udp_defaults,
    zenoh_config_from_args,
)
from nodes.transport.local import (
    free_tcp_ports,
    free_udp_port_base,
    udp_loopback_args,
    zenoh_mesh_args,
    zenoh_mesh_endpoints,
    zenoh_star_args,
)

__all__ = [
    "DEFAULT_UDP_PORT_BASE",
    "TRANSPORTS",
    "UDP_PORT_OFFSETS",
    "Publisher",
    "StreamCounters",
    "Transport",
    "add_transport_args",
    "free_tcp_ports",
    "free_udp_port_base",
    "open_transport",
    "parse_transport_args",
    "transport_args",
    "udp_config_from_args",
    "udp_defaults",
    "udp_loopback_args",
    "zenoh_config_from_args",
    "zenoh_mesh_args",
    "zenoh_mesh_endpoints",
    "zenoh_star_args",
]
