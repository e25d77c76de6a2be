"""The secured Zenoh rig as data: certificate files, user/password files, the client's TLS
settings and the router's access control (ACL), all pure functions of their inputs (dicts, no
zenoh import), so tests can read what a config says.

Topology: one router (``soc-hil router``) with mutual TLS and an ACL, the three peers as its
clients (``--secure DIR``), scouting off. Peers never link to each other directly: a direct
peer-to-peer link would bypass the router's ACL.

ACL (default deny), per rig, for the subject of each role (certificate common name = role, and
username = role when the router has a user/password dictionary):

- publish (``put`` ingress): plant -> measurement, reference, run; estimator -> estimate;
- receive (``put`` egress) and subscribe (``declare_subscriber`` ingress): plant <- estimate;
  estimator <- measurement, run; evaluator <- all four streams;
- learn which streams have subscribers (``declare_subscriber`` egress, all four streams, every
  role): a publisher needs it for its matching status, and it makes a wrong-role put reach the
  router, which drops it and logs it (a client that did not know of a subscriber would drop the
  put itself, silently);
- liveliness: each role declares only its own token ``soc-hil/RIG/alive/ROLE``
  (``liveliness_token`` ingress) and may watch and receive those of its rig (``alive/*``).
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from codec.keys import (
    ROLES,
    STREAM_PATHS,
    STREAMS,
    alive_prefix,
    key,
    liveliness_key,
    validate_rig,
)

log = logging.getLogger(__name__)

#: stream -> the role that publishes it (the first chunk of its key below ``soc-hil/<rig>/``)
PUBLISHER_ROLE: dict[str, str] = {s: path.split("/")[0] for s, path in STREAM_PATHS.items()}
#: role -> streams it subscribes to
SUBSCRIBED: dict[str, tuple[str, ...]] = {
    "plant": ("estimate",),
    "estimator": ("measurement", "run"),
    "evaluator": STREAMS,
}
_USER = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-@]{0,63}")


@dataclass(frozen=True)
class SecureFiles:
    """The PEM files of one role in a ``soc-hil certs`` folder."""

    ca: Path
    cert: Path
    key: Path


def secure_files(directory: str | Path, role: str) -> SecureFiles:
    """DIR/ca.pem, DIR/<role>.pem, DIR/<role>-key.pem; FileNotFoundError naming a missing one."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"--secure {directory}: no such folder (make one: soc-hil certs)")
    files = SecureFiles(d / "ca.pem", d / f"{role}.pem", d / f"{role}-key.pem")
    for path in (files.ca, files.cert, files.key):
        if not path.is_file():
            raise FileNotFoundError(
                f"--secure {directory}: missing {path} (soc-hil certs writes ca.pem, "
                f"<role>.pem and <role>-key.pem)"
            )
    _check_pem(files, directory)
    if loose_permissions(files.key):  # as for --usrpwd-file: a warning, the owner decides
        log.warning(
            "%s can be read by others (chmod 600 %s): anyone who reads it is the %s", files.key,
            files.key, role,
        )  # fmt: skip
    return files


def _check_pem(files: SecureFiles, directory: str | Path) -> None:
    """ValueError naming the file when a --secure file is not what its name says (checked
    here: zenoh would only report a failed connection, blaming the router)."""
    import ssl

    for path, marker, what in (
        (files.ca, "-----BEGIN CERTIFICATE-----", "a PEM certificate"),
        (files.cert, "-----BEGIN CERTIFICATE-----", "a PEM certificate"),
        (files.key, "PRIVATE KEY-----", "a PEM private key"),
    ):
        try:
            text = path.read_text(encoding="ascii", errors="replace")
        except OSError as exc:
            raise ValueError(f"--secure {directory}: cannot read {path}: {exc.strerror}") from None
        if marker not in text:
            raise ValueError(f"--secure {directory}: {path} is not {what}")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    try:
        ctx.load_verify_locations(cafile=str(files.ca))
    except ssl.SSLError as exc:
        raise ValueError(
            f"--secure {directory}: {files.ca} is not a usable CA certificate ({exc.reason})"
        ) from None
    try:
        ctx.load_cert_chain(str(files.cert), str(files.key))
    except ssl.SSLError as exc:
        raise ValueError(
            f"--secure {directory}: {files.cert} and {files.key} are not a certificate and "
            f"its private key ({exc.reason})"
        ) from None


