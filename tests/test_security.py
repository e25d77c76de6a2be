"""The secured Zenoh rig: certificates, the router's config and access control, and a lockstep
run through a mutual-TLS router while strangers try to join and to publish, on loopback and, as
root, with every party on its own network host (`tests.netns`).

The strangers run as processes of their own: ``python -m tests.test_security KIND ...`` (see
`stranger_main`)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("cryptography")
import zenoh  # noqa: E402
from cryptography import x509  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402

from codec import Decoder, Estimate, Measurement, RunControl, encode  # noqa: E402
from codec.keys import STREAMS, alive_prefix, key, liveliness_key  # noqa: E402
from nodes import cli  # noqa: E402
from nodes.launcher import Peer  # noqa: E402
from nodes.transport import free_tcp_ports, parse_transport_args  # noqa: E402
from nodes.transport.certs import CERT_ROLES, bundle_files, write_bundle  # noqa: E402
from nodes.transport.cli import zenoh_config_from_args  # noqa: E402
from nodes.transport.router import AclMonitor, router_config  # noqa: E402
from nodes.transport.security import (  # noqa: E402
    PUBLISHER_ROLE,
    SUBSCRIBED,
    acl_section,
    allowed,
    router_config_dict,
)
from nodes.transport.zenoh import ZenohTransport  # noqa: E402
from tests.helpers import Inbox, unique_rig, wait_until  # noqa: E402
from tests.netns import Hosts, network_hosts  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("secrets")
    write_bundle(out, ["127.0.0.1", "localhost"], days=2)
    return out


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("other-ca")
    write_bundle(out, ["127.0.0.1", "localhost"], days=2)
    return out


def _tls(d: Path, role: str | None, ca: Path | None = None) -> dict:
    t = {"root_ca_certificate": str(ca or d / "ca.pem"), "enable_mtls": True}
    if role:
        t |= {
            "connect_certificate": str(d / f"{role}.pem"),
            "connect_private_key": str(d / f"{role}-key.pem"),
        }
    return t


def _client_conf(endpoint: str, tls: dict | None = None, usrpwd: dict | None = None):
    conf = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls or {}}},
    }
    if usrpwd:
        conf["transport"]["auth"] = {"usrpwd": usrpwd}
    return zenoh.Config.from_json5(json.dumps(conf))


def _refused(conf) -> bool:
    """True when a client session cannot be opened (zenoh's client fails at once)."""
    try:
        session = zenoh.open(conf)
    except Exception:
        return True
    session.close()
    return False


def _secure_args(secrets: Path, endpoint: str, rig: str) -> list[str]:
    return ["--rig", rig, "--secure", str(secrets), "--connect", endpoint]


class Parties:
    """Where the parties of a rig run: all on this machine's loopback (`net` None), or each on
    its own network host (a `tests.netns.Hosts` with a namespace per party)."""

    def __init__(self, net: Hosts | None = None) -> None:
        self.net = net

    def host(self, party: str) -> str:
        return "127.0.0.1" if self.net is None else self.net.ip[party]

    def program(self, party: str) -> list[str] | None:
        """The `Peer` program of role `party` (None: the default, on this host)."""
        if self.net is None:
            return None
        return [*self.net.prefix(party), sys.executable, "-m", "nodes.cli", party]

    def popen(self, party: str, argv: list[str], **popen_kw) -> subprocess.Popen:
        if self.net is None:
            return subprocess.Popen(argv, **popen_kw)
        return self.net.run(party, argv, **popen_kw)


class Router:
    """`soc-hil router` in a subprocess; `stop()` returns its stats JSON and log text."""

    def __init__(self, tmp: Path, args: list[str], parties: Parties | None = None) -> None:
        parties = parties or Parties()
        port = free_tcp_ports(["router"])["router"]
        self.endpoint = f"tls/{parties.host('router')}:{port}"
        self.stats_path = tmp / "router-stats.json"
        self.peer = Peer(
            "router",
            ["--listen", self.endpoint, "--stats-json", str(self.stats_path), *args],
            log_dir=tmp / "logs",
            program=parties.program("router"),
        )
        self.peer.wait_ready(30)

    def stop(self) -> tuple[dict, str]:
        assert self.peer.stop() == 0, self.peer.tail(40)
        return json.loads(self.stats_path.read_text()), self.peer.log_path.read_text()


# --- certificates -----------------------------------------------------------------------------


def test_certs_command_writes_a_ca_and_one_private_certificate_per_role(tmp_path, capsys):
    out = tmp_path / "secrets"
    assert (
        cli.main(["certs", "--out", str(out), "--hosts", "127.0.0.1,rig.example", "--days", "3"])
        == 0
    )
    assert sorted(p.name for p in out.iterdir()) == sorted(bundle_files())
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for role in CERT_ROLES:
        cert = x509.load_pem_x509_certificate((out / f"{role}.pem").read_bytes())
        cn = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
        assert cn == role and cert.issuer == ca.subject
        ca.public_key().verify(
            cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm)
        )
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        assert san.get_values_for_type(x509.DNSName) == ["rig.example"]
        assert (cert.not_valid_after_utc - cert.not_valid_before_utc).days == 3
        assert stat.S_IMODE(os.stat(out / f"{role}-key.pem").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(out / "ca-key.pem").st_mode) == 0o600
    before = (out / "plant.pem").read_bytes()
    capsys.readouterr()
    assert cli.main(["certs", "--out", str(out)]) == 2  # never overwrites...
    err = capsys.readouterr().err.strip()
    assert err.endswith("ca.pem exists (use --force to overwrite)") and len(err.splitlines()) == 1
    assert (out / "plant.pem").read_bytes() == before
    assert cli.main(["certs", "--out", str(out), "--force"]) == 0  # ...unless told to
    assert (out / "plant.pem").read_bytes() != before
    assert cli.main(["certs", "--out", str(out), "--hosts", "bad host!"]) == 2
    assert "'bad host!'" in capsys.readouterr().err


