"""The command line: one validation style, user mistakes as one line, bugs with a traceback."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from nodes import cli
from nodes.errors import UserError

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["evaluate", "--model", "coulomb", "--data", "nope.csv"], "--data: 'nope.csv': no such"),
        (["datasets", "--seed", "-3"], "--seed: '-3' must be >= 0"),
        (["plant", "--cycle", "udds", "--limit", "1"], "--limit: '1' must be >= 2"),
        (["plant", "--cycle", "udds", "--wait-s", "0"], "--wait-s: '0' must be > 0"),
        (["plant", "--cycle", "udds", "--soc0", "x"], "--soc0: 'x' is not a number"),
        (["estimator", "--runs", "-1"], "--runs: '-1' must be >= 0"),
        (["evaluator", "--runs", "two"], "--runs: 'two' is not an integer"),
        (["demo", "--pace", "warp"], "--pace: 'warp': expected realtime"),
        (["bench", "--repeats", "0"], "--repeats: '0' must be >= 1"),
        (["train", "--layout", "1", "--out", "m.json", "--starts", "0"], "--starts: '0'"),
    ],
)
def test_bad_arguments_name_the_value_and_exit_2(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err


def test_user_errors_are_one_line_and_bugs_keep_their_traceback(monkeypatch, capsys):
    def fail_user(_args):
        raise UserError("bad --thing 'x': expected y")

    def fail_bug(_args):
        raise ValueError("an internal invariant broke")

    def build(fail):
        def parser(argv):
            p = argparse.ArgumentParser(prog="soc-hil")
            p.add_argument("-v", "--verbose", action="count", default=0)
            sub = p.add_subparsers(dest="command")
            sub.add_parser("x").set_defaults(_run=fail)
            return p

        return parser

    monkeypatch.setattr(cli, "build_parser", build(fail_user))
    assert cli.main(["x"]) == 2
    assert capsys.readouterr().err == "soc-hil x: error: bad --thing 'x': expected y\n"
    monkeypatch.setattr(cli, "build_parser", build(fail_bug))
    with pytest.raises(ValueError, match="internal invariant"):
        cli.main(["x"])


def test_a_bad_dataset_file_is_a_user_error(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,current_A,voltage_V\n0.1,1,50\n")
    assert cli.main(["evaluate", "--model", "coulomb", "--data", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "misses column(s) current_true_A" in err and "Traceback" not in err
    assert cli.main(["evaluate", "--model", "layout9", "--data", str(bad)]) == 2


def test_progress_bars_only_on_a_terminal(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "nodes.cli", "datasets", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert "\r" not in proc.stderr and "\r" not in proc.stdout
    assert (tmp_path / "test_a.csv").is_file()
