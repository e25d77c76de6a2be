"""The data reader (`nodes.dataset.load_csv`) on bad files: one-line errors naming the file, the
column and the row, the same checks for every format, values shown in the file's own unit."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from nodes.cli import main
from nodes.dataset import COLUMNS, REQUIRED_COLUMNS, load_csv, write_csv

pytestmark = pytest.mark.timeout(60)

DS_HEADER = ",".join(COLUMNS)
GEN_HEADER = "time [s],current [A],voltage [V],temperature [degC],soc [-]"


def _ds_rows(n: int = 30, t0: float = 0.1, dt: float = 0.1) -> list[list[str]]:
    """Rows of a small pack dataset CSV as written by `soc-hil datasets` (text cells)."""
    return [
        [f"{t0 + k * dt:.1f}", "5.5", "5.4", "56.2", "25.0", f"{0.8 - k * 1e-5:.12f}", "0.0", "0"]
        for k in range(n)
    ]


def _gen_rows(n: int = 30) -> list[list[str]]:
    return [[f"{k:.1f}", "1.5", "4.1", "25.0", f"{0.9 - k * 1e-4:.6f}"] for k in range(n)]


def _write(tmp_path: Path, header: str, rows, name: str = "f.csv") -> Path:
    p = tmp_path / name
    p.write_text("\n".join([header, *(",".join(r) for r in rows)]) + "\n")
    return p


def _set(rows, k: int, j: int, value: str):
    rows[k][j] = value
    return rows


def _load_error(path, **kw) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "input contained no data" must not show
        with pytest.raises(ValueError) as exc:
            load_csv(path, **kw)
    msg = str(exc.value)
    assert "\n" not in msg and "np.float64" not in msg
    assert str(path) in msg
    return msg


def test_generated_datasets_load_exactly_as_written(dataset_dir):
    for name in ("train", "test_a", "test_b"):
        path = dataset_dir / f"{name}.csv"
        raw = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        ds = load_csv(path)
        assert ds.level == "pack" and ds.time_s[0] == pytest.approx(0.1)
        for k, c in enumerate(COLUMNS):
            got = getattr(ds, c) if c in REQUIRED_COLUMNS else ds.extra[c]
            assert got.dtype == np.float64
            np.testing.assert_array_equal(got, raw[:, k])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda r: _set(r, 10, 0, r[9][0]),
            r"time does not increase at data row 11 \(1 s -> 1 s\)$",
        ),
        (
            lambda r: _set(r, 10, 0, "0.05"),
            r"time does not increase at data row 11 \(1 s -> 0\.05 s\)$",
        ),
        (
            lambda r: [*r[:20], *([f"{float(x[0]) + 5:.1f}", *x[1:]] for x in r[20:])],
            r"a gap of 5\.1 s before data row 21 \(more than 10 x the median step of 0\.1 s\)",
        ),
        (
            lambda r: _set(r, 4, 5, "1.5"),
            r"reference soc 1\.5 at data row 5 is outside 0\.\.1 by more than 0\.01$",
        ),
        (
            lambda r: _set(r, 4, 5, "-0.3"),
            r"reference soc -0\.3 at data row 5 is outside 0\.\.1 by more than 0\.01$",
        ),
        (lambda r: _set(r, 7, 1, "nan"), r"non-finite current_A in data row 8: nan$"),
        (lambda r: _set(r, 7, 2, "inf"), r"non-finite current_true_A in data row 8: inf$"),
        (lambda r: _set(r, 7, 3, "-inf"), r"non-finite voltage_V in data row 8: -inf$"),
        (lambda r: _set(r, 7, 3, "abc"), r"voltage_V in data row 8 is not a number: 'abc'$"),
        (lambda r: _set(r, 7, 3, ""), r"voltage_V in data row 8 is empty$"),
        (lambda r: _set(r, 7, 6, "fast"), r"speed_mps in data row 8 is not a number: 'fast'$"),
        (
            lambda r: _set(r, 7, 7, "0,1"),
            r"data row 8 has 9 field\(s\), the header has 8: '0\.8,5\.5",
        ),
        (lambda r: [*r[:3], r[3][:5], *r[4:]], r"data row 4 has 5 field\(s\), the header has 8"),
    ],
)
def test_a_bad_dataset_csv_gets_the_checks_of_measured_files(tmp_path, change, message):
    path = _write(tmp_path, DS_HEADER, change(_ds_rows()))
    assert re.search(message, _load_error(path))


def test_a_dataset_soc_a_hair_outside_0_1_is_clipped(tmp_path):
    rows = _set(_set(_ds_rows(), 0, 5, "1.004"), 29, 5, "-0.01")
    ds = load_csv(_write(tmp_path, DS_HEADER, rows))
    assert ds.soc[0] == 1.0 and ds.soc[-1] == 0.0
    assert np.array_equal(ds.soc[1:-1], [float(r[5]) for r in rows[1:-1]])
    assert ds.time_s[0] == pytest.approx(0.1)  # a dataset's time is kept as written


def test_a_dataset_csv_extra_column_may_be_nan(tmp_path):
    ds = load_csv(_write(tmp_path, DS_HEADER, _set(_ds_rows(), 3, 6, "nan")))
    assert np.isnan(ds.extra["speed_mps"][3]) and ds.n == 30


@pytest.mark.parametrize(
    ("header", "change", "message"),
    [
        (
            GEN_HEADER,
            lambda r: _set(r, 4, 0, "3.0"),
            r"time does not increase at data row 5 \(3 s -> 3 s\)$",
        ),
        (
            GEN_HEADER.replace("[s]", "[ms]"),
            lambda r: [[str(float(x[0]) * 1000), *x[1:]] for x in _set(r, 4, 0, "2.5")],
            r"time does not increase at data row 5 \(3000 ms -> 2500 ms\)$",
        ),
        (
            GEN_HEADER.replace("[s]", "[ms]"),
            lambda r: [
                [f"{float(x[0]) * 1000 + (20000 if k >= 9 else 0):g}", *x[1:]]
                for k, x in enumerate(r)
            ],
            r"a gap of 21000 ms before data row 10 \(more than 10 x the median step of 1000 ms\)",
        ),
        (
            GEN_HEADER,
            lambda r: _set(r, 0, 4, "1.015"),
            r"reference soc \[-\] 1\.015 at data row 1 is outside 0\.\.1 by more than 0\.01$",
        ),
        (
            GEN_HEADER.replace("[-]", "[%]"),
            lambda r: [[*x[:4], f"{float(x[4]) * 100:g}"] for x in _set(r, 0, 4, "1.015")],
            r"reference soc \[%\] 101\.5 at data row 1 is outside 0\.\.100 by more than 1$",
        ),
        (GEN_HEADER, lambda r: _set(r, 5, 2, "abc"), r"voltage \[V\] in data row 6 is not a num"),
        (GEN_HEADER, lambda r: _set(r, 5, 2, " "), r"voltage \[V\] in data row 6 is empty$"),
        (GEN_HEADER, lambda r: _set(r, 5, 2, "nan"), r"non-finite voltage \[V\] in data row 6"),
        (
            GEN_HEADER,
            lambda r: _set(r, 0, 3, "-999"),
            r"temperature \[degC\] at data row 1 is -999 °C: below absolute zero",
        ),
        (
            GEN_HEADER.replace("[degC]", "[K]"),
            lambda r: _set([[*x[:3], "298.15", x[4]] for x in r], 2, 3, "-1"),
            r"temperature \[K\] at data row 3 is -274\.15 °C: below absolute zero",
        ),
        (
            GEN_HEADER,
            lambda r: _set(r, 2, 2, "-0.5"),
            r"voltage \[V\] at data row 3 is -0\.5 V: outside 0\.\.1000 V$",
        ),
        (
            GEN_HEADER,
            lambda r: [*r[:6], r[6][:3], *r[7:]],
            r"data row 7 has 3 field\(s\), the header has 5: '6\.0,1\.5,4\.1'$",
        ),
    ],
)
def test_bad_generic_files_name_row_and_value_in_the_files_unit(tmp_path, header, change, message):
    path = _write(tmp_path, header, change(_gen_rows()))
    assert re.search(message, _load_error(path))


def test_a_text_column_the_reader_ignores_may_hold_anything(tmp_path):
    rows = [[*r, "note, with a comma" if k == 3 else "x"] for k, r in enumerate(_gen_rows())]
    rows[3][-1] = '"note, with a comma"'
    ds = load_csv(_write(tmp_path, GEN_HEADER + ",note", rows))
    assert ds.n == 30 and np.allclose(ds.voltage_V, 4.1)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (DS_HEADER + "\n", r"no data rows \(a header only\): soc-hil needs at least 2 rows"),
        (GEN_HEADER + "\n\n\n", r"no data rows \(a header only\)"),
        (DS_HEADER + "\n0.1,5,5,50,25,0.5,0,0\n", r"only 1 data row: soc-hil needs at least 2"),
        (GEN_HEADER + "\n0,1,4,25,0.5\n", r"only 1 data row"),
        ("", r"no header row"),
        (GEN_HEADER.replace(",", ";") + "\n0;1;4;25;0.5\n", r"separated by semicolons"),
    ],
)
def test_too_short_or_empty_files_are_one_line_errors(tmp_path, content, message):
    path = tmp_path / "short.csv"
    path.write_text(content)
    assert re.search(message, _load_error(path))


def test_binary_files_and_paths_that_are_no_regular_file(tmp_path):
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"time_s,current_A\n\x84\xff\xfe\x00\x01")
    assert "not a UTF-8 text file (byte 0x84 at offset 17)" in _load_error(binary)
    nul = tmp_path / "z.csv"
    nul.write_bytes(b"\x00" * 64)
    assert "not a text file (it holds NUL bytes)" in _load_error(nul)
    folder = tmp_path / "d.csv"
    folder.mkdir()
    assert _load_error(folder) == f"{folder} is a folder, not a data file"
    dev_null = Path("/dev/null")
    if dev_null.exists():
        assert f"{dev_null} is not a regular file" in _load_error(dev_null)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_csv(tmp_path / "missing.csv")


def test_quoted_header_names_bom_crlf_and_blank_lines_read_alike(tmp_path):
    rows = _gen_rows()
    plain = load_csv(_write(tmp_path, GEN_HEADER, rows, "plain.csv"))
    quoted_header = ",".join(f'"{h}"' for h in GEN_HEADER.split(","))
    quoted = _write(tmp_path, quoted_header, rows, "quoted.csv")
    other = tmp_path / "other.csv"
    lines = [quoted_header.replace(",", ", "), *(",".join(f'"{c}"' for c in r) for r in rows)]
    other.write_bytes(
        ("\ufeff" + "\r\n".join(lines[:10] + ["", "  "] + lines[10:]) + "\r\n\r\n").encode()
    )
    for p in (quoted, other):
        ds = load_csv(p)
        for c in REQUIRED_COLUMNS:
            np.testing.assert_array_equal(getattr(ds, c), getattr(plain, c))
    ds_header = ",".join(f'"{c}"' for c in COLUMNS)
    ds = load_csv(_write(tmp_path, ds_header, _ds_rows(), "ds_quoted.csv"))
    assert ds.n == 30 and ds.level == "pack"
    # a blank line is skipped, so rows are numbered without it
    bad = _ds_rows()
    bad[10][0] = bad[9][0]
    p = tmp_path / "blank.csv"
    p.write_text(
        "\n".join([DS_HEADER, *(",".join(r) for r in bad[:5]), "", *(",".join(r) for r in bad[5:])])
        + "\n"
    )
    with pytest.raises(ValueError, match="at data row 11 "):
        load_csv(p)


def test_write_csv_round_trips(tmp_path):
    rows = np.array([[float(c) for c in r] for r in _ds_rows()])
    cols = {c: rows[:, k] for k, c in enumerate(COLUMNS)}
    cols["mode"] = cols["mode"].astype(np.int64)
    ds = load_csv(write_csv(tmp_path / "w.csv", cols))
    np.testing.assert_array_equal(ds.soc, cols["soc"])
    np.testing.assert_array_equal(ds.extra["mode"], 0.0)


def test_the_cli_prints_a_reader_error_as_one_line(tmp_path, capsys):
    path = _write(tmp_path, DS_HEADER, _set(_ds_rows(), 10, 0, "1.0"))
    assert main(["evaluate", "--model", "coulomb", "--data", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("time does not increase at data row 11 (1 s -> 1 s)")
    assert "\n" not in err and "Traceback" not in err


def test_a_current_of_the_wrong_sign_is_told_by_the_reference(tmp_path):
    rows = [[f"{k:.1f}", "-1.5", "4.1", "25.0", f"{0.9 - k * 0.004:.6f}"] for k in range(30)]
    path = _write(tmp_path, GEN_HEADER, rows)  # soc falls 0.12 while the current "charges"
    msg = _load_error(path)
    assert "the current's sign is the other way round" in msg
    assert "--current-sign discharge-negative" in msg
    ds = load_csv(path, current_sign="discharge-negative")
    assert ds.current_A[0] == 1.5
    flat = [[*r[:4], "0.9"] for r in rows]  # a reference that does not move is not judged
    assert load_csv(_write(tmp_path, GEN_HEADER, flat, "flat.csv")).current_A[0] == -1.5


def test_lg_files_count_time_from_their_first_row_and_want_their_soc(tmp_path):
    excerpt = Path(__file__).parent / "data" / "lg_hg2_551_US06_excerpt.csv"
    lines = excerpt.read_text().splitlines()
    head = lines[0].split(",")
    k = head.index("Time [s]")
    shifted = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[k] = repr(float(cells[k]) + 1.5e9)  # a logger's epoch time
        shifted.append(",".join(cells))
    p = tmp_path / "late.csv"
    p.write_text("\n".join(shifted) + "\n")
    a, b = load_csv(excerpt), load_csv(p)
    assert b.time_s[0] == 0.0 and np.allclose(b.time_s, a.time_s - a.time_s[0], atol=1e-6)
    nosoc = tmp_path / "nosoc.csv"
    j = head.index("SOC [-]")
    nosoc.write_text(
        "\n".join(",".join(c for i, c in enumerate(ln.split(",")) if i != j) for ln in lines)
    )
    assert "an LG HG2 file without its reference column 'SOC [-]'" in _load_error(nosoc)
