"""Raw UDP transport (the paper's link): one msgpack message per datagram, one socket per stream.

Each stream a peer uses has one IPv4 UDP socket with a *local* address (``--udp-listen
STREAM=HOST:PORT``) and *remote* addresses (``--udp-peer STREAM=HOST:PORT``, repeatable):

- a subscribed stream binds its local address; only datagrams whose source matches one of its
  remote addresses are accepted (port 0 = any port of that host; ``0.0.0.0:0`` = anyone). The
  others are dropped and counted as ``strangers``; datagrams over `MAX_PAYLOAD_BYTES` are dropped
  and counted as ``oversized``. One receiver thread serves all sockets of a transport, so
  callbacks run in the order datagrams are read, across streams (when several sockets are
  readable at once, ``run`` goes first); `close()` stops it.
- a published stream sends every message to each of its remote addresses (fan-out), from its
  local address if given (else an ephemeral port).

Subscriber probe (`wait_for_subscribers`): the publisher sends an empty datagram to each remote
address until each has answered with an empty datagram (a receiver answers a probe from an
accepted source). An empty datagram is never a message. A foreign receiver that does not answer
probes simply makes `wait_for_subscribers` return False at its timeout; sending works anyway.

UDP does not retransmit: a sender that outruns its receiver loses datagrams. Lockstep pacing, or
sequence numbers checked by the receiver, are the remedy; this transport never blocks on a peer.
Liveliness does not exist on UDP: `declare_alive` is a no-op and `wait_for_alive` returns True.

**No authentication by default**: anyone who can send from an accepted source address (which is
easy to spoof on a LAN) can inject messages, and everything travels in clear. With a shared key
(``key=``, ``--udp-key-file``) every datagram is ``payload || HMAC-SHA256(key, payload)`` (32
bytes); a keyed receiver drops and counts (``bad_tag``) every datagram whose tag is missing or
wrong, before the callback. Probes are tagged too (an empty payload and its tag) and a keyed
receiver answers only tagged probes, so a peer with a wrong or missing key fails its start-up
wait instead of losing every message. The tag authenticates, it does not encrypt, and it does
not stop a replay of a recorded datagram within a run (the receivers' ``seq`` checks make old
samples stale; a probe's tag is constant).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from codec.keys import DEFAULT_RIG, STREAMS, validate_rig
from codec.messages import MAX_PAYLOAD_BYTES
from nodes.errors import UserError
from nodes.transport.base import (
    Callback,
    Delivery,
    LatestSlot,
    RateLimited,
    Rehearsal,
    StreamCounters,
    check_payload,
    check_stream,
)

log = logging.getLogger(__name__)

#: receive buffer: room for a burst of ~2000 datagrams while the receiver is busy
RCVBUF_BYTES = 4 * 1024 * 1024
#: bytes of the HMAC-SHA256 tag appended to every datagram when a key is set
TAG_BYTES = 32
#: shortest accepted key (bytes); see `read_key_file`
MIN_KEY_BYTES = 16
#: what a receiver reads per datagram: a full message, its tag, and one byte to see oversize
RECV_BYTES = MAX_PAYLOAD_BYTES + TAG_BYTES + 1


def read_key_file(path: str | os.PathLike) -> bytes:
    """The shared UDP key: the file's bytes without surrounding whitespace, at least
    `MIN_KEY_BYTES` (e.g. ``python -c "import secrets; print(secrets.token_hex(32))" > rig.key``:
    the 64 hex characters are the key). ValueError/FileNotFoundError naming the file."""
    try:
        data = Path(path).read_bytes().strip()
    except FileNotFoundError:
        raise FileNotFoundError(f"--udp-key-file {path}: no such file") from None
    except OSError as exc:
        raise ValueError(f"--udp-key-file {path}: cannot read: {exc}") from None
    if len(data) < MIN_KEY_BYTES:
        raise ValueError(
            f"--udp-key-file {path}: key of {len(data)} bytes, expected at least {MIN_KEY_BYTES}"
        )
    with contextlib.suppress(OSError):
        if os.stat(path).st_mode & 0o077:
            log.warning("--udp-key-file %s can be read by others (chmod 600 it)", path)
    return data


class BindError(UserError, ValueError):
    """A socket that cannot be bound (a port in use, an address not of this host): a mistake
    of the configuration, reported as one line."""


class Tagger:
    """Appends and checks the HMAC-SHA256 tag of one key."""

    def __init__(self, key: bytes) -> None:
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"UDP key of {len(key)} bytes, expected at least {MIN_KEY_BYTES}")
        self._key = bytes(key)

    def tag(self, payload: bytes) -> bytes:
        return hmac.new(self._key, payload, hashlib.sha256).digest()

    def seal(self, payload: bytes) -> bytes:
        """`payload` followed by its tag."""
        return payload + self.tag(payload)

    def open(self, data: bytes) -> bytes | None:
        """The payload of a sealed datagram, or None when its tag is missing or wrong."""
        if len(data) < TAG_BYTES:
            return None
        payload, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
        return payload if hmac.compare_digest(tag, self.tag(payload)) else None


@dataclass(frozen=True)
class Addr:
    """An IPv4 socket address; port 0 means "any port" (remote) or "ephemeral" (local)."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.host}:{self.port}"


