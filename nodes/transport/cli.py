"""Command-line options shared by every peer, and `open_transport(args, role)`.

Zenoh options follow zenoh-python's examples (``--mode``, ``--connect``, ``--listen``, a config
file); UDP options name one socket address per stream (``STREAM=HOST:PORT``). Defaults for a
one-machine run on 127.0.0.1 are in `udp_defaults`.

Security (docs/transports.md, "Security"): ``--secure DIR`` makes a Zenoh peer a mutual-TLS
client of a secured router (``soc-hil router``) with the role's certificate from DIR;
``--usrpwd-file FILE`` adds Zenoh user/password authentication; ``--udp-key-file FILE`` tags
every UDP datagram with an HMAC-SHA256 of a shared key (UDP has no other authentication).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

from codec.keys import DEFAULT_RIG, is_rig_pattern, validate_rig_or_pattern
from nodes.errors import UserError
from nodes.transport.base import Transport

TRANSPORTS = ("zenoh", "udp")
DEFAULT_UDP_PORT_BASE = 47100
LOOPBACK = "127.0.0.1"

#: (listening role, stream) -> port offset from --udp-port-base. Each listener of a stream has
#: its own socket: `run` and `measurement` go to the estimator and the evaluator, `estimate` to
#: the plant (for lockstep pacing) and the evaluator. A publisher sends to its listeners in
#: this order: the closed loop's receiver (estimator, plant) first, so its round trip does not
#: wait for the evaluator's copy.
UDP_PORT_OFFSETS: dict[tuple[str, str], int] = {
    ("estimator", "measurement"): 0,
    ("estimator", "run"): 1,
    ("plant", "estimate"): 20,
    ("evaluator", "reference"): 10,
    ("evaluator", "estimate"): 11,
    ("evaluator", "run"): 12,
    ("evaluator", "measurement"): 13,
}
#: stream -> publishing role
UDP_PUBLISHER_ROLE = {
    "measurement": "plant",
    "reference": "plant",
    "run": "plant",
    "estimate": "estimator",
}


def udp_defaults(role: str, port_base: int = DEFAULT_UDP_PORT_BASE, host: str = LOOPBACK):
    """(listen, peers) of `role` for a one-machine run: ``{stream: Addr}``, ``{stream: [Addr]}``.

    A listened stream binds ``host:port_base+offset`` and accepts any port of `host`; a
    published stream sends to every listener of it. Unknown roles get no defaults."""
    from nodes.transport.udp import Addr

    listen: dict[str, Any] = {}
    peers: dict[str, list[Any]] = {}
    for (listener, stream), offset in UDP_PORT_OFFSETS.items():
        addr = Addr(host, port_base + offset)
        if listener == role:
            listen[stream] = addr
            peers.setdefault(stream, []).append(Addr(host, 0))
        if UDP_PUBLISHER_ROLE[stream] == role:
            peers.setdefault(stream, []).append(addr)
    return listen, peers


def udp_port_span() -> int:
    """Ports used from --udp-port-base: base .. base+span-1."""
    return max(UDP_PORT_OFFSETS.values()) + 1


def _rig(text: str) -> str:
    try:
        return validate_rig_or_pattern(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _port_base(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535 - udp_port_span():
        raise argparse.ArgumentTypeError(
            f"bad port base {text!r}: expected 1..{65535 - udp_port_span()}"
        )
    return int(text)


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    """Add the transport options (one group) to a peer's parser."""
    g = parser.add_argument_group("transport")
    g.add_argument(
        "--transport",
        choices=TRANSPORTS,
        default="zenoh",
        help="zenoh pub/sub (default) or raw UDP datagrams",
    )
    g.add_argument(
        "--rig",
        type=_rig,
        default=DEFAULT_RIG,
        help="rig name: key expressions are soc-hil/RIG/... (default: %(default)s); the "
        "estimator also takes a pattern ('*', 'fleet-*') and serves every matching rig",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help="zenoh: session mode (default: peer, or the config file's)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh: endpoint to connect to, e.g. tcp/192.168.1.5:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh: endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE.json5",
        default=None,
        help="zenoh: configuration file; the options above override it",
    )
    g.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="zenoh: do not discover peers by UDP multicast (use --connect)",
    )
    g.add_argument(
        "--secure",
        metavar="DIR",
        default=None,
        help="zenoh: mutual TLS as a client of a secured router (soc-hil router): "
        "DIR/ca.pem, DIR/ROLE.pem, DIR/ROLE-key.pem from soc-hil certs; only "
        "--connect tls/HOST:PORT, implies --mode client, no scouting",
    )
    g.add_argument(
        "--usrpwd-file",
        metavar="FILE",
        default=None,
        help="zenoh: user/password authentication; FILE holds one line USER:PASSWORD "
        "(USER = the role for the router's access control). Encrypted only over tls/",
    )
    g.add_argument(
        "--udp-listen",
        action="append",
        default=[],
        metavar="STREAM=HOST:PORT",
        help="udp: local address of a stream's socket (repeatable; replaces the "
        "role's default for that stream). Raw UDP has no authentication and no "
        "encryption: see --udp-key-file",
    )
    g.add_argument(
        "--udp-peer",
        action="append",
        default=[],
        metavar="STREAM=HOST:PORT",
        help="udp: remote address of a stream: where it is sent, or (for a received "
        "stream) whom it is accepted from, PORT 0 = any port (repeatable). This source "
        "filter is no authentication: addresses are easy to spoof",
    )
    g.add_argument(
        "--udp-port-base",
        type=_port_base,
        default=DEFAULT_UDP_PORT_BASE,
        metavar="PORT",
        help="udp: first port of the one-machine defaults on "
        "127.0.0.1 (default: %(default)s; uses PORT..PORT+20)",
    )
    g.add_argument(
        "--udp-key-file",
        metavar="FILE",
        default=None,
        help="udp: shared secret (the file's bytes without surrounding whitespace, at "
        "least 16; the same on every peer): each datagram gets an HMAC-SHA256 tag and "
        "untagged or wrongly tagged ones are dropped. Authenticates, does not encrypt",
    )


