"""The web viewer in a real browser: a finished recording, served by `soc-hil view --web`, is
loaded by headless Chromium and shows the whole run, every series visible."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nodes.evaluator.recorder import BLACK, BLUE, RED, RunRecorder
from nodes.transport.local import free_tcp_ports
from tests.browser import chromium, screenshot_when

pytest.importorskip("websocket", reason="needs websocket-client (the [test] extra)")
Image = pytest.importorskip("PIL.Image", reason="needs pillow (with matplotlib, [report])")
pytestmark = [
    pytest.mark.skipif(chromium() is None, reason="needs chromium (apt install chromium)"),
    pytest.mark.timeout(240),
]


def _write_finished_run(path: Path, n: int = 6000) -> None:
    """A 10-minute run as the evaluator writes it: live batches, the simulation at the end."""
    rng = np.random.default_rng(0)
    seq = np.arange(n)
    ref = np.linspace(0.85, 0.45, n)
    hil = ref + 0.01 * np.sin(seq / 400.0)
    with RunRecorder(path, layout="layout2", dataset="test_a") as rec:
        for lo in range(0, n, 500):
            sl = slice(lo, lo + 500)
            rec.log_batch(
                seq=seq[sl],
                time_s=0.1 * seq[sl],
                soc_ref=ref[sl],
                current_A=rng.normal(5.0, 30.0, n)[sl],
                voltage_V=50.0 + rng.normal(0.0, 1.0, n)[sl],
                temperature_C=25.0 + 0.002 * seq[sl],
                soc_hil=hil[sl],
                latency_ms=rng.uniform(0.2, 0.6, n)[sl],
            )
        rec.log_sim(seq=seq, time_s=0.1 * seq, soc_sim=hil)


def _near(rgb: np.ndarray, color: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return np.all(np.abs(rgb.astype(int) - np.array(color)) <= tol, axis=-1)


def _coverage(png: bytes) -> dict[str, float]:
    """Fraction of the plot columns (x) in which each series' colour appears: a line drawn over
    the whole run covers most columns; a following one-minute window or a missing line does
    not."""
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    h, w, _ = rgb.shape
    plots = rgb[int(0.05 * h) : int(0.9 * h), int(0.16 * w) : int(0.78 * w)]
    return {
        name: float(np.mean(_near(plots, color).any(axis=0)))
        for name, color in (("reference", BLACK), ("sim", RED), ("hil", BLUE))
    }


def test_the_web_viewer_shows_the_whole_finished_run(tmp_path):
    rrd = tmp_path / "layout2_test_a.rrd"
    _write_finished_run(rrd)
    ports = free_tcp_ports(["web", "grpc"])  # bound together: distinct
    web, grpc = ports["web"], ports["grpc"]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nodes.cli",
            "view",
            "--web",
            str(rrd),
            "--web-port",
            str(web),
            "--grpc-port",
            str(grpc),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        lines = [proc.stdout.readline(), proc.stdout.readline()]
        url = next(line.split()[1] for line in lines if line.startswith("open http"))
        assert url.startswith(f"http://127.0.0.1:{web}/")

        def ready(png: bytes) -> bool:
            cov = _coverage(png)
            return all(v > 0.5 for v in cov.values())

        png, ok = screenshot_when(url, ready, timeout_s=150.0)
        (tmp_path / "viewer.png").write_bytes(png)
        out = os.environ.get("SOC_HIL_VIEWER_SCREENSHOT")
        if out:
            Path(out).write_bytes(png)
        cov = _coverage(png)
        # reference, simulation and HIL drawn across the whole plot width: the whole run is
        # in view and no series is missing
        assert ok, f"not rendered as expected within 150 s: coverage {cov}"
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert proc.returncode == 0
