"""Starting peers as separate OS processes on one machine (used by `soc-hil demo` and `bench`).

Every peer is ``python -m nodes.cli ROLE ...``; a hidden ``--ready-file`` tells us when it has
declared its subscriptions, so nothing waits on a fixed sleep. Zenoh peers form a full mesh on
loopback with ports picked at run time and multicast scouting off: the evaluator listens, each
estimator listens and connects to the evaluator, each plant connects to both (one connection per
pair is enough for a mesh, and a restarted plant needs no port of its own).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from nodes.errors import UserError
from nodes.transport import free_tcp_ports, free_udp_port_base, udp_loopback_args

log = logging.getLogger(__name__)


class Peer:
    """One peer process; `stop()` sends SIGTERM and waits, then kills."""

    def __init__(
        self,
        role: str,
        args: list[str],
        *,
        log_dir: Path,
        quiet: bool = True,
        program: list[str] | None = None,
    ) -> None:
        """``program``: the command to run instead of ``python -m nodes.cli ROLE`` (it must take
        ``--ready-file``, e.g. the generated C estimator)."""
        self.role = role
        fd, ready = tempfile.mkstemp(prefix=f"soc-hil-{role}-", suffix=".ready")
        os.close(fd)
        os.unlink(ready)
        self.ready_file = Path(ready)
        self.log_path = Path(log_dir) / f"{role}-{time.strftime('%H%M%S')}-{os.getpid()}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        head = program or [sys.executable, "-m", "nodes.cli", role]
        self.cmd = [*head, *args, "--ready-file", str(self.ready_file)]
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - lives as long as the process
        log.info("starting %s: %s", role, " ".join(self.cmd))
        # Progress bars of a plant go to our terminal; everything else to its log file.
        stderr = None if (role == "plant" and not quiet) else self._log
        self.proc = subprocess.Popen(
            self.cmd, stdout=self._log, stderr=stderr, stdin=subprocess.DEVNULL
        )

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.ready_file.exists():
            if self.proc.poll() is not None:
                raise UserError(
                    f"{self.role} exited with {self.proc.returncode} before it was "
                    f"ready; see {self.log_path}:\n{self.tail()}"
                )
            if time.monotonic() > deadline:
                raise UserError(f"{self.role} not ready after {timeout_s:g} s; see {self.log_path}")
            time.sleep(0.02)

    def wait(self, timeout_s: float | None = None) -> int:
        try:
            rc = self.proc.wait(timeout_s)
        finally:
            self._cleanup()
        return rc

    def stop(self, timeout_s: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop after SIGTERM: killing it", self.role)
                self.proc.kill()
                self.proc.wait()
        self._cleanup()
        return self.proc.returncode

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def _cleanup(self) -> None:
        self.ready_file.unlink(missing_ok=True)
        if not self._log.closed:
            self._log.close()


class LocalRig:
    """Transport options for peers on this machine: call `args(role)` for each process."""

    def __init__(self, transport: str, rig: str = "default") -> None:
        if transport not in ("zenoh", "udp"):
            raise UserError(f"bad --transport {transport!r}: expected zenoh or udp")
        self.transport = transport
        self.rig = rig
        self._udp_base = free_udp_port_base() if transport == "udp" else None
        self._ports: dict[str, int] = {}

    def _port(self, role: str, fresh: bool) -> int:
        if fresh or role not in self._ports:
            self._ports[role] = free_tcp_ports([role])[role]
        return self._ports[role]

    def args(self, role: str, *, fresh_port: bool = False) -> list[str]:
        """Options for a new `role` process (an estimator or evaluator gets a new port when
        `fresh_port`, e.g. after the previous one exited)."""
        common = ["--rig", self.rig]
        if self.transport == "udp":
            return [*common, *udp_loopback_args(self._udp_base)]
        out = [*common, "--transport", "zenoh", "--mode", "peer", "--no-multicast-scouting"]
        listen_roles = {
            "evaluator": (),
            "estimator": ("evaluator",),
            "plant": ("evaluator", "estimator"),
        }[role]
        if role != "plant":
            out += ["--listen", f"tcp/127.0.0.1:{self._port(role, fresh_port)}"]
        for other in listen_roles:
            if other in self._ports:
                out += ["--connect", f"tcp/127.0.0.1:{self._ports[other]}"]
        return out
