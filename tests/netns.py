"""Network hosts for tests: each party in its own Linux network namespace, on one private LAN.

``with network_hosts(["router", "plant"]) as net:`` creates one namespace per name (plus one
holding the LAN's bridge), each with ``lo`` and an ``eth0`` on the bridge, addressed in a
private /24 (``10.213.X.0/24``, X random among those the host has no route or address in);
``net.ip[name]`` is its address, ``net.run(name, argv)`` starts a process in it
(`subprocess.Popen` of ``ip netns exec NS argv...``) and ``net.prefix(name)`` is that command's
head (for launchers taking a program). At the end, even on failure, every process in the
namespaces is ended (SIGTERM, then SIGKILL) and the namespaces are deleted, which deletes their
links and the bridge.

Nothing is created in the host's own namespace: the bridge lives in a namespace of its own and
each veth pair is created there with its other end moved straight into its host's namespace, so
the host's links, addresses and routes are never touched, and concurrent runs (names carry the
pid and a random tag) are separate LANs. Nothing here scouts or multicasts: the processes run
say where to connect.

Needs root (uid 0) and a working ``ip netns``; otherwise `network_hosts` calls `pytest.skip`
with the reason.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import random
import re
import shutil
import signal
import subprocess
import time
import uuid
from collections.abc import Iterator, Sequence

import pytest

PREFIX = "sochil"
#: the /24s tried: 10.213.X.0/24
SUPERNET = ipaddress.ip_network("10.213.0.0/16")
_ROUTE_TYPES = {
    "unicast",
    "local",
    "broadcast",
    "multicast",
    "anycast",
    "blackhole",
    "unreachable",
    "prohibit",
    "throw",
    "nat",
}


def _ip(*args: str, check: bool = True) -> str:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc.stdout


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root (uid 0)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"{PREFIX}-{os.getpid()}-probe-{uuid.uuid4().hex[:6]}"
    proc = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if proc.returncode != 0:
        return f"`ip netns add` fails: {proc.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def host_networks() -> list[ipaddress.IPv4Network]:
    """IPv4 networks the host routes (any table; not the default route) or has addresses in."""
    nets = []
    for line in _ip("-4", "-o", "route", "show", "table", "all").splitlines():
        words = line.split()
        if words and words[0] in _ROUTE_TYPES:
            words = words[1:]
        if words and words[0] != "default":
            with contextlib.suppress(ValueError):
                nets.append(ipaddress.ip_network(words[0], strict=False))
    for m in re.finditer(r"\sinet (\S+)", _ip("-4", "-o", "addr", "show")):
        nets.append(ipaddress.ip_interface(m.group(1)).network)
    return [n for n in nets if n.prefixlen > 0]


def free_subnet() -> ipaddress.IPv4Network:
    """A random 10.213.X.0/24 that overlaps nothing the host routes or is addressed in."""
    taken = host_networks()
    candidates = list(SUPERNET.subnets(new_prefix=24))
    random.shuffle(candidates)
    for net in candidates:
        if not any(net.overlaps(t) for t in taken):
            return net
    raise RuntimeError(f"every /24 of {SUPERNET} is routed on this host")


class Hosts:
    """The namespaces of one `network_hosts` block."""

    def __init__(self, names: Sequence[str], subnet: ipaddress.IPv4Network) -> None:
        tag = f"{PREFIX}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.subnet = subnet
        self.switch = f"{tag}-lan"
        #: name -> namespace name
        self.ns = {n: f"{tag}-{re.sub(r'[^A-Za-z0-9_.-]', '_', n)}" for n in names}
        #: name -> IPv4 address of its eth0
        self.ip = {n: str(subnet.network_address + i + 1) for i, n in enumerate(names)}
        self.procs: list[subprocess.Popen] = []

    def prefix(self, name: str) -> list[str]:
        """The command head running a program in `name`'s namespace."""
        return ["ip", "netns", "exec", self.ns[name]]

    def run(self, name: str, argv: Sequence[str], **popen_kw) -> subprocess.Popen:
        """Start `argv` in `name`'s namespace (ended at the latest when the block ends)."""
        proc = subprocess.Popen([*self.prefix(name), *argv], **popen_kw)
        self.procs.append(proc)
        return proc

    def _all(self) -> list[str]:
        return [*self.ns.values(), self.switch]

    def _create(self) -> None:
        _ip("netns", "add", self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for i, (name, ns) in enumerate(self.ns.items()):
            _ip("netns", "add", ns)
            port = f"p{i}"
            _ip("-n", self.switch, "link", "add", port, "type", "veth", "peer", "eth0", "netns", ns)
            _ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{self.ip[name]}/{self.subnet.prefixlen}", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def _pids(self) -> list[int]:
        existing = set(_ip("netns", "list", check=False).split())
        pids = []
        for ns in self._all():
            if ns in existing:
                pids += [int(p) for p in _ip("netns", "pids", ns, check=False).split()]
        return pids

    def _destroy(self, grace_s: float = 5.0) -> None:
        """End every process in the namespaces (SIGTERM, SIGKILL after `grace_s`), then delete
        the namespaces (and with them their links and the bridge)."""
        for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 10.0)):
            pids = self._pids()
            if not pids:
                break
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, sig)
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline:
                for proc in self.procs:  # reap ours (a zombie is in no namespace)
                    proc.poll()
                if not self._pids():
                    break
                time.sleep(0.05)
        for proc in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(1)
        existing = set(_ip("netns", "list", check=False).split())
        errors = []
        for ns in self._all():
            if ns in existing:
                proc = subprocess.run(["ip", "netns", "del", ns], capture_output=True, text=True)
                if proc.returncode != 0:
                    errors.append(f"ip netns del {ns}: {proc.stderr.strip()}")
        if errors:
            raise RuntimeError("; ".join(errors))


@contextlib.contextmanager
def network_hosts(names: Sequence[str]) -> Iterator[Hosts]:
    """One network namespace per name on a private LAN (see the module docstring)."""
    if len(set(names)) != len(names) or not 0 < len(names) < 250:
        raise ValueError(f"need 1..249 distinct names, got {list(names)}")
    reason = unavailable()
    if reason:
        pytest.skip(reason)
    hosts = Hosts(names, free_subnet())
    try:
        hosts._create()
        yield hosts
    finally:
        hosts._destroy()
