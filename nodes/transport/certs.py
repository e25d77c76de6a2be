"""Write a certificate authority and one certificate per role for mutual TLS (Zenoh ``tls/``).

Files in DIR: ``ca.pem`` / ``ca-key.pem`` (the CA), and ``ROLE.pem`` / ``ROLE-key.pem`` for
ROLE = plant, estimator, evaluator, router. Each role certificate has the common name (CN) =
the role (what the router's access control matches), is signed by the CA, and names every
--hosts entry as a subject alternative name (an IP address entry for an address, a DNS entry for
a name): a client checks the router's certificate against the host of its ``tls/HOST:PORT``
endpoint, so HOST must be among --hosts. Keys are ECDSA P-256, PKCS#8 PEM, mode 0600 (a new DIR
is 0700). Existing files are never overwritten unless --force; copy to each host only its own
ROLE.pem, ROLE-key.pem and ca.pem (ca-key.pem signs new certificates: keep it off the rig).
Needs the ``cryptography`` package (``[secure]``).

Examples:
  soc-hil certs --out secrets
  soc-hil certs --out secrets --hosts 127.0.0.1,localhost,192.168.1.5,rig.lab --days 90
  soc-hil router --listen tls/127.0.0.1:7447 --secure secrets
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from codec.keys import ROLES
from nodes.errors import UserError

log = logging.getLogger(__name__)

#: roles that get a certificate: the three peers and the router
CERT_ROLES: tuple[str, ...] = (*ROLES, "router")
DEFAULT_HOSTS: tuple[str, ...] = ("127.0.0.1", "localhost")
DEFAULT_DAYS = 365
CA_NAME = "soc-hil CA"
CA_FILE, CA_KEY_FILE = "ca.pem", "ca-key.pem"


def cert_file(role: str) -> str:
    return f"{role}.pem"


def key_file(role: str) -> str:
    return f"{role}-key.pem"


def bundle_files(roles: Iterable[str] = CERT_ROLES) -> list[str]:
    """Names of every file `write_bundle` writes (CA first)."""
    out = [CA_FILE, CA_KEY_FILE]
    for role in roles:
        out += [cert_file(role), key_file(role)]
    return out


def parse_hosts(text: str) -> list[str]:
    """``127.0.0.1,localhost`` -> ['127.0.0.1', 'localhost']; ValueError naming a bad entry."""
    hosts = [h.strip() for h in str(text).split(",") if h.strip()]
    if not hosts:
        raise ValueError(f"bad hosts {text!r}: expected e.g. 127.0.0.1,localhost")
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            continue
        except ValueError:
            pass
        labels = h.rstrip(".").split(".")
        ok = all(
            0 < len(lab) <= 63
            and all(c.isalnum() or c == "-" for c in lab)
            and not lab.startswith("-")
            and lab.isascii()
            for lab in labels
        )
        if not ok:
            raise ValueError(f"bad host {h!r} in {text!r}: expected an IP address or a DNS name")
    return hosts


def _san(hosts: Sequence[str]):
    from cryptography import x509

    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _name(common_name: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "soc-hil"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _key_usage(ca: bool):
    """Key usage of a certificate: signatures only; a CA also signs certificates and CRLs."""
    from cryptography import x509

    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def make_ca(days: int = DEFAULT_DAYS, common_name: str = CA_NAME):
    """(private key, self-signed CA certificate) valid for `days` days from now (minus 1 h)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    name = _name(common_name)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(ca=True), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_cert(ca_key, ca_cert, common_name: str, hosts: Sequence[str], days: int = DEFAULT_DAYS):
    """(private key, certificate) with CN `common_name`, SANs `hosts`, signed by the CA; usable
    as a TLS server and client certificate (a role may listen or connect)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    not_after = min(now + datetime.timedelta(days=days), ca_cert.not_valid_after_utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1))
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(ca=False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(_san(hosts), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _write(path: Path, data: bytes, mode: int) -> None:
    """Create `path` with `mode` from the start (a key is never readable by others, not even
    briefly); the caller has checked (or --force allowed) that it may be replaced."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # in case the umask took bits away from a public file


def write_bundle(
    out_dir: str | Path,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    days: int = DEFAULT_DAYS,
    *,
    force: bool = False,
    roles: Sequence[str] = CERT_ROLES,
) -> list[Path]:
    """Write the CA and a certificate + key per role into `out_dir` (created if missing); the
    paths written. FileExistsError naming the first existing file unless `force`."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} is not a directory")
    names = bundle_files(roles)
    if not force:
        for name in names:
            if (out / name).exists():
                raise FileExistsError(f"{out / name} exists (use --force to overwrite)")
    if not out.exists():
        out.mkdir(parents=True, mode=0o700)  # a new folder of secrets is private too
    ca_key, ca_cert = make_ca(days)
    files = [(CA_FILE, cert_pem(ca_cert), 0o644), (CA_KEY_FILE, key_pem(ca_key), 0o600)]
    for role in roles:
        key, cert = make_cert(ca_key, ca_cert, role, hosts, days)
        files += [(cert_file(role), cert_pem(cert), 0o644), (key_file(role), key_pem(key), 0o600)]
    written = []
    for name, data, mode in files:
        _write(out / name, data, mode)
        written.append(out / name)
    log.info("wrote %d files to %s (hosts %s, %d days)", len(written), out, ",".join(hosts), days)
    return written


def _hosts_arg(text: str) -> list[str]:
    try:
        return parse_hosts(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _days_arg(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 36500:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number of days 1..36500")
    return int(text)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    parser.add_argument(
        "--days",
        type=_days_arg,
        default=DEFAULT_DAYS,
        metavar="N",
        help="validity in days of the CA and the certificates (default: %(default)s)",
    )
    parser.add_argument(
        "--hosts",
        type=_hosts_arg,
        default=list(DEFAULT_HOSTS),
        metavar="H1,H2",
        help="subject alternative names: the hosts (IP addresses or DNS names) the router is "
        f"reached at, as in tls/HOST:PORT (default: {','.join(DEFAULT_HOSTS)})",
    )
    parser.add_argument("--force", action="store_true", help="overwrite existing files")


def run(args: argparse.Namespace) -> int:
    try:
        import cryptography  # noqa: F401
    except ImportError:
        raise UserError(
            "soc-hil certs needs the cryptography package: pip install 'soc-hil[secure]'"
        ) from None
    try:
        written = write_bundle(args.out, args.hosts, args.days, force=args.force)
    except (FileExistsError, NotADirectoryError) as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"cannot write to --out {args.out!r}: {exc}") from None
    for path in written:
        print(path)
    return 0