def _credential_lines(path: Path, what: str) -> list[tuple[str, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} {path}: cannot read: {exc}") from None
    out = []
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        user, sep, password = line.partition(":")
        user, password = user.strip(), password.strip()
        if not sep or not _USER.fullmatch(user) or not password:
            raise ValueError(
                f"{what} {path} line {n}: expected USER:PASSWORD (USER 1-64 characters from "
                "A-Za-z0-9_.-@, PASSWORD not empty; no comments)"
            )
        out.append((user, password))
    return out


def read_usrpwd_file(path: str | Path) -> tuple[str, str]:
    """A peer's credentials: the file holds exactly one line ``USER:PASSWORD``."""
    lines = _credential_lines(Path(path), "--usrpwd-file")
    if len(lines) != 1:
        raise ValueError(
            f"--usrpwd-file {path}: expected exactly one USER:PASSWORD line, found {len(lines)}"
        )
    return lines[0]


def read_dictionary_file(path: str | Path) -> dict[str, str]:
    """The router's user/password dictionary (zenoh's format: one ``USER:PASSWORD`` per line,
    blank lines ignored); ValueError naming the file and line."""
    lines = _credential_lines(Path(path), "--usrpwd-file")
    if not lines:
        raise ValueError(f"--usrpwd-file {path}: no USER:PASSWORD line")
    users = [u for u, _ in lines]
    dup = next((u for u in users if users.count(u) > 1), None)
    if dup:
        raise ValueError(f"--usrpwd-file {path}: user {dup!r} given twice")
    return dict(lines)


def loose_permissions(path: str | Path) -> bool:
    """True when a secret file can be read by the group or others."""
    try:
        return bool(os.stat(path).st_mode & 0o077)
    except OSError:
        return False


def endpoint_protocol(endpoint: str) -> str:
    return str(endpoint).partition("/")[0]


def endpoint_list(value) -> list[str]:
    """Endpoints of a zenoh ``connect``/``listen`` value: a list, or a dict per mode."""
    if value is None:
        return []
    if isinstance(value, dict):
        return [str(e) for v in value.values() for e in (v or [])]
    return [str(e) for e in value]


def check_tls_endpoints(endpoints: Iterable[str], what: str) -> None:
    """ValueError naming the first endpoint that is not ``tls/...``."""
    for ep in endpoints:
        if endpoint_protocol(ep) != "tls":
            raise ValueError(
                f"{what} {ep!r}: --secure speaks only TLS with verified certificates; "
                f"use tls/{str(ep).partition('/')[2] or 'HOST:PORT'}"
            )


def tls_client_section(files: SecureFiles) -> dict:
    """``transport/link/tls`` of a client: verify the router against the CA and its name
    against the endpoint's host, present the role's certificate."""
    return {
        "root_ca_certificate": str(files.ca),
        "connect_certificate": str(files.cert),
        "connect_private_key": str(files.key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def tls_router_section(files: SecureFiles) -> dict:
    """``transport/link/tls`` of the router: its certificate, and client certificates required
    and verified against the CA."""
    return {
        "root_ca_certificate": str(files.ca),
        "listen_certificate": str(files.cert),
        "listen_private_key": str(files.key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def _rule(rule_id: str, messages: Sequence[str], flow: str, keys: Sequence[str]) -> dict:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": "allow",
        "key_exprs": sorted(set(keys)),
    }


def role_rules(role: str, rigs: Sequence[str]) -> list[dict]:
    """The ACL rules (all ``allow``) of `role` on `rigs` (see the module docstring)."""
    published = [s for s, who in PUBLISHER_ROLE.items() if who == role]
    subscribed = SUBSCRIBED.get(role, ())
    alive_all = [alive_prefix(r) for r in rigs]
    wanted = [
        ("publish", ["put"], "ingress", [key(r, s) for r in rigs for s in published]),
        (
            "subscribe",
            ["declare_subscriber"],
            "ingress",
            [key(r, s) for r in rigs for s in subscribed],
        ),
        ("receive", ["put"], "egress", [key(r, s) for r in rigs for s in subscribed]),
        (
            "see-subscribers",
            ["declare_subscriber"],
            "egress",
            [key(r, s) for r in rigs for s in STREAMS],
        ),
        ("alive", ["liveliness_token"], "ingress", [liveliness_key(r, role) for r in rigs]),
        (
            "watch-alive",
            ["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            alive_all,
        ),
        ("see-alive", ["liveliness_token", "declare_liveliness_subscriber"], "egress", alive_all),
    ]
    return [_rule(f"{role}-{name}", m, flow, keys) for name, m, flow, keys in wanted if keys]


def acl_section(
    rigs: Sequence[str] = ("default",),
    *,
    by_cert: bool = True,
    by_user: bool = False,
    roles: Sequence[str] = ROLES,
) -> dict:
    """The router's ``access_control`` section (see the module docstring): default deny, one
    subject per role (common name and/or username = the role), one policy per role."""
    if not (by_cert or by_user):
        raise ValueError("the ACL needs subjects by certificate, by username, or both")
    rigs = [validate_rig(r) for r in rigs]
    if not rigs:
        raise ValueError("no rig for the ACL")
    rules: list[dict] = []
    policies: list[dict] = []
    subjects: list[dict] = []
    for role in roles:
        mine = role_rules(role, rigs)
        rules += mine
        subject: dict = {"id": role}
        if by_cert:
            subject["cert_common_names"] = [role]
        if by_user:
            subject["usernames"] = [role]
        subjects.append(subject)
        policies.append(
            {"id": f"{role}-policy", "rules": [r["id"] for r in mine], "subjects": [role]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def allowed(acl: Mapping, role: str, message: str, flow: str, key_expr: str) -> bool:
    """Whether `acl` (an `acl_section`) lets `role` do `message` in `flow` on the literal key
    `key_expr` (a rule's ``*`` matches one chunk): what the router will decide, for tests."""
    policy = next((p for p in acl["policies"] if role in p["subjects"]), None)
    if policy is None:
        return acl["default_permission"] == "allow"
    rules = {r["id"]: r for r in acl["rules"]}
    for rule_id in policy["rules"]:
        r = rules[rule_id]
        if (
            message in r["messages"]
            and flow in r["flows"]
            and any(_key_matches(k, key_expr) for k in r["key_exprs"])
        ):
            return r["permission"] == "allow"
    return acl["default_permission"] == "allow"


def _key_matches(pattern: str, literal: str) -> bool:
    p, lit = pattern.split("/"), literal.split("/")
    return len(p) == len(lit) and all(a == "*" or a == b for a, b in zip(p, lit, strict=True))


def router_config_dict(
    listen: Sequence[str],
    *,
    secure_dir: str | Path | None = None,
    usrpwd_file: str | Path | None = None,
    rigs: Sequence[str] = ("default",),
    check_files: bool = True,
) -> dict:
    """The whole zenoh config of the secured router, as a dict (``json.dumps`` it into
    ``zenoh.Config.from_json5``). With `secure_dir`: mutual TLS, TLS endpoints only, subjects by
    certificate common name; with `usrpwd_file` (a dictionary): user/password authentication,
    subjects by username (both given: a client must match both). `check_files`: the files
    must exist (FileNotFoundError/ValueError naming them)."""
    listen = list(listen)
    if not listen:
        raise ValueError("the router needs at least one --listen endpoint, e.g. tls/0.0.0.0:7447")
    if secure_dir is None and usrpwd_file is None:
        raise ValueError(
            "a router without --secure or --usrpwd-file cannot tell roles apart "
            "(for an open rig run any peer with --mode router)"
        )
    link: dict = {}
    auth: dict = {}
    if secure_dir is not None:
        check_tls_endpoints(listen, "--listen")
        d = Path(secure_dir)
        files = (
            secure_files(d, "router")
            if check_files
            else SecureFiles(d / "ca.pem", d / "router.pem", d / "router-key.pem")
        )
        link["tls"] = tls_router_section(files)
    if usrpwd_file is not None:
        if check_files:
            read_dictionary_file(usrpwd_file)
        auth["usrpwd"] = {"dictionary_file": str(usrpwd_file)}
    link["protocols"] = sorted({endpoint_protocol(ep) for ep in listen})
    transport: dict = {"link": link}
    if auth:
        transport["auth"] = auth
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": acl_section(
            rigs, by_cert=secure_dir is not None, by_user=usrpwd_file is not None
        ),
    }


def client_security_dict(
    role: str,
    *,
    secure_dir: str | Path | None = None,
    usrpwd_file: str | Path | None = None,
) -> dict:
    """The config keys (slash paths -> values) that `--secure` / `--usrpwd-file` set on a
    peer's client session; FileNotFoundError/ValueError naming a bad file."""
    out: dict = {}
    if secure_dir is not None:
        out["mode"] = "client"
        out["transport/link/protocols"] = ["tls"]
        out["transport/link/tls"] = tls_client_section(secure_files(secure_dir, role))
        out["scouting/multicast/enabled"] = False
        out["scouting/gossip/enabled"] = False
        out["listen/endpoints"] = []
    if usrpwd_file is not None:
        user, password = read_usrpwd_file(usrpwd_file)
        if loose_permissions(usrpwd_file):
            log.warning("--usrpwd-file %s can be read by others (chmod 600 it)", usrpwd_file)
        out["transport/auth/usrpwd"] = {"user": user, "password": password}
    return out
