"""Packaging: a wheel with everything in it, run from an empty folder without torch or
matplotlib, and the estimator and the offline evaluation on a host that has no torch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from nodes.dataset import load_csv
from nodes.plant.peer import publish_run
from nodes.runtime import Pace
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parents[1]

#: imported at start-up by every Python process that has this folder on its path
BLOCKER = """
import importlib.abc, sys

class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"torch", "matplotlib"}:
            raise ImportError(f"{name} is not installed on this host (blocked by the test)")
        return None

sys.meta_path.insert(0, _Block())
"""


@pytest.fixture
def no_torch_env(tmp_path) -> dict:
    """Environment whose Python processes cannot import torch or matplotlib."""
    blk = tmp_path / "blocker"
    blk.mkdir()
    (blk / "sitecustomize.py").write_text(BLOCKER)
    path = os.pathsep.join([str(blk), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return {**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "build",
            "--wheel",
            "--no-isolation",
            "--outdir",
            str(out),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (whl,) = out.glob("soc_hil-*.whl")
    return whl


@pytest.mark.timeout(300)
def test_wheel_holds_every_package_model_and_table(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in (
        "nodes/estimator/models/layout1.json",
        "nodes/estimator/models/layout2.json",
        "nodes/estimator/models/lg_hg2_layout1.json",
        "nodes/estimator/models/lg_hg2_layout2.json",
        "nodes/estimator/models/ekf_cell.json",
        "nodes/estimator/c/main.c",
        "nodes/estimator/c/wire.c",
        "nodes/estimator/c/wire.h",
        "nodes/plant/data/cell_model.json",
        "nodes/plant/data/udds.csv",
        "nodes/plant/data/wltc_3b.csv",
        "codec/messages.py",
        "nodes/cli.py",
        "training/train.py",
        "training/identify_ekf.py",
    ):
        assert f in names, f
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheel).read(meta).decode()
    requires = [
        ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("Requires-Dist:")
    ]
    core = [r for r in requires if "extra ==" not in r]
    assert not any(r.startswith(("torch", "matplotlib")) for r in core), core
    assert any(r.startswith("torch") and 'extra == "train"' in r for r in requires)
    assert any(r.startswith("matplotlib") and 'extra == "report"' in r for r in requires)
    assert any(r.startswith("asammdf") and 'extra == "report"' in r for r in requires)
    entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "soc-hil = nodes.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()


@pytest.mark.timeout(300)
def test_demo_from_an_empty_folder_with_the_wheel_and_no_torch(wheel, tmp_path, no_torch_env):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)  # a pure-Python wheel installs by unpacking
    work = tmp_path / "empty"
    work.mkdir()
    env = {**no_torch_env, "PYTHONPATH": os.pathsep.join([str(site), no_torch_env["PYTHONPATH"]])}
    where = subprocess.run(
        [sys.executable, "-c", "import nodes; print(nodes.__file__)"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert where.stdout.startswith(str(site)), where.stdout  # the wheel, not the checkout
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "nodes.cli",
            "demo",
            "--layouts",
            "layout2",
            "--datasets",
            "test_b",
            "--limit",
            "300",
        ],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (work / "data" / "test_b.csv").is_file()  # datasets default to ./data
    (run,) = (work / "recordings").iterdir()  # runs default to ./recordings
    rows = json.loads((run / "summary.json").read_text())["runs"]
    hil = next(r for r in rows if r["mode"] == "hil")
    assert hil["received"] == 300 and hil["identical_to_sim"] is True
    assert (run / "layout2_test_b.rrd").is_file()
    report = (run / "report.md").read_text()
    assert "Figures need matplotlib" in report and not list(run.glob("*.png"))


@pytest.mark.timeout(120)
def test_evaluate_runs_without_torch(dataset_dir, no_torch_env):
    for spec in ("layout1", "layout2", "ekf", "coulomb"):
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "nodes.cli",
                "evaluate",
                "--model",
                spec,
                "--data",
                str(dataset_dir / "test_b.csv"),
                "--json",
            ],
            env=no_torch_env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert 0.0 < json.loads(proc.stdout)["mape"] < 0.02
    blocked = subprocess.run(
        [sys.executable, "-c", "import torch"], env=no_torch_env, capture_output=True, text=True
    )
    assert blocked.returncode != 0 and "blocked by the test" in blocked.stderr


@pytest.mark.timeout(120)
def test_estimator_peer_serves_a_run_without_torch(
    dataset_dir, no_torch_env, udp_base, udp_transports, tmp_path
):
    ready = tmp_path / "est.ready"
    est = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nodes.cli",
            "estimator",
            "--model",
            "layout2",
            "--runs",
            "1",
            "--transport",
            "udp",
            "--udp-port-base",
            str(udp_base),
            "--ready-file",
            str(ready),
        ],
        env=no_torch_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_until(lambda: ready.exists() or est.poll() is not None, 30)
        assert est.poll() is None, est.stderr.read()
        plant = udp_transports("plant")  # the evaluator ports have no listener: fine
        run = load_csv(dataset_dir / "test_b.csv").head(500)
        stats = publish_run(
            plant,
            run,
            pace=Pace.parse("lockstep"),
            wait_s=10,
            progress=False,
            expect_evaluator=False,
        )
        assert stats["answered"] == run.n and stats["lost"] == 0
        assert est.wait(30) == 0
    finally:
        if est.poll() is None:
            est.kill()
        est.wait(10)