def parse_addr(text: str, what: str = "address") -> Addr:
    """``HOST:PORT`` -> Addr with HOST resolved to an IPv4 address; ValueError naming `text`."""
    host, sep, port_text = str(text).rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"bad {what} {text!r}: expected HOST:PORT with PORT 0..65535")
    try:
        ip = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except (OSError, IndexError):
        raise ValueError(f"bad {what} {text!r}: cannot resolve host {host!r} (IPv4)") from None
    return Addr(ip, int(port_text))


def parse_stream_addr(text: str, what: str) -> tuple[str, Addr]:
    """``STREAM=HOST:PORT`` -> (stream, Addr); ValueError naming the bad part."""
    stream, sep, addr = str(text).partition("=")
    if not sep:
        raise ValueError(f"bad {what} {text!r}: expected STREAM=HOST:PORT")
    if stream not in STREAMS:
        raise ValueError(f"bad {what} {text!r}: unknown stream {stream!r}; use {list(STREAMS)}")
    return stream, parse_addr(addr, what)


def _accepts(peers: tuple[Addr, ...], source: tuple[str, int]) -> bool:
    host, port = source[0], source[1]
    for p in peers:
        if (p.host == "0.0.0.0" or p.host == host) and (p.port == 0 or p.port == port):
            return True
    return False


class UdpPublisher:
    """`Publisher` of one stream: sends each payload to every remote address of the stream."""

    def __init__(
        self,
        stream: str,
        sock: socket.socket,
        peers: tuple[Addr, ...],
        counters: StreamCounters,
        limiter: RateLimited,
        tagger: Tagger | None = None,
    ) -> None:
        self.stream = stream
        self.sock = sock
        self.peers = peers
        self._targets = [(p.host, p.port) for p in peers]
        self._counters = counters
        self._limiter = limiter
        self._tagger = tagger
        self._probe = tagger.seal(b"") if tagger else b""

    def put(self, payload: bytes) -> None:
        check_payload(payload)
        data = self._tagger.seal(payload) if self._tagger else payload
        for target in self._targets:
            try:
                self.sock.sendto(data, target)
            except OSError as exc:  # e.g. ENOBUFS, no route: UDP is lossy anyway, keep going
                self._counters.send_errors += 1
                self._limiter.warning(
                    f"{self.stream}:send", "%s: send to %s:%s failed: %s", self.stream, *target, exc
                )
            else:
                self._counters.sent += 1

    def probe(self, timeout_s: float, every: bool = True) -> bool:
        """Send empty probes until every remote address answered (`every` False: any one);
        False after `timeout_s`."""
        pending = set(self._targets)
        need = 0 if every else max(len(pending) - 1, 0)  # how many may stay unanswered
        deadline = time.monotonic() + timeout_s
        interval = 0.01
        while len(pending) > need:
            for target in pending:
                with contextlib.suppress(OSError):
                    self.sock.sendto(self._probe, target)
            wait_until = min(deadline, time.monotonic() + interval)
            while len(pending) > need:
                left = wait_until - time.monotonic()
                if left <= 0 or not select.select([self.sock], [], [], left)[0]:
                    break
                try:
                    data, source = self.sock.recvfrom(RECV_BYTES)
                except OSError:  # ICMP port unreachable etc.: the receiver is not up yet
                    continue
                if data == self._probe:  # an answer (tagged like the probe when keyed)
                    src = (source[0], source[1])
                    # a receiver bound to 0.0.0.0 answers from the address the probe reached
                    match = (
                        src
                        if src in pending
                        else next((t for t in pending if t[1] == src[1]), None)
                    )
                    pending.discard(match)
            if time.monotonic() >= deadline:
                break
            interval = min(interval * 2, 0.2)
        return len(pending) <= need