def zenoh_config_from_args(args: argparse.Namespace, role: str | None = None, **overrides: Any):
    """The typed `zenoh.Config` described by the parsed options (`role` picks the certificate
    of ``--secure``; ValueError/FileNotFoundError naming a bad option or file)."""
    from nodes.transport.security import (
        check_tls_endpoints,
        client_security_dict,
        endpoint_list,
    )
    from nodes.transport.zenoh import zenoh_config

    secure = getattr(args, "secure", None)
    usrpwd = getattr(args, "usrpwd_file", None)
    mode = getattr(args, "mode", None)
    listen = getattr(args, "listen", ()) or ()
    if secure is not None:
        if mode not in (None, "client"):
            raise ValueError(
                f"--mode {mode} with --secure: a secured peer is a client of the router "
                "(a direct peer-to-peer link would bypass the router's access control)"
            )
        if listen:
            raise ValueError(
                f"--listen {listen[0]} with --secure: a secured peer is a client and listens "
                "on nothing (it connects to the router)"
            )
        mode = "client"
    kwargs: dict[str, Any] = dict(
        mode=mode or (None if getattr(args, "zenoh_config", None) else "peer"),
        connect=getattr(args, "connect", ()) or (),
        listen=listen,
        config_file=getattr(args, "zenoh_config", None),
        multicast_scouting=False if getattr(args, "no_multicast_scouting", False) else None,
    )
    kwargs.update(overrides)
    conf = zenoh_config(**kwargs)
    if secure is None and usrpwd is None:
        return conf
    if role is None:
        raise ValueError("--secure/--usrpwd-file need the peer's role")
    for path, value in client_security_dict(role, secure_dir=secure, usrpwd_file=usrpwd).items():
        conf.insert_json5(path, json.dumps(value))
    if secure is not None:
        endpoints = endpoint_list(json.loads(conf.get_json("connect/endpoints")))
        if not endpoints:
            raise ValueError("--secure needs --connect tls/ROUTER:PORT (the secured router)")
        check_tls_endpoints(endpoints, "--connect")
    return conf


