"""Headless Chromium driven over the DevTools protocol: open a page, screenshot it when ready.

Used by the browser test of the web viewer, and to take the README's viewer screenshot:

    python -m tests.browser URL OUT.png [--wait-s 120]
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

from nodes.transport.local import free_tcp_ports

__all__ = ["chromium", "screenshot_when"]

#: flags that let the web viewer's WebGL render on a machine without a GPU
FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--ignore-gpu-blocklist",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--remote-allow-origins=*",
    "--no-first-run",
)


def chromium() -> str | None:
    """The Chromium executable, or None when there is none."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def screenshot_when(
    url: str,
    ready: Callable[[bytes], bool],
    *,
    timeout_s: float = 120.0,
    every_s: float = 3.0,
    size: tuple[int, int] = (1400, 1000),
) -> tuple[bytes, bool]:
    """Open ``url`` in headless Chromium and take PNG screenshots every ``every_s`` until
    ``ready(png)`` holds or ``timeout_s`` passed; returns (the last PNG, whether it was ready)."""
    import websocket  # websocket-client, of the [test] extra

    exe = chromium()
    if exe is None:
        raise FileNotFoundError("no chromium executable")
    port = free_tcp_ports(["devtools"])["devtools"]
    # chromium's helpers may still write to the profile while it is removed
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen(
            [
                exe,
                *FLAGS,
                f"--window-size={size[0]},{size[1]}",
                f"--remote-debugging-port={port}",
                "--remote-debugging-address=127.0.0.1",
                f"--user-data-dir={profile}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # its own group: the helpers are stopped with it
        )
        try:
            deadline = time.monotonic() + 30.0
            while True:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2) as r:
                        tabs = json.load(r)
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
            page = next(t for t in tabs if t.get("type") == "page")
            ws = websocket.create_connection(
                page["webSocketDebuggerUrl"], suppress_origin=True, timeout=60
            )
            ids = iter(range(1, 1_000_000))

            def call(method: str, **params) -> dict:
                n = next(ids)
                ws.send(json.dumps({"id": n, "method": method, "params": params}))
                while True:
                    msg = json.loads(ws.recv())
                    if msg.get("id") == n:
                        return msg.get("result", {})

            call("Page.enable")
            call("Page.navigate", url=url)
            end = time.monotonic() + timeout_s
            while True:
                time.sleep(every_s)
                png = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
                if ready(png):
                    return png, True
                if time.monotonic() > end:
                    return png, False
        finally:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("url")
    p.add_argument("out")
    p.add_argument("--wait-s", type=float, default=60.0, help="wait this long, then shoot")
    a = p.parse_args()
    t0 = time.monotonic()
    png, _ = screenshot_when(a.url, lambda _png: time.monotonic() - t0 > a.wait_s)
    Path(a.out).write_bytes(png)
    sys.exit(0)