# --- the router's configuration ---------------------------------------------------------------


def test_acl_lets_each_role_publish_only_its_streams_and_receive_what_it_needs():
    rig = "r1"
    acl = acl_section([rig])
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        "plant": ["plant"],
        "estimator": ["estimator"],
        "evaluator": ["evaluator"],
    }
    for role in ("plant", "estimator", "evaluator", "router", "stranger"):
        for stream in STREAMS:
            k = key(rig, stream)
            assert allowed(acl, role, "put", "ingress", k) == (PUBLISHER_ROLE[stream] == role)
            wants = stream in SUBSCRIBED.get(role, ())
            assert allowed(acl, role, "declare_subscriber", "ingress", k) == wants
            assert allowed(acl, role, "put", "egress", k) == wants
            assert not allowed(acl, role, "put", "ingress", key("other-rig", stream))
        for other in ("plant", "estimator", "evaluator"):
            own = allowed(acl, role, "liveliness_token", "ingress", liveliness_key(rig, other))
            assert own == (role == other)
            known = role in ("plant", "estimator", "evaluator")
            assert (
                allowed(acl, role, "liveliness_token", "egress", liveliness_key(rig, other))
                == known
            )
        assert not allowed(acl, role, "query", "ingress", key(rig, "measurement"))
    assert allowed(acl, "plant", "declare_liveliness_subscriber", "ingress", alive_prefix(rig))
    both = acl_section([rig], by_user=True)
    assert all(s["usernames"] == [s["id"]] for s in both["subjects"])


