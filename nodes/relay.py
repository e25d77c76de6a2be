"""An impairing UDP relay: a lossy link of known behaviour between two raw-UDP peers.

Datagrams sent to the relay's address are forwarded to ``target``; the target's answers go back
to the last sender (so subscriber probes work through it). The forward direction is impaired,
seeded, one decision per datagram: drop it, hold it back and send it after the next one
(reordering), send it twice (duplication), or pass it; every forwarded datagram may also be
delayed. Empty datagrams (probes) are never impaired. The counters say exactly what happened,
so a test can predict what the receiver counts: ``late`` = datagrams sent after one that arrived
after them (a receiver that drops stale sequence numbers loses them).

  soc-hil relay --listen 127.0.0.1:47200 --to 127.0.0.1:47100 --drop 0.05 --duplicate 0.02
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import logging
import math
import random
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass

from nodes.argtypes import int_at_least, non_negative_float

log = logging.getLogger(__name__)

#: largest datagram relayed (a message, a tag and room to spare)
MAX_DATAGRAM = 65535


@dataclass
class RelayCounters:
    """What the relay did to the forward direction (datagrams)."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    late: int = 0
    replies: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class ImpairingRelay:
    """Forward ``listen`` → ``target`` with seeded impairments (module docstring).

    ``drop``, ``duplicate``, ``reorder``: probabilities per datagram (exclusive, their sum ≤ 1);
    ``delay_s``: added to every forwarded datagram; ``seed``: the decisions' seed.
    Use as a context manager, or ``start()`` / ``close()``.
    """

    def __init__(
        self,
        target: tuple[str, int],
        *,
        listen: tuple[str, int] = ("127.0.0.1", 0),
        drop: float = 0.0,
        duplicate: float = 0.0,
        reorder: float = 0.0,
        delay_s: float = 0.0,
        seed: int = 0,
    ) -> None:
        for name, p in (("drop", drop), ("duplicate", duplicate), ("reorder", reorder)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"bad {name} probability {p!r}: expected 0..1")
        if drop + duplicate + reorder > 1.0:
            raise ValueError("drop + duplicate + reorder must not exceed 1")
        if not 0.0 <= delay_s < math.inf:
            raise ValueError(f"bad delay_s {delay_s!r}: expected finite seconds >= 0")
        self.target = (socket.gethostbyname(target[0]), int(target[1]))
        self.drop, self.duplicate, self.reorder = drop, duplicate, reorder
        self.delay_s = delay_s
        self.counters = RelayCounters()
        self._rng = random.Random(seed)
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(listen)
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind((listen[0], 0))
        for s in (self._front, self._back):
            s.setblocking(False)
            with contextlib.suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self._client: tuple[str, int] | None = None
        self._held: tuple[int, bytes] | None = None  # (arrival index, datagram)
        self._queue: list[tuple[float, int, int, bytes]] = []  # (due, order, index, data)
        self._order = 0
        self._index = 0
        self._highest_sent = -1
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)

    @property
    def address(self) -> tuple[str, int]:
        """Where to send datagrams that should go through the relay."""
        return self._front.getsockname()[:2]

    def __enter__(self) -> ImpairingRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> ImpairingRelay:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        self._front.close()
        self._back.close()

    def _schedule(self, index: int, data: bytes, now: float) -> None:
        self._order += 1
        heapq.heappush(self._queue, (now + self.delay_s, self._order, index, data))

    def _forward(self, data: bytes, now: float) -> None:
        index, self._index = self._index, self._index + 1
        c = self.counters
        c.received += 1
        r = self._rng.random()
        held, self._held = self._held, None
        if r < self.drop:
            c.dropped += 1
        elif r < self.drop + self.reorder and held is None:
            c.reordered += 1
            self._held = (index, data)
        else:
            self._schedule(index, data, now)
            if self.drop + self.reorder <= r < self.drop + self.reorder + self.duplicate:
                c.duplicated += 1
                self._schedule(index, data, now)
        if held is not None:  # the one held back goes after the next one
            self._schedule(*held, now)

    def _send_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, index, data = heapq.heappop(self._queue)
            if index < self._highest_sent:
                self.counters.late += 1
            self._highest_sent = max(self._highest_sent, index)
            with contextlib.suppress(OSError):
                self._back.sendto(data, self.target)
                self.counters.forwarded += 1

    def _run(self) -> None:
        poller = select.poll()
        poller.register(self._front, select.POLLIN)
        poller.register(self._back, select.POLLIN)
        front, back = self._front.fileno(), self._back.fileno()
        while not self._stop.is_set():
            now = time.monotonic()
            wait_ms = 50
            if self._queue:
                wait_ms = max(0, min(wait_ms, int((self._queue[0][0] - now) * 1000) + 1))
            for fd, _ in poller.poll(wait_ms):
                try:
                    if fd == front:
                        data, source = self._front.recvfrom(MAX_DATAGRAM)
                        self._client = source[:2]
                        if not data:  # a probe: pass it untouched
                            self._back.sendto(data, self.target)
                        else:
                            self._forward(data, time.monotonic())
                    elif fd == back:
                        data, _ = self._back.recvfrom(MAX_DATAGRAM)
                        if self._client is not None:
                            self._front.sendto(data, self._client)
                            self.counters.replies += 1
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError as exc:  # e.g. ICMP port unreachable of a target not up yet
                    log.debug("relay: %s", exc)
            self._send_due(time.monotonic())


def _addr(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"bad address {text!r}: expected HOST:PORT")
    try:
        socket.gethostbyname(host)
    except (OSError, UnicodeError):
        raise argparse.ArgumentTypeError(
            f"bad address {text!r}: {host!r} is no IPv4 address or known host"
        ) from None
    return host, int(port)


def _probability(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        p = -1.0
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"bad probability {text!r}: expected 0..1")
    return p


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=_addr, required=True, metavar="HOST:PORT")
    parser.add_argument("--to", type=_addr, required=True, metavar="HOST:PORT")
    parser.add_argument("--drop", type=_probability, default=0.0, metavar="P")
    parser.add_argument("--duplicate", type=_probability, default=0.0, metavar="P")
    parser.add_argument(
        "--reorder",
        type=_probability,
        default=0.0,
        metavar="P",
        help="hold a datagram back and send it after the next one",
    )
    parser.add_argument(
        "--delay-ms",
        type=non_negative_float,
        default=0.0,
        metavar="MS",
        help="hold every datagram this long [ms]",
    )
    parser.add_argument("--seed", type=int_at_least(0), default=0)


def run(args: argparse.Namespace) -> int:
    from nodes.errors import UserError
    from nodes.runtime import StopFlag

    try:
        relay = ImpairingRelay(
            args.to,
            listen=args.listen,
            drop=args.drop,
            duplicate=args.duplicate,
            reorder=args.reorder,
            delay_s=args.delay_ms / 1000.0,
            seed=args.seed,
        )
    except (ValueError, OSError) as exc:
        raise UserError(f"cannot start the relay: {exc}") from None
    stop = StopFlag().install()
    with relay:
        print(f"relay {relay.address[0]}:{relay.address[1]} -> {relay.target[0]}:"
              f"{relay.target[1]}", file=sys.stderr, flush=True)  # fmt: skip
        while not stop.wait(1.0):
            pass
    print(json.dumps(relay.counters.as_dict()))  # the forward direction's counts
    return 0
