"""Helpers the tests share (imported as ``tests.helpers``; fixtures live in conftest.py)."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable

from codec import Decoder, Estimate, Measurement, Reference, RunControl

#: one valid message of each stream
MESSAGES = {
    "measurement": Measurement(0, 0.0, 12.5, 50.1, 25.0),
    "reference": Reference(0, 0.0, 0.8, 12.0),
    "estimate": Estimate(0, 0.0, 0.79, "layout2:0123abcd", 5.5),
    "run": RunControl(0, "start", "run-1", "test_a", 100, 0.1, 0.8),
}


def unique_rig() -> str:
    return f"test-{uuid.uuid4().hex[:12]}"


def wait_until(predicate: Callable[[], bool], timeout_s: float = 10.0, poll_s: float = 0.002):
    """Poll `predicate` until it holds (True) or `timeout_s` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


class Inbox:
    """A subscription callback that decodes and keeps every message; `wait(n)` blocks until n."""

    def __init__(self, decoder: Decoder | None = None) -> None:
        self.decoder = decoder or Decoder()
        self.messages: list = []
        self._cond = threading.Condition()

    def __call__(self, payload: bytes) -> None:
        msg = self.decoder.decode(payload)  # DecodeError propagates: the transport counts it
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def wait(self, n: int, timeout_s: float = 10.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.messages) >= n, timeout_s)


def estimator_done_stats(log_text: str) -> dict:
    """The counts of an estimator's final ``estimator done: {...} transport {...}`` log line."""
    import json

    return json.loads(log_text.split("estimator done: ", 1)[1].split(" transport ", 1)[0])


def sigterm_after(proc, delay_s: float, timeout_s: float = 20.0) -> tuple[str, float]:
    """SIGTERM `proc` (a text-mode Popen) after `delay_s`: its stderr and the seconds it took
    to exit after the signal (killed if it outlives `timeout_s`)."""
    import signal

    try:
        time.sleep(delay_s)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=timeout_s)
        return err, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
