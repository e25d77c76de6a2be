"""Pieces every peer loop shares: an explicit stop on SIGINT/SIGTERM, the ready file that tells a
launcher a peer has declared its streams, and pacing. (Bad input is counted and logged,
rate-limited, by the transport's delivery wrapper: a peer callback just raises ValueError.)"""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nodes.errors import UserError

#: a run whose plant has been silent this long [s] (at least 10 sample periods) is over: the
#: UDP peers' way to notice a crashed plant (Zenoh peers also see its liveliness token go)
PLANT_SILENT_S = 5.0
#: how long after the plant's liveliness token went its run is ended [s]: its end message may
#: still be on the way, and a router restart takes every token away for a second or two
PLANT_GONE_GRACE_S = 5.0


def plant_silent_s(sample_period_s: float) -> float:
    """Seconds of silence after which a run's plant counts as gone."""
    return max(PLANT_SILENT_S, 10.0 * float(sample_period_s))


class StopFlag:
    """Set by SIGINT/SIGTERM (when installed in the main thread) or by `set()`."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal_name: str | None = None

    def install(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.signal_name = signal.Signals(signum).name
        self._event.set()

    def set(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout_s: float | None) -> bool:
        return self._event.wait(timeout_s)


def write_ready_file(path: str | Path | None) -> None:
    """Tell a launcher that this peer's subscriptions and publishers are declared."""
    if path:
        Path(path).write_text("ready\n")


@dataclass(frozen=True)
class Pace:
    """How fast the plant sends: `realtime` (1x), `Nx` (N times real time) or `lockstep`."""

    lockstep: bool
    speedup: float  # ignored in lockstep

    @classmethod
    def parse(cls, text: str) -> Pace:
        """``realtime`` | ``lockstep`` | ``Nx`` (N > 0); ``ValueError`` naming anything else."""
        text = text.strip().lower()
        if text == "lockstep":
            return cls(lockstep=True, speedup=float("inf"))
        if text == "realtime":
            return cls(lockstep=False, speedup=1.0)
        m = re.fullmatch(r"([0-9]*\.?[0-9]+)x", text)
        if not m or float(m.group(1)) <= 0:
            raise ValueError(f"bad pace {text!r}: expected realtime, lockstep or Nx (e.g. 10x)")
        return cls(lockstep=False, speedup=float(m.group(1)))

    def __str__(self) -> str:
        if self.lockstep:
            return "lockstep"
        return "realtime" if self.speedup == 1.0 else f"{self.speedup:g}x"


class Pacer:
    """Deadline scheduler honouring a run's time stamps: sample k is due at
    ``t0 + (time_s[k] − time_s[0]) / speedup`` (measured files keep their irregular steps; no
    drift accumulates)."""

    def __init__(self, time_s, pace: Pace) -> None:
        t = [float(x) for x in time_s]
        self._due = [] if pace.lockstep else [(x - t[0]) / pace.speedup for x in t]
        self._t0 = time.perf_counter()

    def wait_until(self, k: int, stop: StopFlag) -> None:
        if not self._due:
            return
        delay = self._t0 + self._due[k] - time.perf_counter()
        if delay > 0:
            stop.wait(delay)


#: arrays at least this large [bytes] get their own memory map (glibc's initial default)
MMAP_THRESHOLD_BYTES = 128 * 1024


def fixed_malloc_threshold() -> bool:
    """Keep glibc's mmap threshold at `MMAP_THRESHOLD_BYTES` for this process; True if set.

    glibc raises its threshold each time a mapped block is freed, so after the first long run
    an evaluator's scoring temporaries (float64 arrays of a run's samples, 144 kB at 18,000)
    come from the heap, which keeps them after they are freed. At the fixed threshold each one
    is mapped and given back. A no-op (False) where the C library is not glibc.
    """
    import ctypes
    import ctypes.util
    import platform

    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, MMAP_THRESHOLD_BYTES))  # -3 = M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False


class CpuLatencyQos:
    """Hold the Linux PM QoS CPU latency at 0 µs while open (what `cyclictest` does for real-time
    runs): idle CPUs then poll instead of halting, so a sample arriving at an idle peer is not
    delayed by the CPU's wake-up. Needs write access to /dev/cpu_dma_latency (root); without it
    a warning is logged and nothing changes. The request ends when the file is closed."""

    PATH = "/dev/cpu_dma_latency"

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.active = False
        self._fd: int | None = None

    def __enter__(self) -> CpuLatencyQos:
        if self.enabled:
            import logging
            import os
            import struct

            try:
                self._fd = os.open(self.PATH, os.O_WRONLY)
                os.write(self._fd, struct.pack("i", 0))
                self.active = True
            except OSError as exc:
                logging.getLogger(__name__).warning(
                    "--low-latency: cannot hold %s at 0: %s", self.PATH, exc
                )
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            import os

            os.close(self._fd)
            self._fd, self.active = None, False


def add_low_latency_arg(parser) -> None:
    parser.add_argument(
        "--low-latency",
        action="store_true",
        help="keep idle CPUs polling while running (Linux PM QoS, "
        "/dev/cpu_dma_latency = 0; needs root): lower round trips, more power",
    )


def percentiles(values) -> dict[str, float | None]:
    """p50, p99 and max of the finite entries of `values` (all None when there are none)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


def check_output_file(
    path: str | os.PathLike,
    what: str,
    *,
    suffix: str | None = None,
    make_folders: bool = False,
    hint: str = "",
) -> Path:
    """`path` if a file can be written there, checked before the work that makes it; else a
    ``UserError`` ``<what>: <why>`` (a folder, no folder, a folder or a file not writable, not
    ``suffix``). ``make_folders``: missing folders will be made (the first existing one above
    must be writable). ``hint`` ends the not-writable messages."""
    path = Path(path)
    if suffix is not None and path.suffix.lower() != suffix:
        raise UserError(f"{what}: expected a {suffix} file")
    if path.is_dir():
        raise UserError(f"{what}: a folder, not a file")
    folder = path.parent
    while make_folders and not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.exists():
        raise UserError(f"{what}: no folder {str(folder)!r}")
    if not folder.is_dir():
        raise UserError(f"{what}: {str(folder)!r} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"{what}: the folder {str(folder)!r} is not writable{hint}")
    if path.exists() and not os.access(path, os.W_OK):
        raise UserError(f"{what}: the file is not writable{hint}")
    return path
