"""Zenoh transport: one session per peer, key expressions from `codec.keys`.

- Publishers use ``CongestionControl.BLOCK`` (lossless: `put` waits while the network is
  congested) unless ``lossless=False`` (``DROP``), and ``express`` (no batching: measured
  ~10-15 µs lower round trip on loopback with one message in flight).
- Subscribers of data streams get a Zenoh callback thread each (unbounded queue: a slow
  consumer never stalls the session; in order within the stream); the control stream ``run`` is
  handled on Zenoh's network thread, so a run's start is processed before the first sample that
  follows it. With ``latest_only`` only the newest sample is kept (`LatestSlot`, own thread).
- `wait_for_subscribers` waits on the publisher's matching status (a matching listener: no
  polling, no fixed sleep).
- Liveliness tokens ``soc-hil/<rig>/alive/<role>`` announce a peer; `wait_for_alive` and
  `watch_alive` observe them.
- The session is always closed: by `close()`, by the context manager, or at interpreter exit (a
  live callback subscriber keeps a non-daemon thread that would otherwise hang the exit).
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
import time
import weakref
from collections.abc import Callable, Iterable
from pathlib import Path

import zenoh

from codec.keys import (
    BATCH_PATHS,
    DEFAULT_RIG,
    ROOT,
    STREAM_PATHS,
    STREAMS,
    alive_prefix,
    is_rig_pattern,
    key,
    liveliness_key,
    pattern_key,
    rig_of_key,
    validate_rig,
    validate_rig_or_pattern,
)
from codec.messages import MAX_PAYLOAD_BYTES
from nodes.transport.base import (
    Callback,
    Delivery,
    LatestSlot,
    RateLimited,
    Rehearsal,
    RehearsalThread,
    StreamCounters,
    check_payload,
    check_stream,
)

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
#: streams whose callbacks run on Zenoh's network thread (rare, short, order-critical)
CONTROL_STREAMS = frozenset({"run"})
#: set while a callback runs on Zenoh's network thread
_network_thread = threading.local()


def zenoh_config(
    *,
    mode: str | None = None,
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | Path | None = None,
    multicast_scouting: bool | None = None,
    adminspace: bool = False,
) -> zenoh.Config:
    """A `zenoh.Config` like zenoh-python's examples build it: from `config_file` (JSON5) if
    given, then `mode`, `connect`/`listen` endpoints (e.g. ``tcp/127.0.0.1:7447``) and multicast
    scouting override it. None/empty leaves the file's (or Zenoh's default) value.
    `adminspace` enables read access to ``@/<zid>/**`` (used to read bound locators)."""
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config file not found: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError
            raise ValueError(f"bad zenoh config file {path}: {exc}") from None
    else:
        conf = zenoh.Config()
    if mode is not None:
        if mode not in MODES:
            raise ValueError(f"bad zenoh mode {mode!r}; expected one of {list(MODES)}")
        conf.insert_json5("mode", json.dumps(mode))
    connect, listen = list(connect), list(listen)
    for what, endpoints in (("connect", connect), ("listen", listen)):
        for ep in endpoints:
            if not isinstance(ep, str) or "/" not in ep:
                raise ValueError(f"bad zenoh {what} endpoint {ep!r}; expected e.g. tcp/HOST:PORT")
        if endpoints:
            try:
                conf.insert_json5(f"{what}/endpoints", json.dumps(endpoints))
            except Exception as exc:
                raise ValueError(f"bad zenoh {what} endpoints {endpoints}: {exc}") from None
    if multicast_scouting is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if adminspace:
        conf.insert_json5(
            "adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}'
        )
    return conf


class ZenohPublisher:
    """`Publisher` on one stream's key expression."""

    def __init__(
        self,
        stream: str,
        pub: zenoh.Publisher,
        counters: StreamCounters,
        max_bytes: int = MAX_PAYLOAD_BYTES,
    ) -> None:
        self.stream = stream
        self._pub = pub
        self._counters = counters
        self._max_bytes = max_bytes

    def put(self, payload: bytes) -> None:
        if len(payload) > self._max_bytes:
            check_payload(payload, self._max_bytes)
        self._pub.put(payload)
        self._counters.sent += 1

    @property
    def matching(self) -> bool:
        return bool(self._pub.matching_status.matching)


def _shutdown(
    session: zenoh.Session,
    entities: list,
    slots: list[LatestSlot],
    deliveries: list[Delivery],
    done: threading.Event,
) -> None:
    """Stop callbacks, undeclare everything, close the session; never raises (runs at exit)."""
    try:
        _shutdown_steps(session, entities, slots, deliveries)
    finally:
        done.set()


def _shutdown_steps(session, entities, slots, deliveries) -> None:
    for delivery in deliveries:
        delivery.close()
    for slot in slots:
        slot.stop()
    for entity in reversed(entities):
        try:
            entity.undeclare()
        except Exception:  # already undeclared / session gone: nothing left to release
            log.debug("undeclare failed", exc_info=True)
    try:
        session.close()
    except Exception:
        log.debug("session close failed", exc_info=True)


def _close_before_thread_join(finalizer: weakref.finalize, done: threading.Event) -> None:
    """Run `finalizer` at interpreter exit *before* non-daemon threads are joined: Zenoh's
    callback threads are non-daemon, so plain `atexit` (which runs after the join) would hang.
    If a close is already under way in another thread, wait for it to finish."""
    register = getattr(threading, "_register_atexit", None)  # what concurrent.futures uses
    if register is None:
        return  # weakref.finalize's own atexit hook still runs (later)

    def at_exit() -> None:
        finalizer()
        done.wait(15.0)

    with contextlib.suppress(RuntimeError):  # the interpreter is already shutting down
        register(at_exit)


class ZenohTransport:
    """`Transport` over one Zenoh session (see the module docstring)."""

    name = "zenoh"

    def __init__(
        self, config: zenoh.Config | None = None, rig: str = DEFAULT_RIG, *, fleet: bool = False
    ) -> None:
        """`fleet`: `rig` may be a rig pattern (``*``, ``fleet-*``); the per-rig methods
        (`subscribe_rigs`, `rig_publisher`) then serve every matching rig."""
        self.rig = validate_rig_or_pattern(rig) if fleet else validate_rig(rig)
        self.fleet = is_rig_pattern(self.rig)
        try:
            self.session = zenoh.open(config if config is not None else zenoh.Config())
        except Exception as exc:  # e.g. a listen port already in use
            text = re.sub(r" at /\S+\.rs:\d+\.?", "", str(exc)).strip()  # Rust source paths
            raise ValueError(f"cannot open zenoh session: {text}") from None
        self._lock = threading.Lock()
        self._publishers: dict[str, ZenohPublisher] = {}
        self._counters = {s: StreamCounters() for s in (*STREAMS, *BATCH_PATHS)}
        self._rig_publishers: dict[tuple[str, str], ZenohPublisher] = {}
        self._entities: list = []  # subscribers, tokens, listeners: undeclared at close
        self._slots: list[LatestSlot] = []
        self._deliveries: list[Delivery] = []
        self._limiter = RateLimited(log)
        self._closed = False
        self._closed_event = threading.Event()
        self._finalizer = weakref.finalize(
            self,
            _shutdown,
            self.session,
            self._entities,
            self._slots,
            self._deliveries,
            self._closed_event,
        )
        _close_before_thread_join(self._finalizer, self._closed_event)

    # --- context manager -------------------------------------------------------------------
    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop callbacks (a running one is awaited; a queued backlog is dropped), undeclare
        everything and close the session. Safe to call twice, also from a callback."""
        with self._lock:
            self._closed = True
        if getattr(_network_thread, "active", False):
            # inside a callback on Zenoh's network thread: closing the session here would wait
            # for this very thread (10 s); finish once the callback has returned
            threading.Thread(target=self._finalizer, name="zenoh-close").start()
            return
        self._finalizer()
        self._closed_event.wait(15.0)  # a close started by a callback may still be running

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("transport is closed")

    # --- streams ---------------------------------------------------------------------------
    def key(self, stream: str) -> str:
        if self.fleet:
            return pattern_key(self.rig, STREAM_PATHS[check_stream(stream)])
        return key(self.rig, check_stream(stream))

    def counters(self, stream: str) -> StreamCounters:
        return self._counters[check_stream(stream)]

    def stats(self) -> dict[str, dict[str, int]]:
        return {s: c.as_dict() for s, c in self._counters.items()}

    def publisher(
        self, stream: str, *, lossless: bool = True, express: bool = True
    ) -> ZenohPublisher:
        """The (cached, first call's options win) publisher of `stream`.

        `lossless`: ``CongestionControl.BLOCK`` (put waits while congested) else ``DROP``.
        `express`: send each message at once instead of batching (lower latency for one
        message in flight, as in lockstep; batching only pays for bursts)."""
        if self.fleet:
            raise ValueError(f"rig pattern {self.rig!r}: publish per rig (rig_publisher)")
        with self._lock:
            self._check_open()
            pub = self._publishers.get(stream)
            if pub is None:
                cc = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
                zpub = self.session.declare_publisher(
                    self.key(stream), congestion_control=cc, express=express
                )
                self._entities.append(zpub)
                pub = self._publishers[stream] = ZenohPublisher(
                    stream, zpub, self._counters[stream]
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
        """Call `callback(payload)` for every sample of `stream` (or, `latest_only`, for the
        newest one whenever the callback is free).

        Callbacks of one stream run in order in one thread. The ``run`` stream's run on Zenoh's
        network thread, so a ``run`` message is handled before any later sample of the same
        publisher is delivered on another stream (keep those callbacks short); `inline` runs any
        stream's there (no thread hand-off per sample: the estimator's measurements). Callbacks
        never raise out: ValueError counts as `rejected`, other exceptions as `errors` (both
        logged, rate-limited). `rehearse()`: run on a thread of its own (`RehearsalThread`)
        shortly before the stream's next sample is expected, as over UDP (Zenoh's network
        thread, which runs an inline callback, cannot be woken ahead of a sample); it must
        change nothing. `spin` is not used (the wake-up is Zenoh's)."""
        delivery = Delivery(stream, callback, self.counters(stream), self._limiter)
        if latest_only:
            slot = LatestSlot(delivery, name=f"zenoh-latest-{stream}")

            def on_sample(sample: zenoh.Sample) -> None:
                slot.offer(sample.payload.to_bytes())

            # on the network thread: it only swaps a reference
            handler = zenoh.handlers.Callback(on_sample, indirect=False)
        else:
            inline = inline or stream in CONTROL_STREAMS
            ahead = None
            if rehearse is not None:
                ahead = RehearsalThread(
                    Rehearsal(stream, rehearse, self.counters(stream), self._limiter),
                    f"zenoh-rehearsal-{stream}",
                )

            def on_sample(sample: zenoh.Sample) -> None:
                if inline:
                    _network_thread.active = True
                    try:
                        delivery(sample.payload.to_bytes())
                    finally:
                        _network_thread.active = False
                else:
                    delivery(sample.payload.to_bytes())
                if ahead is not None:  # after the answer went out
                    ahead.arrived(time.monotonic())

            # The control stream runs on the network thread, so a run's start is handled before
            # the link delivers the next sample (measurement 0); data streams each get their own
            # Zenoh callback thread (in order within the stream, never holding up the network).
            handler = zenoh.handlers.Callback(on_sample, indirect=not inline)
        with self._lock:
            if self._closed and ahead is not None:
                ahead.stop()
            self._check_open()
            self._deliveries.append(delivery)
            if latest_only:
                self._slots.append(slot)
            elif ahead is not None:
                self._slots.append(ahead)  # stopped with the slots at close
            self._entities.append(self.session.declare_subscriber(self.key(stream), handler))

    # --- a fleet: every rig matching the pattern ---------------------------------------------
    def subscribe_rigs(
        self,
        kind: str,
        callback: Callable[[str, bytes], None],
        *,
        inline: bool = True,
        max_bytes: int = MAX_PAYLOAD_BYTES,
    ) -> None:
        """Call `callback(rig, payload)` for every sample of stream `kind` (a per-rig stream, or
        a batch stream of `BATCH_PATHS`, whose "rig" is the gateway) of every rig matching the
        transport's rig (pattern). `inline`: on Zenoh's network thread (else a callback thread
        of its own, in order)."""
        path = BATCH_PATHS.get(kind) or STREAM_PATHS[check_stream(kind)]
        delivery = Delivery(kind, callback, self._counters[kind], self._limiter, max_bytes)

        def on_sample(sample: zenoh.Sample) -> None:
            if inline:
                _network_thread.active = True
            try:
                delivery(sample.payload.to_bytes(), rig_of_key(str(sample.key_expr)))
            finally:
                if inline:
                    _network_thread.active = False

        handler = zenoh.handlers.Callback(on_sample, indirect=not inline)
        with self._lock:
            self._check_open()
            self._deliveries.append(delivery)
            self._entities.append(
                self.session.declare_subscriber(pattern_key(self.rig, path), handler)
            )

    def rig_publisher(
        self, rig: str, kind: str, *, max_bytes: int = MAX_PAYLOAD_BYTES, express: bool = True
    ) -> ZenohPublisher:
        """The (cached, first call's options win) publisher of stream `kind` on one rig (or
        gateway); lossless. `express`: as `publisher`'s. `release_rig` undeclares a rig's
        publishers."""
        cache_key = (rig, kind)
        pub = self._rig_publishers.get(cache_key)
        if pub is not None:
            return pub
        path = BATCH_PATHS.get(kind) or STREAM_PATHS[check_stream(kind)]
        with self._lock:
            self._check_open()
            zpub = self.session.declare_publisher(
                f"{ROOT}/{validate_rig(rig)}/{path}",
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=express,
            )
            pub = self._rig_publishers[cache_key] = ZenohPublisher(
                kind, zpub, self._counters[kind], max_bytes
            )
        return pub

    def release_rig(self, rig: str) -> None:
        """Undeclare the publishers of `rig` (its state is gone: nothing kept per rig)."""
        with self._lock:
            for kind in (*STREAMS, *BATCH_PATHS):
                pub = self._rig_publishers.pop((rig, kind), None)
                if pub is not None:
                    with contextlib.suppress(Exception):  # session closing: nothing to release
                        pub._pub.undeclare()

    def subscribe_key(
        self, key_expr: str, name: str, callback: Callback, *, max_bytes: int = MAX_PAYLOAD_BYTES
    ) -> None:
        """Call `callback(payload)` for every sample on `key_expr` (outside the rig's streams,
        e.g. the shards' handoffs), in a Zenoh callback thread; counted under `name`."""
        counters = self._counters.setdefault(name, StreamCounters())
        delivery = Delivery(name, callback, counters, self._limiter, max_bytes)
        handler = zenoh.handlers.Callback(
            lambda sample: delivery(sample.payload.to_bytes()), indirect=True
        )
        with self._lock:
            self._check_open()
            self._deliveries.append(delivery)
            self._entities.append(self.session.declare_subscriber(key_expr, handler))

    def declare_token(self, key_expr: str) -> None:
        """Hold a liveliness token on `key_expr` until `close()` (e.g. a shard's)."""
        with self._lock:
            self._check_open()
            self._entities.append(self.session.liveliness().declare_token(key_expr))

    def watch_tokens(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        """Call `callback(token key, alive)` for every liveliness token matching `key_expr`
        (those already alive too). Runs in a Zenoh thread; exceptions are logged."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._limiter.warning("tokens", "liveliness callback failed", exc_info=True)

        with self._lock:
            self._check_open()
            self._entities.append(
                self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
            )

    def wait_for_subscribers(self, stream: str, timeout_s: float, every: bool = True) -> bool:
        """True as soon as at least one subscriber matches `stream` (False after `timeout_s`;
        Zenoh cannot tell who subscribes: `every` changes nothing)."""
        pub = self.publisher(stream)._pub
        if pub.matching_status.matching:
            return True
        matched = threading.Event()
        listener = pub.declare_matching_listener(
            lambda status: matched.set() if status.matching else None
        )
        try:
            # a subscriber may have matched between the first check and the listener
            return bool(pub.matching_status.matching) or matched.wait(timeout_s)
        finally:
            listener.undeclare()

    # --- liveliness ------------------------------------------------------------------------
    def declare_alive(self, role: str) -> None:
        """Hold the liveliness token ``soc-hil/<rig>/alive/<role>`` until `close()`."""
        token_key = liveliness_key(self.rig, role)
        with self._lock:
            self._check_open()
            self._entities.append(self.session.liveliness().declare_token(token_key))

    def _alive_prefix(self) -> str:
        return pattern_key(self.rig, "alive/*") if self.fleet else alive_prefix(self.rig)

    def wait_for_alive(self, role: str, timeout_s: float) -> bool:
        """True as soon as a peer holds the token of `role` (False after `timeout_s`)."""
        alive = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.set()

        self._check_open()
        sub = self.session.liveliness().declare_subscriber(
            liveliness_key(self.rig, role), on_sample, history=True
        )
        try:
            return alive.wait(timeout_s)
        finally:
            sub.undeclare()

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """Call `callback(role, alive)` whenever a peer of this rig appears or disappears
        (including those already alive). Runs in a Zenoh thread; exceptions are logged."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                # the last chunk: a fleet estimator's token has a pattern for the rig chunk
                role = str(sample.key_expr).rsplit("/", 1)[1]
                callback(role, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._limiter.warning("alive", "liveliness callback failed", exc_info=True)

        with self._lock:
            self._check_open()
            self._entities.append(
                self.session.liveliness().declare_subscriber(
                    self._alive_prefix(), on_sample, history=True
                )
            )

    # --- introspection ---------------------------------------------------------------------
    def peers(self) -> list[str]:
        """Zenoh ids of the directly connected sessions (peers, routers and clients)."""
        return [str(t.zid) for t in self.session.info.transports()]

    def locators(self, timeout_s: float = 2.0) -> list[str]:
        """Endpoints this session listens on (resolves ``tcp/127.0.0.1:0`` to the bound port).
        Needs the admin space: build the config with ``zenoh_config(adminspace=True)``."""
        zid = str(self.session.info.zid())
        for reply in self.session.get(f"@/{zid}/**", timeout=timeout_s):
            if reply.ok is not None:
                try:
                    info = json.loads(reply.ok.payload.to_string())
                except ValueError:
                    continue
                if isinstance(info, dict) and "locators" in info:
                    return [str(x) for x in info["locators"]]
        raise RuntimeError("no locators in the admin space (is adminspace enabled?)")
