"""`soc-hil bench soak`: a few seconds of the soak benchmark, its JSON lines and its clean stop.

The benchmark itself runs for an hour (docs/benchmarks.md); these only check that it works.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from nodes import cli

ROLES = {"plant", "estimator", "evaluator"}
FIGURES = {"rss_1min_mb", "rss_max_mb", "rss_last_mb", "growth_mb", "fd_first", "fd_last"}


def soak(cwd, *args: str) -> subprocess.Popen:
    """`soc-hil bench soak ARGS` in `cwd` (where the estimator keeps its state)."""
    return subprocess.Popen(
        [sys.executable, "-m", "nodes.cli", "bench", "soak", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def check_report(line: dict) -> None:
    assert line["t_s"] >= 0 and line["peers"], line
    for role, usage in line["peers"].items():
        assert role in ROLES
        assert usage["rss_mb"] > 0 and usage["fds"] >= 3 and usage["pid"] > 0, usage


@pytest.mark.timeout(90)
def test_a_short_soak_reports_every_interval_and_sums_up(tmp_path):
    proc = soak(
        tmp_path, "--minutes", "0.2", "--interval-s", "3", "--transport", "udp", "--run-s", "4"
    )
    out, err = proc.communicate(timeout=80)
    assert proc.returncode == 0, err
    lines = [json.loads(x) for x in out.splitlines()]
    reports, summary = lines[:-1], lines[-1]["summary"]
    assert len(reports) >= 5 and reports[-1].get("final") is True  # t = 0, 3, 6, 9 s and 12 s
    for line in reports:
        check_report(line)
    assert [r["t_s"] for r in reports[:4]] == pytest.approx([0, 3, 6, 9], abs=1.0)
    assert {"estimator", "evaluator"} <= set(reports[-1]["peers"])
    assert summary["failure"] is None and summary["stopped_by"] is None
    assert summary["transport"] == "udp" and 11 <= summary["elapsed_s"] < 40
    assert set(summary["peers"]) == ROLES
    for role, peer in summary["peers"].items():
        assert set(peer) >= FIGURES, (role, peer)
        assert peer["rss_1min_mb"] is None and peer["growth_mb"] is None  # under a minute
    assert summary["peers"]["plant"]["processes"] >= 2  # 4-s runs back to back
    assert summary["verdict"].startswith("inconclusive")
    runs = summary["plant_runs"]
    assert len(runs) >= 2 and all(r["lost"] == 0 and r["answered"] == r["sent"] for r in runs)
    ev = summary["evaluator_runs"]
    assert len(ev) == len(runs) and all(r["identical_to_sim"] is True for r in ev), ev
    assert "soak: target (growth <= 5 MB): inconclusive" in err


@pytest.mark.timeout(90)
def test_sigterm_ends_a_soak_cleanly_with_its_summary(tmp_path):
    proc = soak(tmp_path, "--minutes", "10", "--interval-s", "2")
    try:
        first = json.loads(proc.stdout.readline())  # the report at t = 0: the rig is up
        check_report(first)
        time.sleep(2.5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    summary = json.loads(out.splitlines()[-1])["summary"]
    assert summary["stopped_by"] == "SIGTERM" and summary["failure"] is None
    assert summary["elapsed_s"] < 30 and summary["transport"] == "zenoh"
    assert set(summary["peers"]) == ROLES
    assert len(summary["evaluator_runs"]) == 1  # the run cut short is scored
    assert "Traceback" not in err


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["bench", "--minutes", "1"], "--minutes is an option of `soc-hil bench soak`"),
        (["bench", "rig", "--interval-s", "5"], "--interval-s is an option of `soc-hil bench"),
        (["bench", "soak", "--minutes", "0"], "--minutes: '0' must be > 0"),
        (["bench", "soak", "--cycle", "nope"], "bad --cycle 'nope': known cycles are"),
        (["bench", "warp"], "invalid choice: 'warp'"),
    ],
)
def test_bad_soak_arguments_name_the_value(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err, err