def udp_config_from_args(args: argparse.Namespace, role: str):
    """(listen, peers) for `role`: the one-machine defaults, with each stream named in
    ``--udp-listen``/``--udp-peer`` replaced by the given addresses."""
    from nodes.transport.udp import parse_stream_addr

    listen, peers = udp_defaults(role, getattr(args, "udp_port_base", DEFAULT_UDP_PORT_BASE))
    given_listen: dict[str, Any] = {}
    for item in getattr(args, "udp_listen", ()) or ():
        stream, addr = parse_stream_addr(item, "--udp-listen")
        if stream in given_listen:
            raise ValueError(f"--udp-listen {stream} given twice (one socket per stream)")
        given_listen[stream] = addr
    given_peers: dict[str, list[Any]] = {}
    for item in getattr(args, "udp_peer", ()) or ():
        stream, addr = parse_stream_addr(item, "--udp-peer")
        given_peers.setdefault(stream, []).append(addr)
    listen.update(given_listen)
    peers.update(given_peers)
    return listen, peers


def open_transport(args: argparse.Namespace, role: str, *, fleet: bool = False) -> Transport:
    """Open the transport chosen by ``args`` for `role` ("plant", "estimator", "evaluator", or
    another name, which gets no UDP defaults). Use it as a context manager. `fleet`: a rig
    pattern is allowed (Zenoh only)."""
    kind = getattr(args, "transport", "zenoh")
    rig = getattr(args, "rig", DEFAULT_RIG)
    if kind not in TRANSPORTS:
        raise UserError(f"bad --transport {kind!r}: expected one of {', '.join(TRANSPORTS)}")
    if is_rig_pattern(rig) and not (fleet and kind == "zenoh"):
        raise UserError(
            f"bad --rig {rig!r}: a rig pattern is served only by the estimator over Zenoh "
            f"(the {role} {'speaks for one rig' if not fleet else 'over UDP serves one rig'})"
        )
    _check_security_options(args, kind)
    try:
        if kind == "zenoh":
            from nodes.transport.zenoh import ZenohTransport

            conf = zenoh_config_from_args(args, role)
            try:
                return ZenohTransport(conf, rig=rig, fleet=fleet)
            except ValueError as exc:
                if getattr(args, "secure", None) is None:
                    raise
                raise ValueError(
                    f"{exc} (is the router up? it logs a TLS refusal, e.g. a certificate of "
                    "another CA or a host missing from its certificate's --hosts)"
                ) from None
        from nodes.transport.udp import UdpTransport, read_key_file

        key_file = getattr(args, "udp_key_file", None)
        key = read_key_file(key_file) if key_file else None
        listen, peers = udp_config_from_args(args, role)
        return UdpTransport(listen, peers, rig=rig, key=key)
    except (ValueError, OSError) as exc:  # a bad address, config file or a port in use
        raise UserError(f"cannot open the {kind} transport: {exc}") from None


def _check_security_options(args: argparse.Namespace, kind: str) -> None:
    """A security option of the other transport is a mistake, not something to ignore."""
    if kind == "udp":
        for option in ("secure", "usrpwd_file"):
            if getattr(args, option, None) is not None:
                raise UserError(
                    f"--{option.replace('_', '-')} is for --transport zenoh "
                    "(UDP: --udp-key-file FILE)"
                )
    elif getattr(args, "udp_key_file", None) is not None:
        raise UserError("--udp-key-file is for --transport udp (Zenoh: --secure DIR)")


def transport_args(args: argparse.Namespace) -> list[str]:
    """The command-line options that reproduce ``args``'s transport choice (for launchers)."""
    out = ["--transport", args.transport, "--rig", args.rig]
    if args.mode:
        out += ["--mode", args.mode]
    for ep in args.connect:
        out += ["--connect", ep]
    for ep in args.listen:
        out += ["--listen", ep]
    if args.zenoh_config:
        out += ["--zenoh-config", args.zenoh_config]
    if args.no_multicast_scouting:
        out.append("--no-multicast-scouting")
    for option in ("secure", "usrpwd_file", "udp_key_file"):
        value = getattr(args, option, None)
        if value is not None:
            out += [f"--{option.replace('_', '-')}", str(value)]
    for item in args.udp_listen:
        out += ["--udp-listen", item]
    for item in args.udp_peer:
        out += ["--udp-peer", item]
    out += ["--udp-port-base", str(args.udp_port_base)]
    return out


def parse_transport_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parse only transport options (tests, tools)."""
    parser = argparse.ArgumentParser(add_help=False)
    add_transport_args(parser)
    return parser.parse_args(list(argv))