#: when several sockets are readable at once, the control stream goes first (a run's start must
#: reach the peer before its first sample)
_PRIORITY = {"run": 0}


class _Entry:
    """One listened stream: its socket, accepted sources and delivery."""

    def __init__(
        self,
        stream: str,
        sock: socket.socket,
        peers: tuple[Addr, ...],
        delivery: Delivery,
        slot: LatestSlot | None,
        tagger: Tagger | None = None,
        rehearsal: Rehearsal | None = None,
    ) -> None:
        self.stream = stream
        self.rehearsal = rehearsal
        self.sock = sock
        self.peers = peers
        self.delivery = delivery
        self.slot = slot
        self.tagger = tagger
        self.probe_answer = tagger.seal(b"") if tagger else b""
        self.deliver = slot.offer if slot is not None else delivery
        self.priority = _PRIORITY.get(stream, 1)


def poll_awake(poller: select.poll, until_s: float) -> list[tuple[int, int]]:
    """`poller`'s events, polled without sleeping until some come or `until_s` (monotonic)
    passes (then none): a datagram is read with no wake-up of the thread."""
    events = poller.poll(0)
    while not events and time.monotonic() < until_s:
        events = poller.poll(0)
    return events


class _ReceiverLoop:
    """One thread that serves every listened socket of a transport: callbacks run in the order
    datagrams are read, across streams (one thread per socket could not keep that order).
    Woken by a pipe to add sockets or to stop."""

    def __init__(self, limiter: RateLimited) -> None:
        self._limiter = limiter
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._lock = threading.Lock()
        self._pending: list[_Entry] = []
        self._entries: list[_Entry] = []
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="udp-rx", daemon=True)
        self._thread.start()

    def add(self, entry: _Entry) -> None:
        entry.sock.setblocking(False)
        with self._lock:
            self._pending.append(entry)
        os.write(self._wake_w, b"+")

    def _run(self) -> None:
        poller = select.poll()
        poller.register(self._wake_r, select.POLLIN)
        by_fd: dict[int, _Entry] = {}
        rehearsed: list[_Entry] = []
        while True:
            spin_until = max((e.rehearsal.spin_until_s for e in rehearsed), default=0.0)
            if spin_until:  # a sample is due: wait for it awake
                start = time.monotonic()
                events = poll_awake(poller, spin_until)
                spun_us = int((time.monotonic() - start) * 1e6)
                for entry in rehearsed:
                    if entry.rehearsal.spin_until_s:
                        entry.rehearsal.spin_until_s = 0.0
                        counters = entry.delivery.counters
                        counters.spun_us += spun_us
                        counters.spin_misses += not events
                if not events:  # it did not come in time: sleep again
                    continue
            else:
                dues = [e.rehearsal.due_s for e in rehearsed if e.rehearsal.due_s is not None]
                # poll's timeout is whole milliseconds, rounded up: it wakes at most 1 ms late
                timeout_ms = max(0.0, (min(dues) - time.monotonic()) * 1e3) if dues else None
                events = poller.poll(timeout_ms)
            if not events:  # a rehearsal is due, and no datagram came first
                now = time.monotonic()
                for entry in rehearsed:
                    due = entry.rehearsal.due_s
                    if due is not None and due <= now:
                        entry.rehearsal.run()
                        # the receive path too: a peek fails at once on an empty socket
                        # (EAGAIN) and consumes nothing otherwise (the next round reads what
                        # came, in stream priority order); the syscall's path is then warm
                        with contextlib.suppress(OSError):
                            entry.sock.recv(1, socket.MSG_PEEK)
                continue
            ready = []
            for fd, _ in events:
                if fd != self._wake_r:
                    ready.append(by_fd[fd])
                    continue
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
                if self._stopping:
                    return
                with self._lock:
                    pending, self._pending = self._pending, []
                for entry in pending:
                    by_fd[entry.sock.fileno()] = entry
                    self._entries.append(entry)
                    poller.register(entry.sock, select.POLLIN)
                    if entry.rehearsal is not None:
                        rehearsed.append(entry)
            if len(ready) > 1:
                ready.sort(key=lambda e: e.priority)
            for entry in ready:  # one datagram per readable socket per round: poll is level-
                self._receive(entry)  # triggered, the next round picks up the rest

    def _receive(self, entry: _Entry) -> None:
        try:
            data, source = entry.sock.recvfrom(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # e.g. a stale ICMP error: not fatal for a receiver
            self._limiter.warning(f"{entry.stream}:recv", "%s: recv: %s", entry.stream, exc)
            return
        counters = entry.delivery.counters
        if not _accepts(entry.peers, source):
            counters.strangers += 1
            self._limiter.warning(
                f"{entry.stream}:stranger",
                "%s: dropped a datagram from %s:%s (not a configured peer)",
                entry.stream,
                source[0],
                source[1],
            )
            return
        if entry.tagger is not None:
            if len(data) > MAX_PAYLOAD_BYTES + TAG_BYTES:
                entry.deliver(data)  # counted as oversized (no tag check on a cut datagram)
                return
            payload = entry.tagger.open(data)
            if payload is None:
                counters.bad_tag += 1
                self._limiter.warning(
                    f"{entry.stream}:tag",
                    "%s: dropped a datagram of %d bytes from %s:%s: missing or wrong tag "
                    "(check --udp-key-file)",
                    entry.stream,
                    len(data),
                    source[0],
                    source[1],
                )
                return
            data = payload
        if not data:  # a subscriber probe: answer it
            counters.probes += 1
            with contextlib.suppress(OSError):
                entry.sock.sendto(entry.probe_answer, source)
            return
        entry.deliver(data)
        if entry.rehearsal is not None:  # after the answer went out: costs it nothing
            entry.rehearsal.arrived(time.monotonic())

    def stop(self) -> None:
        """End the thread (a running callback is awaited), then the latest_only workers."""
        with self._lock:
            entries = [*self._entries, *self._pending]
        for entry in entries:
            entry.delivery.closed = True
        self._stopping = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        if self._thread is not threading.current_thread():
            self._thread.join(5.0)
        for entry in entries:
            entry.delivery.close()
            if entry.slot is not None:
                entry.slot.stop()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)