def test_router_config_is_mutual_tls_only_without_scouting(secrets, tmp_path):
    d = router_config_dict(["tls/127.0.0.1:7447"], secure_dir=secrets, rigs=["a", "b"])
    assert d["mode"] == "router"
    assert d["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    tls = d["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(secrets / "ca.pem")
    assert tls["listen_certificate"] == str(secrets / "router.pem")
    assert d["transport"]["link"]["protocols"] == ["tls"]
    assert key("b", "estimate") in str(d["access_control"])
    conf = router_config(["tls/127.0.0.1:7447"], secure_dir=secrets)  # zenoh accepts it
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    with pytest.raises(ValueError, match="'tcp/127.0.0.1:7447'"):
        router_config_dict(["tcp/127.0.0.1:7447"], secure_dir=secrets)
    (tmp_path / "ca.pem").write_bytes((secrets / "ca.pem").read_bytes())
    with pytest.raises(FileNotFoundError, match="router.pem"):
        router_config_dict(["tls/127.0.0.1:7447"], secure_dir=tmp_path)
    bad = tmp_path / "users.txt"
    bad.write_text("plant:pw\n# a comment\n")
    with pytest.raises(ValueError, match="line 2"):
        router_config_dict(["tcp/127.0.0.1:7447"], usrpwd_file=bad)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--connect", "tcp/127.0.0.1:7447"], "'tcp/127.0.0.1:7447'"),
        (["--connect", "tls/127.0.0.1:7447", "--mode", "peer"], "--mode peer"),
        (["--connect", "tls/127.0.0.1:7447", "--listen", "tls/127.0.0.1:7448"], "--listen"),
        ([], "--connect tls/"),
    ],
)
def test_a_secured_peer_refuses_what_would_bypass_tls(secrets, extra, needle, capsys):
    argv = ["estimator", "--model", "coulomb", "--secure", str(secrets), *extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


def test_a_missing_certificate_file_is_named(secrets, tmp_path, capsys):
    for name in ("ca.pem", "estimator.pem"):
        (tmp_path / name).write_bytes((secrets / name).read_bytes())
    argv = ["estimator", "--model", "coulomb", "--secure", str(tmp_path)]
    assert cli.main([*argv, "--connect", "tls/127.0.0.1:7447"]) == 2
    err = capsys.readouterr().err.strip()
    assert str(tmp_path / "estimator-key.pem") in err and len(err.splitlines()) == 1, err
    args = parse_transport_args(["--secure", str(secrets), "--connect", "tls/127.0.0.1:1"])
    conf = zenoh_config_from_args(args, "plant")
    assert json.loads(conf.get_json("mode")) == "client"
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["connect_certificate"] == str(secrets / "plant.pem") and tls["enable_mtls"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("broken", ["key", "cert", "ca", "mismatch"])
def test_a_malformed_certificate_file_is_named(secrets, broken, tmp_path, capsys):
    """A --secure file that is there but wrong is named before any connection (zenoh would
    only report a failed connection, as if the router were down)."""
    for name in ("ca.pem", "estimator.pem", "estimator-key.pem"):
        (tmp_path / name).write_bytes((secrets / name).read_bytes())
    bad = {
        "key": "estimator-key.pem",
        "cert": "estimator.pem",
        "ca": "ca.pem",
        "mismatch": "estimator-key.pem",
    }[broken]
    if broken == "mismatch":  # a valid key of another role
        (tmp_path / bad).write_bytes((secrets / "plant-key.pem").read_bytes())
    else:
        (tmp_path / bad).write_text("garbage\n")
    argv = ["estimator", "--model", "coulomb", "--secure", str(tmp_path)]
    assert cli.main([*argv, "--connect", "tls/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(tmp_path / bad) in err, err
    assert "is the router up" not in err
    if broken == "mismatch":
        assert "not a certificate and its private key" in err


def test_a_peers_password_file_readable_by_others_is_warned_of(tmp_path, caplog):
    pw = tmp_path / "plant.pw"
    pw.write_text("plant:s3cret\n")
    for mode, warned in ((0o644, True), (0o600, False)):
        pw.chmod(mode)
        caplog.clear()
        args = parse_transport_args(["--usrpwd-file", str(pw), "--connect", "tcp/127.0.0.1:1"])
        with caplog.at_level(logging.WARNING):
            zenoh_config_from_args(args, "plant")
        assert ("can be read by others" in caplog.text) is warned, caplog.text


def test_a_private_key_readable_by_others_is_warned_of(secrets, tmp_path, caplog):
    import shutil

    from nodes.transport.security import secure_files

    d = tmp_path / "s"
    shutil.copytree(secrets, d)
    for mode, warned in ((0o644, True), (0o600, False)):
        (d / "plant-key.pem").chmod(mode)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            secure_files(d, "plant")
        assert ("plant-key.pem can be read by others" in caplog.text) is warned, caplog.text


def test_acl_monitor_attributes_drops_to_the_client_that_sent_them():
    m = AclMonitor()
    z = "0123abcd"
    sub = "Interface(lo)+CertCommonName(evaluator)+Transport(Tls)+0123abcd"
    for line in (
        f"2026-01-01T00:00:00Z TRACE rx-0 ThreadId(07) zenoh::net::routing::interceptor::"
        f"access_control: {z} on {sub} is unauthorized to Put (ingress) on soc-hil/x/plant/run",
        f"2026-01-01T00:00:00Z TRACE rx-0 ThreadId(07) zenoh::net::routing::interceptor::"
        f"access_control: Using cached result: {z} is unauthorized to Put (ingress) on s/a",
        "2026-01-01T00:00:00Z TRACE rx-0 ThreadId(07) zenoh::net::routing::interceptor: "
        "Msg intercepted!",
        f"2026-01-01T00:00:00Z TRACE rx-1 ThreadId(08) zenoh::net::routing::interceptor::"
        f"access_control: Using cached result: {z} is authorized to Put (egress) on s/b",
        "\x1b[2m2026-01-01T00:00:00Z\x1b[0m  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: "
        "peer sent no certificates. Hint: increase the system open file limit.",
    ):
        m.feed(line)
    s = m.stats()
    assert s["acl_denials"] == [
        {"client": "cn=evaluator", "message": "Put", "flow": "ingress", "key": "s/a", "count": 1}
    ]
    assert s["tls_refused"] == 1


def test_the_example_configs_load_and_work_together(secrets, tmp_path, monkeypatch):
    """configs/*.json5 as shipped (relative paths, run from a folder holding secrets/), only
    the port changed: the plant's measurement reaches the estimator, the evaluator's does not."""
    confs = {
        n: zenoh.Config.from_file(str(ROOT / "configs" / f"{n}.json5"))
        for n in ("router", "client-plant", "client-estimator", "client-evaluator")
    }
    # the shipped router config says what the code generates (as zenoh reads both)
    generated = zenoh.Config.from_json5(json.dumps({"access_control": acl_section(["default"])}))
    assert confs["router"].get_json("access_control") == generated.get_json("access_control")
    (tmp_path / "secrets").symlink_to(secrets)
    monkeypatch.chdir(tmp_path)
    ep = f"tls/127.0.0.1:{free_tcp_ports(['r'])['r']}"
    confs["router"].insert_json5("listen/endpoints", json.dumps([ep]))
    for n in ("client-plant", "client-estimator", "client-evaluator"):
        assert json.loads(confs[n].get_json("mode")) == "client"
        confs[n].insert_json5("connect/endpoints", json.dumps([ep]))
    sessions = [zenoh.open(confs["router"])]
    try:
        plant, est, ev = (
            zenoh.open(confs[n]) for n in ("client-plant", "client-estimator", "client-evaluator")
        )
        sessions += [plant, est, ev]
        got: list[bytes] = []
        k = key("default", "measurement")
        est.declare_subscriber(k, lambda s: got.append(s.payload.to_bytes()))  # closed with est
        pub = plant.declare_publisher(k)
        assert wait_until(lambda: pub.matching_status.matching, 10)
        ev.put(k, b"evaluator")
        time.sleep(0.3)
        pub.put(b"plant")
        assert wait_until(lambda: got, 10) and got == [b"plant"]
        time.sleep(0.3)
        assert got == [b"plant"]
    finally:
        for s in reversed(sessions):
            s.close()


# --- strangers against a running rig ----------------------------------------------------------


class Impostor:
    """A client with a valid certificate of the wrong role, publishing into the rig (the
    project's own transport, so it connects the way a secured peer does)."""

    def __init__(self, secrets: Path, endpoint: str, rig: str, role: str) -> None:
        args = parse_transport_args(_secure_args(secrets, endpoint, rig))
        self.t = ZenohTransport(zenoh_config_from_args(args, role), rig=rig)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.matched: dict[str, bool] = {}

    def _run(self) -> None:
        pubs = {s: self.t.publisher(s) for s in ("measurement", "run", "estimate")}
        # it is told of the subscribers (so it does send: the router must drop its puts)
        self.matched = {s: self.t.wait_for_subscribers(s, 10) for s in pubs}
        k = 0
        while not self.stop.is_set():
            pubs["run"].put(encode(RunControl(0, "start", f"rogue-{k}", "rogue", 10, 0.1, 0.2)))
            pubs["measurement"].put(encode(Measurement(k % 1500, 0.1 * k, 500.0, 10.0, 90.0)))
            pubs["estimate"].put(encode(Estimate(k % 1500, 0.1 * k, 0.0, "rogue:0", 1.0)))
            k += 1
            self.stop.wait(0.005)

    def start(self) -> Impostor:
        self.t.declare_alive("plant")  # a second "plant": its token is denied too
        self.thread.start()
        return self

    def close(self) -> dict:
        self.stop.set()
        self.thread.join(10)
        sent = {s: self.t.counters(s).sent for s in STREAMS}
        self.t.close()
        return sent


def _stranger_tries(kind: str, secrets: Path, other_ca: Path, endpoint: str) -> dict:
    """name -> client config of each connection stranger `kind` tries (all must be refused)."""
    if kind == "no-cert":  # no client certificate, or plain TCP to the TLS port
        return {
            "tls without a certificate": _client_conf(
                endpoint, {"root_ca_certificate": str(secrets / "ca.pem")}
            ),
            "plain tcp": _client_conf(f"tcp/{endpoint.removeprefix('tls/')}"),
        }
    # another CA's certificate (the router refuses it), and trusting that CA (the client
    # refuses the router)
    return {
        "other CA's certificate": _client_conf(
            endpoint, _tls(other_ca, "plant", ca=secrets / "ca.pem")
        ),
        "other CA's certificate and CA": _client_conf(endpoint, _tls(other_ca, "plant")),
    }


def stranger_main(argv: list[str]) -> int:
    """A stranger against a running secured rig, as a process of its own (it may then run on
    a network host of its own): ``no-cert`` and ``other-ca`` try to connect and print
    ``{"got_in": [tries not refused]}``; ``impostor`` (a valid evaluator certificate) prints
    ``ready``, publishes until its stdin closes, then prints ``{"matched": ..., "sent": ...}``."""
    p = argparse.ArgumentParser(prog="python -m tests.test_security")
    p.add_argument("kind", choices=STRANGERS)
    p.add_argument("--secrets", type=Path, required=True)
    p.add_argument("--other-ca", type=Path, required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--rig", required=True)
    a = p.parse_args(argv)
    if a.kind == "impostor":
        impostor = Impostor(a.secrets, a.connect, a.rig, "evaluator").start()
        print("ready", flush=True)
        sys.stdin.read()
        sent = impostor.close()
        print(json.dumps({"matched": impostor.matched, "sent": sent}), flush=True)
        return 0
    tries = _stranger_tries(a.kind, a.secrets, a.other_ca, a.connect)
    print(json.dumps({"got_in": [name for name, conf in tries.items() if not _refused(conf)]}))
    return 0


#: the strangers of the secured run, each a process (`stranger_main`) and a party of its own
STRANGERS = ("no-cert", "other-ca", "impostor")
#: every party of the secured run (each on a network host of its own in the netns variant)
PARTIES = ("router", "plant", "estimator", "evaluator", *STRANGERS)


class Stranger:
    """`stranger_main` KIND running as party KIND; `result()` ends it (closes its stdin) and
    returns what it printed last."""

    def __init__(
        self,
        parties: Parties,
        kind: str,
        secrets: Path,
        other_ca: Path,
        ep: str,
        rig: str,
        logs: Path,
    ) -> None:
        argv = [sys.executable, "-m", "tests.test_security", kind, "--secrets", str(secrets)]
        argv += ["--other-ca", str(other_ca), "--connect", ep, "--rig", rig]
        self.log_path = logs / f"stranger-{kind}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("wb") as log:
            self.proc = parties.popen(
                kind, argv, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log
            )

    def wait_ready(self) -> None:
        line = self.proc.stdout.readline()
        assert line == b"ready\n", f"{line!r}: {self.log_path.read_text()[-3000:]}"

    def result(self, timeout_s: float = 60) -> dict:
        out, _ = self.proc.communicate(timeout=timeout_s)
        assert self.proc.returncode == 0, self.log_path.read_text()[-3000:]
        return json.loads(out.decode().strip().splitlines()[-1])

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate()


@pytest.fixture(params=["loopback", "netns"])
def secured_rig(request, tmp_path_factory):
    """(Parties, certificates, another CA's certificates) of the secured run: all on loopback;
    or (root only, `tests.netns`) each party on its own network host, the certificates for the
    router's address (what `soc-hil certs --hosts ROUTER_IP` writes)."""
    if request.param == "loopback":
        yield Parties(), request.getfixturevalue("secrets"), request.getfixturevalue("other_ca")
        return
    with network_hosts(PARTIES) as net:
        d = tmp_path_factory.mktemp("netns-secrets")
        for name in ("secrets", "other-ca"):
            write_bundle(d / name, [net.ip["router"]], days=2)
        yield Parties(net), d / "secrets", d / "other-ca"


@pytest.mark.timeout(120)
def test_lockstep_run_through_the_secured_router_ignores_strangers(
    secured_rig, dataset_dir, tmp_path
):
    parties, secrets, other_ca = secured_rig
    rig, n = unique_rig(), 1500
    router = Router(tmp_path, ["--secure", str(secrets), "--rig", rig], parties)
    ep = router.endpoint
    logs, out = tmp_path / "logs", tmp_path / "run"
    peers: list[Peer] = []
    impostor = None
    try:
        sec = _secure_args(secrets, ep, rig)
        ev = Peer(
            "evaluator",
            ["--out", str(out), "--model", "coulomb", "--runs", "1", *sec],
            log_dir=logs,
            program=parties.program("evaluator"),
        )
        peers.append(ev)
        est = Peer(
            "estimator",
            ["--model", "coulomb", *sec],
            log_dir=logs,
            program=parties.program("estimator"),
        )
        peers.append(est)
        ev.wait_ready()
        est.wait_ready()
        # (a) no client certificate, or plain TCP to the TLS port; (b) another CA's certificate
        refused = [
            Stranger(parties, kind, secrets, other_ca, ep, rig, logs)
            for kind in ("no-cert", "other-ca")
        ]
        assert [s.result() for s in refused] == [{"got_in": []}] * 2
        # (c) a valid evaluator certificate that publishes measurements, run starts, estimates
        impostor = Stranger(parties, "impostor", secrets, other_ca, ep, rig, logs)
        impostor.wait_ready()
        plant = Peer(
            "plant",
            [
                "--data",
                str(dataset_dir / "test_a.csv"),
                "--limit",
                str(n),
                "--pace",
                "lockstep",
                "--no-progress",
                *sec,
            ],
            log_dir=logs,
            program=parties.program("plant"),
        )
        peers.append(plant)
        assert plant.wait(90) == 0, plant.tail(30)
        assert ev.wait(60) == 0, ev.tail(30)
        report = impostor.result()
        impostor = None
        matched, sent = report["matched"], report["sent"]
    finally:
        if impostor is not None:
            impostor.kill()
        for p in reversed(peers):
            p.stop()
    stats, router_log = router.stop()
    rows = json.loads((out / "summary.json").read_text())["runs"]
    hil = [r for r in rows if r["mode"] == "hil"]
    assert len(hil) == 1 and len(rows) == 2
    h = hil[0]
    # (a lockstep resend, when a loaded machine delays an answer past 0.25 s, shows as a
    # duplicate: harmless, and not the impostor's: its estimates never reach anyone)
    assert (h["samples"], h["received"], h["lost"]) == (n, n, 0), h
    assert h["identical_to_sim"] is True and h["transport"] == "zenoh"
    # the impostor's puts reached the router and were dropped there, each one counted
    assert all(matched.values()), matched
    assert min(sent["measurement"], sent["run"], sent["estimate"]) > 50, sent
    denied = {
        (r["client"], r["message"], r["flow"], r["key"]): r["count"] for r in stats["acl_denials"]
    }
    count = {s: denied.get(("cn=evaluator", "Put", "ingress", key(rig, s)), 0) for s in sent}
    # every put while the estimator subscribed (to the end); estimates only while the plant and
    # the evaluator were there (after they left, the impostor's own session dropped them)
    assert count["measurement"] == sent["measurement"] and count["run"] == sent["run"], denied
    assert 50 < count["estimate"] <= sent["estimate"], denied
    assert any(
        c == "cn=evaluator" and "Liveliness Token" in m and k == liveliness_key(rig, "plant")
        for c, m, _f, k in denied
    ), denied
    assert {c for c, *_ in denied} == {"cn=evaluator"}  # nothing of the real peers was denied
    assert stats["tls_refused"] >= 4, stats
    assert stats["tls_accepted"]["plant"] == 1 and stats["tls_accepted"]["evaluator"] == 2
    assert (
        "ACL denied cn=evaluator" in router_log
        and f"Put (ingress) on {key(rig, 'run')}" in router_log
    )
    assert "refused a TLS connection: peer sent no certificates" in router_log
    assert "invalid peer certificate" in router_log


@pytest.mark.timeout(90)
def test_user_password_on_top_of_tls_admits_only_the_right_pair(secrets, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("plant:plant-secret\nestimator:estimator-secret\n\nguest:guest-secret\n")
    users.chmod(0o600)
    rig = unique_rig()
    router = Router(tmp_path, ["--secure", str(secrets), "--rig", rig, "--usrpwd-file", str(users)])
    ep = router.endpoint

    def conf(role, user=None, password=None):
        return _client_conf(
            ep, _tls(secrets, role), {"user": user, "password": password} if user else None
        )

    opened = []
    try:
        assert _refused(conf("plant"))  # a certificate alone is not enough now
        assert _refused(conf("plant", "plant", "wrong"))
        assert _refused(conf("plant", "nobody", "plant-secret"))
        # the peers' --usrpwd-file: one USER:PASSWORD line
        (tmp_path / "est.txt").write_text("estimator:estimator-secret\n")
        args = parse_transport_args(
            [*_secure_args(secrets, ep, rig), "--usrpwd-file", str(tmp_path / "est.txt")]
        )
        est = ZenohTransport(zenoh_config_from_args(args, "estimator"), rig=rig)
        opened.append(est)
        got = Inbox(Decoder(Measurement))
        est.subscribe("measurement", got)
        plant = zenoh.open(conf("plant", "plant", "plant-secret"))
        opened.append(plant)
        # connects (certificate and password both valid) but is plant AND estimator: no role
        mixed = zenoh.open(conf("plant", "estimator", "estimator-secret"))
        opened.append(mixed)
        guest = zenoh.open(conf("evaluator", "guest", "guest-secret"))
        opened.append(guest)
        k = key(rig, "measurement")
        for i, s in enumerate((mixed, guest)):
            s.put(k, encode(Measurement(90 + i, 0.0, 1.0, 48.0, 25.0)))
        pub = plant.declare_publisher(k)
        assert wait_until(lambda: pub.matching_status.matching, 10)
        time.sleep(0.2)
        pub.put(encode(Measurement(1, 0.1, 1.0, 48.0, 25.0)))
        assert got.wait(1, 10)
        time.sleep(0.3)
        assert [m.seq for m in got.messages] == [1]
    finally:
        for s in reversed(opened):
            s.close()
    stats, router_log = router.stop()
    assert stats["usrpwd_refused"] >= 2, stats
    assert "user/password" in router_log


@pytest.mark.timeout(60)
def test_user_password_alone_over_tcp(tmp_path):
    """Authentication without TLS (nothing encrypted): the right password connects."""
    users = tmp_path / "users.txt"
    users.write_text("plant:s3cret\n")
    port = free_tcp_ports(["r"])["r"]
    d = router_config_dict([f"tcp/127.0.0.1:{port}"], usrpwd_file=users)
    assert "tls" not in d["transport"]["link"] and d["transport"]["link"]["protocols"] == ["tcp"]
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(d)))
    try:
        ep = f"tcp/127.0.0.1:{port}"
        assert _refused(_client_conf(ep))
        assert _refused(_client_conf(ep, usrpwd={"user": "plant", "password": "nope"}))
        assert not _refused(_client_conf(ep, usrpwd={"user": "plant", "password": "s3cret"}))
    finally:
        router.close()


def test_router_refuses_bad_options_in_one_line(tmp_path):
    usrpwd = tmp_path / "users.pw"
    usrpwd.write_text("plant:a\nestimator:b\nevaluator:c\n")
    usrpwd.chmod(0o600)
    for argv, needle in (
        (["router", "--listen", "tls/127.0.0.1:1"], "--secure DIR and/or --usrpwd-file"),
        (["router", "--listen", "tls/127.0.0.1:1", "--secure", "/nonexistent"], "/nonexistent"),
        (
            ["router", "--listen", "tls/127.0.0.1:1", "--usrpwd-file", "/nonexistent"],
            "/nonexistent",
        ),
        (
            ["router", "--listen", "tcp/127.0.0.1:1", "--usrpwd-file", str(usrpwd)]
            + ["--stats-json", "/nonexistent/stats.json"],
            "--stats-json /nonexistent/stats.json",
        ),
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "nodes.cli", *argv], capture_output=True, text=True, timeout=30
        )
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr


def test_namespace_without_security_options_still_works():
    """Callers that build their own Namespace (tools, older launchers) need no new fields."""
    conf = zenoh_config_from_args(argparse.Namespace(mode="peer", connect=[], listen=[]))
    assert json.loads(conf.get_json("mode")) == "peer"


def test_security_options_pass_through_launchers_and_stay_with_their_transport(secrets, capsys):
    from nodes.transport import transport_args

    argv = ["--secure", str(secrets), "--usrpwd-file", "u.txt", "--connect", "tls/127.0.0.1:9"]
    again = transport_args(parse_transport_args(argv))
    args = parse_transport_args(again)
    assert (args.secure, args.usrpwd_file, args.connect) == (str(secrets), "u.txt", argv[-1:])
    assert cli.main(["estimator", "--transport", "udp", "--secure", str(secrets)]) == 2
    assert "--secure is for --transport zenoh" in capsys.readouterr().err


def test_an_estimator_never_sees_the_reference_not_even_by_wildcard(secrets):
    """The paper's premise, enforced by the router: only the evaluator receives the reference."""
    ep = f"tls/127.0.0.1:{free_tcp_ports(['r'])['r']}"
    rig = unique_rig()
    router = zenoh.open(router_config([ep], secure_dir=secrets, rigs=[rig]))
    sessions = [router]
    try:
        got: dict[str, list[str]] = {}
        for name, role, kexpr in (
            ("exact", "estimator", key(rig, "reference")),
            ("wildcard", "estimator", f"soc-hil/{rig}/**"),
            ("evaluator", "evaluator", key(rig, "reference")),
        ):
            s = zenoh.open(_client_conf(ep, _tls(secrets, role)))
            sessions.append(s)
            got[name] = []
            s.declare_subscriber(kexpr, lambda smp, n=name: got[n].append(str(smp.key_expr)))
        plant = zenoh.open(_client_conf(ep, _tls(secrets, "plant")))
        sessions.append(plant)
        pub = plant.declare_publisher(key(rig, "reference"))
        assert wait_until(lambda: pub.matching_status.matching, 10)
        time.sleep(0.2)
        pub.put(b"true soc")
        assert wait_until(lambda: got["evaluator"], 10)
        time.sleep(0.3)
        assert got == {"exact": [], "wildcard": [], "evaluator": [key(rig, "reference")]}
    finally:
        for s in reversed(sessions):
            s.close()


def test_clients_check_the_routers_name_against_the_endpoint_host(tmp_path):
    """Why `--hosts` matters: certificates for `localhost` only; the router is reached by name
    (DNS SAN) but not by the address 127.0.0.1 (no IP SAN), whatever the CA says."""
    d = tmp_path / "s"
    write_bundle(d, ["localhost"], days=1)
    port = free_tcp_ports(["r"])["r"]
    router = zenoh.open(router_config([f"tls/127.0.0.1:{port}"], secure_dir=d))
    try:
        assert not _refused(_client_conf(f"tls/localhost:{port}", _tls(d, "plant")))
        assert _refused(_client_conf(f"tls/127.0.0.1:{port}", _tls(d, "plant")))
    finally:
        router.close()


if __name__ == "__main__":
    sys.exit(stranger_main(sys.argv[1:]))
