"""report.md and figures from a synthetic run folder (summary.json + .rrd files only)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from nodes.cli import main
from nodes.evaluator.recorder import RunRecorder, rrd_path
from nodes.evaluator.report import PAPER_TABLE5, norm_dataset, norm_layout, write_report
from nodes.evaluator.view import newest_run, resolve_run
from nodes.metrics import soc_metrics

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _record(run_dir: Path, layout: str, dataset: str, seed: int, n: int = 600) -> dict:
    rng = np.random.default_rng(seed)
    seq = np.arange(n)
    t = seq * 0.1
    ref = np.linspace(0.7, 0.6, n)
    sim = ref + rng.normal(0, 0.004, n)
    hil = sim.copy()
    with RunRecorder(rrd_path(run_dir, layout, dataset), layout=layout, dataset=dataset) as rec:
        for lo in range(0, n, 200):
            sl = slice(lo, lo + 200)
            rec.log_batch(
                seq=seq[sl],
                time_s=t[sl],
                soc_ref=ref[sl],
                current_A=rng.normal(0, 30, 200),
                voltage_V=rng.normal(50, 1, 200),
                temperature_C=np.full(200, 25.0),
                soc_hil=hil[sl],
                latency_ms=rng.uniform(0.05, 0.2, 200),
            )
        rec.log_sim(seq=seq, time_s=t, soc_sim=sim)
    return soc_metrics(ref, sim)


def _entry(layout, dataset, mode, m, **extra):
    return {"layout": layout, "dataset": dataset, "mode": mode, "transport": "zenoh", **m, **extra}


@pytest.fixture()
def run_dir(tmp_path: Path) -> Path:
    run = tmp_path / "recordings" / "20261214-031500"
    runs = []
    for i, (layout, dataset) in enumerate([("layout1", "test_a"), ("layout2", "test_b")]):
        m = _record(run, layout, dataset, seed=i)
        runs.append(_entry(layout, dataset, "sim", m))
        if layout == "layout1":  # layout2's HIL entry missing: taken from the recording
            runs.append(
                _entry(
                    layout,
                    dataset,
                    "hil",
                    m,
                    received=600,
                    lost=0,
                    duplicates=2,
                    late=3,
                    latency_ms={"p50": 0.081, "p99": 0.23, "max": 1.7},
                    identical_to_sim=True,
                    model="layout1:3f2a9c1e",
                    compute_us_p50=5.2,
                )
            )
    summary = {
        "run": run.name,
        "git_commit": "0123abcd",
        "pace": "lockstep",
        "models": {"layout1": "layout1:3f2a9c1e", "layout2": "layout2:77aa01b2"},
        "transport": "zenoh",
        "datasets": {"test_a": "data/test_a.csv"},
        "plant": [
            {
                "layout": "layout1",
                "dataset": "test_a",
                "pace": "lockstep",
                "sent": 600,
                "resent": 1,
                "answered": 600,
                "wall_s": 0.5,
                "samples_per_s": 1200.4,
                "rtt_us": {"p50": 336.3, "p99": 2469.7},
            },
        ],
        "runs": runs,
    }
    (run / "summary.json").write_text(json.dumps(summary))
    return run


@pytest.mark.timeout(120)
def test_report_from_summary_and_recordings(run_dir: Path) -> None:
    out = write_report(run_dir)
    assert out == run_dir / "report.md"
    text = out.read_text()
    assert "`0123abcd`" in text and "lockstep" in text and "zenoh" in text
    assert "layout1:3f2a9c1e" in text
    assert "Artifact ids answering the HIL runs: `layout1:3f2a9c1e`" in text
    assert "| dataset test A | `data/test_a.csv` |" in text
    plant = next(
        line for line in text.splitlines() if line.startswith("| layout 1 | test A | lockstep")
    )
    assert "| 600 | 1 | 600 | 0.5 | 1,200 | 336 | 2,470 |" in plant
    # Table 5 row of layout 1 / test A: our MAPE for sim and HIL, the paper's beside.
    row = next(line for line in text.splitlines() if line.startswith("| layout 1 | test A"))
    summary = json.loads((run_dir / "summary.json").read_text())
    mape = summary["runs"][0]["mape"]
    assert row.count(f"{100 * mape:.2f} %") == 2
    assert f"{100 * PAPER_TABLE5[('layout1', 'test_a')]['mape']:.2f} %" in row
    assert row.rstrip().endswith("| yes |")
    # Link counts of layout 1 HIL.
    link = [line for line in text.splitlines() if line.startswith("| layout 1 | test A | zenoh")]
    assert link and "| 2 | 3 |" in link[0] and "0.081" in link[0]
    # layout 2 HIL metrics came from the recording (HIL == sim there).
    row2 = next(line for line in text.splitlines() if line.startswith("| layout 2 | test B"))
    mape2 = summary["runs"][2]["mape"]
    assert row2.count(f"{100 * mape2:.2f} %") == 2
    assert "computed from the recordings" in text
    for stem in ("layout1_test_a", "layout2_test_b"):
        for kind in ("soc", "signals"):
            png = run_dir / f"fig_{kind}_{stem}.png"
            assert png.read_bytes()[:8] == PNG_MAGIC
            assert png.stat().st_size > 10_000
            assert f"]({png.name})" in text


@pytest.mark.timeout(120)
def test_report_tolerates_a_minimal_summary(tmp_path: Path) -> None:
    run = tmp_path / "r"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"runs": [{"layout": "layout2", "mode": "hil"}]}))
    text = write_report(run).read_text()
    assert "n/a" in text
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="nothing to report"):
        write_report(empty)


@pytest.mark.timeout(120)
def test_report_and_view_commands(run_dir: Path, capsys) -> None:
    root = run_dir.parent
    older = root / "older"
    older.mkdir()
    (older / "summary.json").write_text('{"runs": []}')
    past = time.time() - 3600
    os.utime(older / "summary.json", (past, past))
    assert newest_run(root) == run_dir
    assert resolve_run(run_dir.name, root) == run_dir
    with pytest.raises(FileNotFoundError, match="nope"):
        resolve_run("nope", root)

    assert main(["report", "--recordings", str(root)]) == 0
    assert capsys.readouterr().out.strip() == str(run_dir / "report.md")
    assert main(["view", "--print", "--recordings", str(root)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[:2] == [str(run_dir / "layout1_test_a.rrd"), str(run_dir / "layout2_test_b.rrd")]
    assert out[2].startswith("rerun ") and out[2].endswith("layout2_test_b.rrd")
    assert main(["view", "--print", str(older)]) == 2  # no .rrd files: one-line error


def test_names_are_normalised() -> None:
    assert norm_layout("Layout 1") == norm_layout("layout_1") == norm_layout(1) == "layout1"
    assert norm_layout("layout2:3f2a9c1e") == "layout2"
    assert norm_dataset("test A") == norm_dataset("A") == norm_dataset("test_a") == "test_a"


def test_readme_results_block_is_generated_from_the_committed_run():
    from nodes.evaluator.report import README_BEGIN, README_END, readme_block
    from nodes.evaluator.summary import load_summary

    root = Path(__file__).resolve().parents[1]
    text = (root / "README.md").read_text(encoding="utf-8")
    block = text[text.index(README_BEGIN) : text.index(README_END) + len(README_END)]
    info, rows = load_summary(root / "docs" / "results")
    assert len(rows) == 8
    assert block == readme_block(root / "docs" / "results", rows, info)
    assert "/tmp" not in block and "/work" not in block and "/home" not in block


def test_update_readme_replaces_only_the_block(run_dir: Path, tmp_path: Path) -> None:
    from nodes.evaluator.report import README_END, update_readme

    readme = tmp_path / "README.md"
    readme.write_text(
        f"# x\n\nbefore\n<!-- results:begin (old) -->\nold table\n{README_END}\nafter\n"
    )
    update_readme(readme, run_dir)
    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n<!-- results:begin (generated by")
    assert text.endswith(f"{README_END}\nafter\n") and "old table" not in text
    assert "layout1  test_a" in text and "0123abcd" in text
    assert main(["report", str(run_dir), "--update-readme", str(tmp_path / "none.md")]) == 2
    (tmp_path / "plain.md").write_text("no block here\n")
    with pytest.raises(ValueError, match="no generated block"):
        update_readme(tmp_path / "plain.md", run_dir)


@pytest.mark.timeout(120)
def test_report_of_repeated_runs_and_odd_names(tmp_path: Path, monkeypatch) -> None:
    """A pair run twice: the tables show the last, a note counts the earlier, every recording
    is listed; figure links survive spaces and parentheses; paths do not depend on the
    folder the report was made from."""
    run = tmp_path / "my run"
    m1 = _record(run, "layout2", "us06 (300)", seed=1)
    (run / "layout2_us06 (300).rrd").rename(run / "layout2_us06 (300)-2.rrd")
    m2 = _record(run, "layout2", "us06 (300)", seed=2)
    runs = [
        _entry("layout2", "us06 (300)", "sim", m1),
        _entry("layout2", "us06 (300)", "hil", m1, run_id="first"),
        _entry("layout2", "us06 (300)", "sim", m2),
        _entry("layout2", "us06 (300)", "hil", m2, run_id="second"),
    ]
    (run / "summary.json").write_text(json.dumps({"runs": runs}))
    monkeypatch.chdir(run)
    text = write_report(Path(".")).read_text()
    assert text.startswith("# soc-hil run `my run`")
    assert "1 earlier run(s)" in text
    assert "- `layout2_us06 (300).rrd`" in text and "- `layout2_us06 (300)-2.rrd`" in text
    row = next(line for line in text.splitlines() if line.startswith("| layout 2 |"))
    assert f"{100 * m2['mape']:.2f} %" in row
    assert "](<fig_soc_layout2_" in text and "(300).png>)" in text
    assert f"soc-hil view '{run}'" in text