class UdpTransport:
    """`Transport` over UDP sockets (see the module docstring).

    `listen`: stream -> local address; `peers`: stream -> remote addresses. Sockets of
    subscribed streams are bound in `subscribe`, those of published streams in `publisher`.
    `key`: shared secret (>= 16 bytes) for the HMAC-SHA256 tag of every datagram; None (the
    default) keeps the untagged fixed-layout format.
    """

    name = "udp"

    def __init__(
        self,
        listen: Mapping[str, Addr] | None = None,
        peers: Mapping[str, Iterable[Addr]] | None = None,
        rig: str = DEFAULT_RIG,
        key: bytes | None = None,
    ) -> None:
        self.rig = validate_rig(rig)  # informative only: UDP streams are told apart by port
        self._tagger = Tagger(key) if key is not None else None
        self.listen = {check_stream(s): a for s, a in (listen or {}).items()}
        self.peers = {check_stream(s): tuple(a) for s, a in (peers or {}).items()}
        self._counters = {s: StreamCounters() for s in STREAMS}
        self._limiter = RateLimited(log)
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self._publishers: dict[str, UdpPublisher] = {}
        self._receivers: dict[str, _Entry] = {}
        self._loop: _ReceiverLoop | None = None
        self._closed = False

    def __enter__(self) -> UdpTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the receiver thread (a running callback is awaited) and close every socket.
        Safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            loop = self._loop
        if loop is not None:
            loop.stop()
        for sock in self._sockets:
            sock.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("transport is closed")

    def counters(self, stream: str) -> StreamCounters:
        return self._counters[check_stream(stream)]

    def stats(self) -> dict[str, dict[str, int]]:
        return {s: c.as_dict() for s, c in self._counters.items()}

    def _socket(self, local: Addr | None, stream: str) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            sock.bind((local.host, local.port) if local else ("0.0.0.0", 0))
        except OSError as exc:
            sock.close()
            raise BindError(
                f"cannot bind UDP {stream} socket to {local}: {exc.strerror or exc} (another "
                f"program or rig has the port: pick another --udp-port-base or --udp-listen)"
            ) from None
        self._sockets.append(sock)
        return sock

    def bound_address(self, stream: str) -> Addr:
        """The actual local address of `stream`'s socket (resolves port 0)."""
        with self._lock:
            if stream in self._receivers:
                host, port = self._receivers[stream].sock.getsockname()[:2]
            elif stream in self._publishers:
                host, port = self._publishers[stream].sock.getsockname()[:2]
            else:
                raise ValueError(f"stream {stream!r} has no socket yet")
        return Addr(host, port)

    def publisher(self, stream: str) -> UdpPublisher:
        check_stream(stream)
        with self._lock:
            self._check_open()
            pub = self._publishers.get(stream)
            if pub is None:
                peers = self.peers.get(stream, ())
                if not peers:
                    raise ValueError(f"no --udp-peer {stream}=HOST:PORT to send {stream} to")
                bad = [p for p in peers if p.port == 0 or p.host == "0.0.0.0"]
                if bad:
                    raise ValueError(f"bad --udp-peer for {stream}: cannot send to {bad[0]}")
                sock = self._socket(self.listen.get(stream), stream)
                pub = self._publishers[stream] = UdpPublisher(
                    stream, sock, peers, self._counters[stream], self._limiter, self._tagger
                )
            return pub

    def subscribe(
        self,
        stream: str,
        callback: Callback,
        *,
        latest_only: bool = False,
        inline: bool = False,
        rehearse: Callable[[], None] | None = None,
        spin: bool = False,
    ) -> None:
        """Bind `stream`'s local address and call `callback(payload)` for each accepted datagram
        (`latest_only`: only the newest one whenever the callback is free). One subscription
        per stream. Callbacks of all streams run in the transport's receiver thread in the order
        datagrams are read (a latest_only stream in its own thread); they never raise out.
        (`inline` changes nothing: the receiver thread always calls the callback directly.)
        `rehearse()`: run by the receiver thread shortly before the stream's next datagram is
        expected (`Rehearsal`), so that the callback then runs on warm caches; it must change
        nothing. `spin` (with `rehearse`): after the rehearsal, wait for the datagram awake
        (polling, no sleep) until `SPIN_AFTER_S` past its expected time, so that no wake-up
        delays it."""
        check_stream(stream)
        with self._lock:
            self._check_open()
            if stream in self._receivers:
                raise ValueError(f"already subscribed to {stream} (one socket per stream)")
            local = self.listen.get(stream)
            if local is None:
                raise ValueError(f"no --udp-listen {stream}=HOST:PORT to receive {stream} on")
            peers = self.peers.get(stream, ())
            if not peers:
                raise ValueError(f"no --udp-peer {stream}=HOST:PORT to accept {stream} from")
            sock = self._socket(local, stream)
            delivery = Delivery(stream, callback, self._counters[stream], self._limiter)
            slot = LatestSlot(delivery, f"udp-latest-{stream}") if latest_only else None
            rehearsal = (
                None
                if rehearse is None
                else Rehearsal(stream, rehearse, self._counters[stream], self._limiter, spin)
            )
            entry = self._receivers[stream] = _Entry(
                stream, sock, peers, delivery, slot, self._tagger, rehearsal
            )
            if self._loop is None:
                self._loop = _ReceiverLoop(self._limiter)
            self._loop.add(entry)

    def wait_for_subscribers(self, stream: str, timeout_s: float, every: bool = True) -> bool:
        """Probe every remote address of `stream` (see the module docstring); True when all
        answered (`every` False: any one), False after `timeout_s`."""
        return self.publisher(stream).probe(timeout_s, every)

    def declare_alive(self, role: str) -> None:
        """No liveliness on UDP (no-op)."""

    def wait_for_alive(self, role: str, timeout_s: float) -> bool:
        """No liveliness on UDP: True at once (use `wait_for_subscribers` instead)."""
        return True

    def watch_alive(self, callback) -> None:
        """No liveliness on UDP: `callback` is never called."""
