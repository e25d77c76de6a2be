"""Mistakes of the user end with one line naming the bad value, exit status 2, no traceback
(README: "Every command has `--help`"): bad values, flags that do not go together, paths that
cannot be read or written."""

from __future__ import annotations

import argparse
import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from nodes import cli
from nodes.estimator.export_c import find_cc

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
MEASURED = ROOT / "tests" / "data" / "lg_hg2_551_US06_excerpt.csv"


def error_line(err: str, command: str) -> str:
    """The error line of a failed command's stderr (argparse puts its usage above it)."""
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert lines, "nothing on stderr"
    last = lines[-1]
    assert last.startswith(f"soc-hil {command}: error: "), err
    assert "\x1b[" not in err, err  # no colours from another program
    return last


def fails(argv: list[str], capsys, *names: str, one_line: bool = False) -> str:
    """Run ``soc-hil argv`` in-process; it must exit 2 with an error line naming ``names``."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    line = error_line(err, argv[0])
    if one_line:
        assert err.count("\n") == 1, err
    for name in names:
        assert name in line, line
    return line


def generic_csv(path: Path) -> Path:
    """The measured excerpt as a generic measured CSV (discharge positive)."""
    from nodes.dataset import load_csv

    ds = load_csv(MEASURED)
    rows = zip(ds.time_s, ds.current_A, ds.voltage_V, ds.temperature_C, ds.soc, strict=True)
    path.write_text(
        "time [s],current [A],voltage [V],temperature [degC],soc [-]\n"
        + "".join(",".join(repr(float(x)) for x in r) + "\n" for r in rows)
    )
    return path


# ---- values out of range ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("-300", "'-300' is not above absolute zero"),
        ("-273.15", "'-273.15' is not above absolute zero"),
        ("-1e3", "'-1e3' is not above absolute zero"),
        ("nan", "'nan' is not a finite number"),
        ("inf", "'inf' is not a finite number"),
    ],
)
def test_validate_plant_ambient_must_be_a_temperature(value, message, capsys):
    argv = ["validate-plant", "--data", str(MEASURED), "--no-figure", "--ambient-C", value]
    fails(argv, capsys, "--ambient-C", message)


def test_evaluate_tolerance_is_a_fraction(capsys):
    argv = ["evaluate", "--model", "coulomb", "--data", str(MEASURED), "--tolerance", "5"]
    fails(argv, capsys, "--tolerance", "'5'", "between 0 and 1")  # refused by its type


def test_the_library_refuses_a_tolerance_as_a_value_error():
    from nodes.dataset import load_csv
    from nodes.evaluator.offline import evaluate

    with pytest.raises(ValueError, match="tolerance"):
        evaluate("coulomb", load_csv(MEASURED), tolerance=1.5)


@pytest.mark.parametrize("value", ["99999", "0", "65536"])
def test_view_ports_are_checked_up_front(value, capsys):
    fails(["view", "--web", "--web-port", value], capsys, "--web-port", repr(value))
    fails(["view", "--web", "--grpc-port", value], capsys, "--grpc-port", repr(value))


@pytest.mark.parametrize("value", ["localhost", "999.1.1.1", "1.2.3"])
def test_view_bind_is_an_ip_address(value, capsys):
    fails(["view", "--web", "--bind", value], capsys, "--bind", repr(value))


def test_view_web_port_in_use_is_one_line_before_any_url(tmp_path, capsys):
    import socket

    from tests.test_report import _record

    _record(tmp_path, "layout2", "test_a", seed=0)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        argv = ["view", "--web", str(tmp_path), "--web-port", str(taken), "--grpc-port", "1"]
        assert cli.main(argv) == 2
    cap = capsys.readouterr()
    assert "open http" not in cap.out
    line = error_line(cap.err, "view")
    assert f"--web-port {taken}" in line and "in use" in line.lower(), line


@pytest.mark.parametrize(
    ("extra", "names"),
    [
        (["--delay-ms", "inf"], ["--delay-ms", "'inf'"]),
        (["--delay-ms", "-5"], ["--delay-ms", "'-5'"]),
        (["--drop", "1.5"], ["--drop", "'1.5'"]),
        (["--seed", "x"], ["--seed", "'x'"]),
        (["--listen", "256.1.1.1:5"], ["--listen", "'256.1.1.1:5'"]),
    ],
)
def test_the_relay_names_a_bad_value(extra, names, capsys):
    argv = ["relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", *extra]
    fails(argv, capsys, *names)


@pytest.mark.parametrize("value", ["-5x", "-1e3", "-5"])
def test_a_pace_that_starts_with_a_dash_is_named(value, capsys):
    argv = ["plant", "--data", str(MEASURED), "--pace", value]
    fails(argv, capsys, "--pace", repr(value))


def test_a_dash_value_reaches_the_type_in_a_real_process(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "nodes.cli", "plant", "--data", str(MEASURED), "--pace", "-5x"],
        capture_output=True,
        text=True,
        timeout=90,
        cwd=ROOT,
    )
    assert proc.returncode == 2
    assert "'-5x'" in error_line(proc.stderr, "plant")


def test_join_dash_values_leaves_numbers_and_the_rest_alone():
    j = cli.join_dash_values
    assert j(["plant", "--pace", "-5x"]) == ["plant", "--pace=-5x"]
    assert j(["x", "--a", "-1e3", "--b", "-5", "--c", "-.5"]) == [
        "x",
        "--a=-1e3",
        "--b",
        "-5",
        "--c",
        "-.5",
    ]
    assert j(["x", "--a", "--b"]) == ["x", "--a", "--b"]
    assert j(["x", "--", "--a", "-5x"]) == ["x", "--", "--a", "-5x"]


# ---- flags that do not go together ----------------------------------------------------------


def test_cell_capacity_needs_scale_to(capsys):
    argv = ["evaluate", "--model", "coulomb", "--data", str(MEASURED), "--cell-capacity-Ah", "2"]
    fails(argv, capsys, "--cell-capacity-Ah 2", "--scale-to", one_line=True)


def test_plant_refuses_flags_of_the_other_source(capsys):
    fails(
        ["plant", "--data", str(MEASURED), "--strategy", "cd"],
        capsys,
        "--strategy cd",
        "--cycle",
        one_line=True,
    )
    fails(["plant", "--data", str(MEASURED), "--seed", "3"], capsys, "--seed 3", one_line=True)
    fails(["plant", "--data", str(MEASURED), "--soc0", "0.5"], capsys, "--soc0 0.5", one_line=True)
    fails(
        ["plant", "--cycle", "udds", "--current-sign", "discharge-negative"],
        capsys,
        "--current-sign discharge-negative",
        "--data",
        one_line=True,
    )
    fails(
        ["plant", "--cycle", "udds", "--current-offset-A", "0.1"],
        capsys,
        "--current-offset-A 0.1",
        one_line=True,
    )
    fails(["plant", "--cycle", "udds", "--scale-to", "pack"], capsys, "--scale-to", one_line=True)


@pytest.mark.parametrize(
    ("extra", "names"),
    [
        (["--tau-s", "100"], ["--tau-s 100", "--method structured", "observer"]),
        (["--method", "observer", "--loop-tau-s", "200"], ["--loop-tau-s 200", "structured"]),
        (["--method", "observer", "--closed-loop-epochs", "3"], ["--closed-loop-epochs 3"]),
        (["--method", "open-loop", "--starts", "2"], ["--starts 2", "open-loop"]),
        (["--jacobian", "torch"], ["--jacobian torch", "structured"]),
        (["--method", "open-loop", "--augment-rc"], ["--augment-rc", "open-loop"]),
    ],
)
def test_train_refuses_flags_of_another_method(extra, names, tmp_path, capsys):
    argv = ["train", "--layout", "1", "--data", str(MEASURED), "--out", str(tmp_path / "m.json")]
    fails([*argv, *extra], capsys, *names, one_line=True)
    assert not (tmp_path / "m.json").exists()


@pytest.mark.parametrize(
    ("extra", "names"),
    [
        (["--replay", "5"], ["--replay", "measured cell-level files", "--synthetic"]),
        (["--replay-checks", "1"], ["--replay-checks", "measured cell-level files"]),
        (["--starts", "2"], ["--starts", "measured cell-level files"]),
        (["--augment-rc"], ["--augment-rc", "measured cell-level files"]),
        (["--loop-tau-s", "1.5"], ["--loop-tau-s 1.5", "two sample periods"]),
    ],
)
def test_train_refuses_what_the_cell_path_would_ignore(extra, names, tmp_path, capsys):
    argv = ["train", "--layout", "1", "--data", str(MEASURED), "--out", str(tmp_path / "m.json")]
    fails([*argv, *extra], capsys, *names, one_line=True)
    assert not (tmp_path / "m.json").exists()


def test_train_on_too_few_samples_is_one_line(tmp_path, capsys):
    tiny = tmp_path / "tiny.csv"
    tiny.write_text("\n".join(MEASURED.read_text().splitlines()[:20]) + "\n")
    argv = ["train", "--layout", "1", "--data", str(tiny), "--out", str(tmp_path / "m.json")]
    fails([*argv, "--synthetic", "0", "--no-progress"], capsys, "too little data", "19 samples")
    assert not (tmp_path / "m.json").exists()


def test_train_checks_out_before_training(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    argv = ["train", "--layout", "1", "--data", str(MEASURED), "--out", str(blocker / "m.json")]
    fails(argv, capsys, "--out", str(blocker), one_line=True)
    argv = ["train", "--layout", "1", "--data", str(tmp_path), "--out", str(tmp_path / "m.json")]
    fails(argv, capsys, "--data", str(tmp_path), "folder", one_line=True)


def test_export_c_level_is_the_artifacts_own(tmp_path, capsys):
    out = tmp_path / "c"
    argv = ["export-c", "--model", "layout2", "--level", "cell", "--out", str(out), "--no-build"]
    fails(argv, capsys, "--level cell", "layout2", "pack-level", one_line=True)
    assert not out.exists()
    argv = ["export-c", "--model", "lg_hg2_layout1", "--level", "pack", "--out", str(out)]
    fails([*argv, "--no-build"], capsys, "--level pack", "cell-level", one_line=True)
    # the artifact's own level, and coulomb's, are fine
    argv = ["export-c", "--model", "lg_hg2_layout1", "--level", "cell", "--out", str(out)]
    assert cli.main([*argv, "--no-build"]) == 0
    argv = ["export-c", "--model", "coulomb", "--level", "cell", "--out", str(tmp_path / "k")]
    assert cli.main([*argv, "--no-build"]) == 0


def test_export_c_bench_data_flags(tmp_path, capsys):
    out = str(tmp_path / "c")
    argv = ["export-c", "--model", "lg_hg2_layout1", "--out", out]
    fails(
        [*argv, "--bench-data", str(MEASURED), "--no-build"], capsys, "--bench-data", "--no-build"
    )
    fails([*argv, "--scale-to", "pack", "--no-build"], capsys, "--scale-to", "--bench-data")


def test_validate_plant_figure_and_no_figure_exclude_each_other(tmp_path, capsys):
    argv = ["validate-plant", "--data", str(MEASURED), "--figure", str(tmp_path / "f.png")]
    fails([*argv, "--no-figure"], capsys, "--no-figure", "--figure")
    assert not (tmp_path / "f.png").exists()


# ---- wrong messages -------------------------------------------------------------------------


def test_a_folder_is_not_a_missing_file(tmp_path, capsys):
    line = fails(["evaluate", "--model", "coulomb", "--data", str(tmp_path)], capsys, "--data")
    assert "folder" in line and "no such file" not in line


def test_bench_data_of_an_unknown_format_says_so(tmp_path, capsys):
    junk = tmp_path / "junk.csv"
    junk.write_text("a,b\n1,2\n")
    out = tmp_path / "c"
    argv = ["export-c", "--model", "layout2", "--out", str(out), "--bench-data", str(junk)]
    line = fails(argv, capsys, "--bench-data", "junk.csv", "not a format", one_line=True)
    assert "no such file" not in line
    assert not out.exists()  # refused before anything is written


def test_bench_data_must_be_of_the_models_level(tmp_path, capsys):
    out = tmp_path / "c"
    argv = ["export-c", "--model", "layout2", "--out", str(out), "--bench-data", str(MEASURED)]
    fails(argv, capsys, "--bench-data", "cell-level", "pack-level", one_line=True)
    assert not out.exists()


@pytest.mark.skipif(find_cc() is None, reason="no C compiler (cc) on this machine")
@pytest.mark.parametrize("fmt", ["lg_hg2", "generic"])
def test_bench_data_reads_measured_files(fmt, tmp_path, capsys):
    import json

    data = MEASURED if fmt == "lg_hg2" else generic_csv(tmp_path / "gen.csv")
    out = tmp_path / "c"
    argv = ["export-c", "--model", "lg_hg2_layout1", "--out", str(out), "--bench-data", str(data)]
    assert cli.main([*argv, "--json"]) == 0, capsys.readouterr().err
    res = json.loads(capsys.readouterr().out)
    from nodes.dataset import load_csv

    assert res["level"] == "cell" and res["steps"] == load_csv(data).n
    assert not (out / ".bench_data.csv").exists()


def test_an_unknown_flag_names_the_sub_command(capsys):
    fails(["validate-plant", "--data", str(MEASURED), "--bogus"], capsys, "--bogus")
    assert cli.main(["--bogus", "view"]) == 2  # before the command: the top-level parser's
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("soc-hil: error: ")


@pytest.mark.parametrize(
    ("figure", "message"),
    [("nodir/x.png", "no folder 'nodir'"), ("fig.txt", "expected a .png file")],
)
def test_validate_plant_figure_is_checked_before_the_work(
    figure, message, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    argv = ["validate-plant", "--data", str(MEASURED), "--figure", figure]
    fails(argv, capsys, "--figure", repr(figure), message, one_line=True)
    assert not (tmp_path / figure).exists()


# ---- OSErrors of the user's paths -----------------------------------------------------------


def _parser_raising(exc: Exception):
    def run(_args):
        raise exc

    def build(_argv):
        p = argparse.ArgumentParser(prog="soc-hil")
        p.add_argument("-v", "--verbose", action="count", default=0)
        sub = p.add_subparsers(dest="command")
        x = sub.add_parser("x")
        x.add_argument("--out", default=None)
        x.set_defaults(_run=run)
        return p

    return build


@pytest.mark.parametrize(
    "exc",
    [
        PermissionError(errno.EACCES, "Permission denied", "out/f.tmp"),
        OSError(errno.EROFS, "Read-only file system", "out/f.tmp"),
        FileExistsError(errno.EEXIST, "File exists", "out/f.tmp"),
        IsADirectoryError(errno.EISDIR, "Is a directory", "out/f.tmp"),
        NotADirectoryError(errno.ENOTDIR, "Not a directory", "out/f.tmp"),
        FileNotFoundError(errno.ENOENT, "No such file or directory", "out/f.tmp"),
    ],
)
def test_an_os_error_of_a_users_path_is_one_line(exc, monkeypatch, capsys):
    monkeypatch.setattr(cli, "build_parser", _parser_raising(exc))
    monkeypatch.delenv("SOC_HIL_DEBUG", raising=False)
    assert cli.main(["x", "--out", "out"]) == 2
    assert capsys.readouterr().err == f"soc-hil x: error: {exc.strerror}: out/f.tmp\n"
    monkeypatch.setenv("SOC_HIL_DEBUG", "1")  # the README: the traceback of user mistakes too
    with pytest.raises(type(exc)):
        cli.main(["x", "--out", "out"])


def test_an_os_error_elsewhere_is_a_bug(monkeypatch, tmp_path):
    monkeypatch.delenv("SOC_HIL_DEBUG", raising=False)
    elsewhere = str(tmp_path / "internal.json")
    exc = PermissionError(errno.EACCES, "Permission denied", elsewhere)
    monkeypatch.setattr(cli, "build_parser", _parser_raising(exc))
    with pytest.raises(PermissionError):
        cli.main(["x", "--out", "/nowhere/else"])
    monkeypatch.setattr(cli, "build_parser", _parser_raising(OSError(errno.EIO, "I/O error", "a")))
    with pytest.raises(OSError):
        cli.main(["x"])


@pytest.fixture(scope="module")
def unprivileged(tmp_path_factory) -> list[str]:
    """The command prefix that runs without the override of file permissions (root drops
    CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH with setpriv); skips where that is not possible."""
    prefix: list[str] = []
    if os.geteuid() == 0:
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            pytest.skip("root without setpriv: file permissions do not apply")
        prefix = [setpriv, "--bounding-set", "-dac_override,-dac_read_search", "--"]
    probe = tmp_path_factory.mktemp("probe") / "p"
    probe.write_text("x")
    probe.chmod(0)
    proc = subprocess.run([*prefix, "cat", str(probe)], capture_output=True, timeout=30)
    if proc.returncode == 0:
        pytest.skip("file permissions do not apply here")
    return prefix


def run_cli(prefix: list[str], cwd: Path, *argv: str) -> tuple[int, str]:
    env = {k: v for k, v in os.environ.items() if k != "SOC_HIL_DEBUG"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [*prefix, sys.executable, "-m", "nodes.cli", *argv],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env=env,
    )
    return proc.returncode, proc.stderr


@pytest.fixture
def locked(tmp_path) -> dict[str, Path]:
    """An unreadable data file, an unreadable model artifact and a read-only folder."""
    data = tmp_path / "unread.csv"
    shutil.copy(MEASURED, data)
    model = tmp_path / "model.json"
    shutil.copy(ROOT / "nodes" / "estimator" / "models" / "lg_hg2_layout1.json", model)
    ro = tmp_path / "ro"
    ro.mkdir()
    for p in (data, model):
        p.chmod(0)
    ro.chmod(0o555)
    yield {"data": data, "model": model, "ro": ro}
    for p in (data, model, ro):
        p.chmod(0o755)


@pytest.mark.timeout(600)
def test_unreadable_files_and_read_only_folders(unprivileged, locked, tmp_path):
    data, model, ro = locked["data"], locked["model"], locked["ro"]
    cases = [
        (["evaluate", "--model", "coulomb", "--data", str(data)], ["--data", "unread.csv"]),
        (["validate-plant", "--data", str(data), "--no-figure"], ["--data", "unread.csv"]),
        (
            ["train", "--layout", "1", "--data", str(data), "--out", str(tmp_path / "m.json")],
            ["--data", "unread.csv"],
        ),
        (
            ["evaluate", "--model", str(model), "--data", str(MEASURED)],
            ["Permission denied", "model.json"],
        ),
        (["datasets", "--out", str(ro), "--no-progress"], ["Permission denied", str(ro)]),
        (
            ["export-c", "--model", "layout2", "--out", str(ro), "--no-build"],
            ["Permission denied", str(ro)],
        ),
        (
            ["export-c", "--model", "layout2", "--out", str(ro / "sub"), "--no-build"],
            ["Permission denied", str(ro / "sub")],
        ),
        (
            ["validate-plant", "--data", str(MEASURED), "--figure", str(ro / "x.png")],
            ["--figure", "not writable"],
        ),
        (["validate-plant", "--data", str(MEASURED)], ["figure", "not writable", "--no-figure"]),
    ]
    for argv, names in cases:
        rc, err = run_cli(unprivileged, ro, *argv)  # run in the read-only folder
        assert rc == 2, (argv, err)
        line = error_line(err, argv[0])
        assert err.strip().splitlines()[-1] == line
        for name in names:
            assert name.lower() in line.lower(), (argv, line)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("role", ["estimator", "evaluator"])
def test_a_udp_port_in_use_is_one_line(role, tmp_path):
    import socket
    import subprocess
    import sys

    from nodes.transport import free_udp_port_base
    from nodes.transport.cli import UDP_PORT_OFFSETS

    base = free_udp_port_base()
    args = ["--no-state"] if role == "estimator" else ["--out", str(tmp_path / "run")]
    port = base + UDP_PORT_OFFSETS[(role, "measurement")]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", port))  # the role's measurement port
        proc = subprocess.run(
            [sys.executable, "-m", "nodes.cli", role, "--transport", "udp",
             "--udp-port-base", str(base), *args],
            capture_output=True, text=True, timeout=50,
        )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"cannot bind UDP measurement socket to 127.0.0.1:{port}" in proc.stderr.splitlines()[-1]


@pytest.mark.parametrize("module", ["identify", "derive_tables"])
def test_the_cell_identification_names_a_bad_data_folder(module, tmp_path, capsys):
    import importlib

    main = importlib.import_module(f"nodes.plant.{module}").main
    out = ["--out", str(tmp_path / ("x.json" if module == "identify" else "dt"))]
    for data, needle in ((tmp_path / "nope", "not a folder"), (tmp_path, "C20DisCh_parsed.csv")):
        with pytest.raises(SystemExit) as exc:
            main(["--data", str(data), *out])
        assert exc.value.code == 2
        line = capsys.readouterr().err.strip().splitlines()[-1]
        assert str(data) in line and needle in line, line


def test_train_refuses_an_infinite_option_and_names_a_constant_input(tmp_path, capsys):
    rows = ["time_s,current_A,voltage_V,temperature_C,soc,current_true_A"]
    rows += [
        f"{0.1 * k:.1f},{k % 7 - 3},{50 - 0.01 * k},25.0,{0.8 - 1e-5 * k},0" for k in range(40)
    ]
    data = tmp_path / "flat.csv"
    data.write_text("\n".join(rows) + "\n")
    base = ["train", "--layout", "1", "--data", str(data), "--out", str(tmp_path / "m.json")]
    fails([*base, "--loop-tau-s", "inf"], capsys, "--loop-tau-s", "'inf'")
    fails([*base, "--epochs", "1", "--replay", "0", "--replay-checks", "0", "--no-progress"],
          capsys, "temperature_C", "--no-temperature")  # fmt: skip
    assert not (tmp_path / "m.json").exists()


def test_plant_checks_its_stats_file_before_the_run(tmp_path, capsys):
    fails(["plant", "--cycle", "us06", "--stats-json", str(tmp_path)], capsys, "--stats-json")
    missing = tmp_path / "no" / "s.json"
    fails(["plant", "--cycle", "us06", "--stats-json", str(missing)], capsys, "--stats-json")
