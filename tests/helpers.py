"""Helpers the tests share (imported as ``tests.helpers``; fixtures live in conftest.py)."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable

from codec import Decoder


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
