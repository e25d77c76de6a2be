"""The transport interface shared by Zenoh and UDP, counters, and the guarded callback runner."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol, runtime_checkable

from codec.keys import STREAMS
from codec.messages import MAX_PAYLOAD_BYTES

log = logging.getLogger(__name__)

Callback = Callable[[bytes], None]


@dataclass
class StreamCounters:
    """Per-stream counters of one transport (read them for a peer's summary)."""

    sent: int = 0  #: payloads handed to the network
    send_errors: int = 0  #: UDP: sendto failed (logged, not raised)
    received: int = 0  #: payloads handed to the callback (valid or not)
    rejected: int = 0  #: the callback raised ValueError (e.g. codec.DecodeError): bad payload
    errors: int = 0  #: the callback raised another exception (a bug: logged, loop continues)
    oversized: int = 0  #: payloads over MAX_PAYLOAD_BYTES, dropped before the callback
    strangers: int = 0  #: UDP: datagrams from a source not among the configured peers, dropped
    superseded: int = 0  #: latest_only: dropped because a newer payload arrived first
    probes: int = 0  #: UDP: subscriber probes answered (see `wait_for_subscribers`)
    bad_tag: int = 0  #: UDP with a key: datagrams with a missing or wrong HMAC tag, dropped
    rehearsals: int = 0  #: rehearsals of the callback before a sample was due (`Rehearsal`)
    spun_us: int = 0  #: UDP with spin: time spent waiting awake for samples after rehearsals
    spin_misses: int = 0  #: UDP with spin: waits that ended with no sample (it came late)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@runtime_checkable
class Publisher(Protocol):
    stream: str

    def put(self, payload: bytes) -> None:
        """Send one message (at most MAX_PAYLOAD_BYTES, else ValueError). Zenoh: blocks while the
        network is congested (lossless); UDP: never blocks on the receiver."""


@runtime_checkable
class Transport(Protocol):
    """One peer's connection to the rig. A context manager; `close()` is safe and idempotent."""

    name: str  #: "zenoh" or "udp"
    rig: str

    def publisher(self, stream: str) -> Publisher: ...

    def subscribe(
        self,
        stream: str,
        callback: Callback,
        *,
        latest_only: bool = False,
        inline: bool = False,
        rehearse: Callable[[], None] | None = None,
        spin: bool = False,
    ) -> None: ...

    def wait_for_subscribers(self, stream: str, timeout_s: float, every: bool = True) -> bool: ...

    def declare_alive(self, role: str) -> None: ...

    def wait_for_alive(self, role: str, timeout_s: float) -> bool: ...

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None: ...

    def counters(self, stream: str) -> StreamCounters: ...

    def stats(self) -> dict[str, dict[str, int]]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Transport: ...

    def __exit__(self, *exc: object) -> None: ...


def check_stream(stream: str) -> str:
    if stream not in STREAMS:
        raise ValueError(f"unknown stream {stream!r}; expected one of {list(STREAMS)}")
    return stream


def check_payload(payload: bytes, max_bytes: int = MAX_PAYLOAD_BYTES) -> None:
    if len(payload) > max_bytes:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {max_bytes}")


class RateLimited:
    """Logs at most one warning per `interval_s` per key, with the number suppressed since."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, fmt: str, *args: object, exc_info: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -float("inf")) < self._interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            suppressed = self._suppressed.pop(key, 0)
        if suppressed:
            fmt, args = fmt + " (%d similar suppressed)", (*args, suppressed)
        self._logger.warning(fmt, *args, exc_info=exc_info)


class Delivery:
    """Runs a user callback for one stream: never raises, counts and logs (rate-limited).

    After `close()` the callback is never called again (a Zenoh callback queue may still hold a
    backlog when the session closes: it is dropped), and `close()` waits for a running call."""

    def __init__(
        self,
        stream: str,
        callback: Callable[..., None],
        counters: StreamCounters,
        limiter: RateLimited,
        max_bytes: int = MAX_PAYLOAD_BYTES,
    ) -> None:
        self.stream = stream
        self.callback = callback
        self.counters = counters
        self._limiter = limiter
        self._max_bytes = max_bytes
        self._lock = threading.RLock()  # re-entrant: close() may be called from the callback
        self.closed = False

    def __call__(self, payload: bytes, *args: object) -> None:
        """``callback(*args, payload)``: e.g. a fleet subscriber's ``(rig, payload)``."""
        if self.closed:
            return
        c = self.counters
        if len(payload) > self._max_bytes:
            c.oversized += 1
            self._limiter.warning(
                f"{self.stream}:oversized",
                # a UDP receiver reads one byte past the limit: the size is a lower bound
                "%s: dropped a payload of at least %d bytes (max %d)",
                self.stream,
                len(payload),
                self._max_bytes,
            )
            return
        with self._lock:
            if self.closed:
                return
            c.received += 1
            try:
                self.callback(*args, payload)
            except ValueError as exc:
                c.rejected += 1
                self._limiter.warning(
                    f"{self.stream}:rejected", "%s: rejected: %s", self.stream, exc
                )
            except Exception:
                c.errors += 1
                self._limiter.warning(
                    f"{self.stream}:error", "%s: callback failed", self.stream, exc_info=True
                )

    def close(self, timeout_s: float = 5.0) -> None:
        """No more calls; wait (up to `timeout_s`) for a call in progress to return."""
        self.closed = True
        if self._lock.acquire(timeout=timeout_s):
            self._lock.release()
        else:
            log.warning("%s: callback still running after %g s at close", self.stream, timeout_s)


#: a rehearsal is due this long before the next sample is expected [s]: long enough that it
#: has ended when the sample comes (on cold caches it takes ~0.2-0.3 ms here), short enough
#: that the caches are still warm then (they cool within milliseconds: docs/transports.md)
REHEARSAL_LEAD_S = 0.0015
#: streams faster than this period are not rehearsed [s]: back to back, the caches stay warm
REHEARSAL_MIN_PERIOD_S = 0.01
#: nor slower than this: the next sample's time is not predictable [s]
REHEARSAL_MAX_PERIOD_S = 10.0
#: after a rehearsal the receiver spins (polls without sleeping) until the sample comes, at
#: most this long past its expected time [s]; waking a sleeping thread (and an idle CPU) costs
#: a round trip ~100-200 us here (docs/benchmarks.md). Per sample the spin lasts at most
#: REHEARSAL_LEAD_S + SPIN_AFTER_S: 2.5 % of a core at 10 Hz, none back to back.
SPIN_AFTER_S = 0.001
#: streams faster than this period are rehearsed but not waited for awake [s]: the spin would
#: take more than 5 % of a core
SPIN_MIN_PERIOD_S = 0.05


class Rehearsal:
    """When to rehearse a periodic stream's callback, and the guarded call of it.

    The next sample is expected one period after the last one (the period: a running mean of
    the intervals between samples, restarted when an interval is off by more than half); the
    rehearsal is due `REHEARSAL_LEAD_S` before that, once per sample. A stream outside
    `REHEARSAL_MIN_PERIOD_S`..`REHEARSAL_MAX_PERIOD_S` is not rehearsed. A failing rehearsal
    is logged (rate-limited) and never raises out; each one run is counted (`rehearsals`).
    With `spin`, the receiver then waits for the sample without sleeping until `spin_until_s`
    (`SPIN_AFTER_S` past its expected time), on streams of `SPIN_MIN_PERIOD_S` or slower.
    """

    def __init__(
        self,
        stream: str,
        rehearse: Callable[[], None],
        counters: StreamCounters,
        limiter: RateLimited,
        spin: bool = False,
    ) -> None:
        self.stream = stream
        self._rehearse = rehearse
        self._counters = counters
        self._limiter = limiter
        self._spin = spin
        self._last_s: float | None = None
        self._period_s: float | None = None
        self.due_s: float | None = None  #: monotonic time of the next rehearsal; None: none due
        #: monotonic time until which the receiver spins for the sample; 0: no spin
        self.spin_until_s = 0.0

    def arrived(self, now_s: float) -> None:
        """A sample of the stream was handled at `now_s` (monotonic)."""
        last, self._last_s = self._last_s, now_s
        self.due_s = None
        self.spin_until_s = 0.0
        if last is None:
            return
        interval = now_s - last
        period = self._period_s
        if period is None or abs(interval - period) > 0.5 * period:
            period = interval
        else:
            period += 0.125 * (interval - period)
        self._period_s = period
        if REHEARSAL_MIN_PERIOD_S <= period <= REHEARSAL_MAX_PERIOD_S:
            self.due_s = now_s + period - REHEARSAL_LEAD_S

    def run(self) -> None:
        """Rehearse now (the due time is consumed); with `spin`, spin until the sample."""
        period = self._period_s
        if self._spin and self.due_s is not None and period and period >= SPIN_MIN_PERIOD_S:
            self.spin_until_s = self.due_s + REHEARSAL_LEAD_S + SPIN_AFTER_S
        self.due_s = None
        self.run_now()

    def run_now(self) -> None:
        """The guarded, counted call of the rehearsal (no schedule change)."""
        self._counters.rehearsals += 1
        try:
            self._rehearse()
        except Exception:
            self._limiter.warning(
                f"{self.stream}:rehearsal", "%s: rehearsal failed", self.stream, exc_info=True
            )


class RehearsalThread:
    """Runs a `Rehearsal` on a thread of its own, for transports whose callbacks run on a
    thread that cannot be woken ahead of a sample (Zenoh's network thread). `arrived` is called
    by that thread after each sample; the rehearsal then runs when due, serialised with the
    callback by the callback's own lock (the estimator service's)."""

    def __init__(self, rehearsal: Rehearsal, name: str) -> None:
        self.rehearsal = rehearsal
        self._cond = threading.Condition()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def arrived(self, now_s: float) -> None:
        with self._cond:
            idle = self.rehearsal.due_s is None
            self.rehearsal.arrived(now_s)
            # only a thread with nothing due needs waking: one that waits for an old due time
            # finds the new one when it wakes; back to back nothing is due, and nobody is woken
            if idle and self.rehearsal.due_s is not None:
                self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                if self._stopped:
                    return
                due = self.rehearsal.due_s
                delay = 1.0 if due is None else due - time.monotonic()
                if delay > 0:
                    self._cond.wait(delay)  # a sample may come first and move the due time
                    continue
                self.rehearsal.due_s = None  # taken: a sample arriving now sets the next one
            self.rehearsal.run_now()

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        if self._thread is not threading.current_thread():
            self._thread.join(5.0)


class LatestSlot:
    """Keeps only the newest payload; a worker thread delivers it (for ``latest_only``).

    The network thread only swaps a reference, so a slow callback never backs up the network:
    payloads that arrive while the callback runs replace each other (counted as superseded).
    """

    def __init__(self, delivery: Delivery, name: str) -> None:
        self._delivery = delivery
        self._cond = threading.Condition()
        self._payload: bytes | None = None
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def offer(self, payload: bytes) -> None:
        with self._cond:
            if self._payload is not None:
                self._delivery.counters.superseded += 1
            self._payload = payload
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._payload is None and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    return
                payload, self._payload = self._payload, None
            self._delivery(payload)

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
