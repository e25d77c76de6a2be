"""The validation records used to choose a training method (never the test sets)."""

import json

import numpy as np
import pytest

from nodes.dataset import load_csv
from training.validation import VALIDATION_PROFILES, main


@pytest.mark.timeout(120)
def test_validation_records_and_scores(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--model", "coulomb", "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)["coulomb"]
    assert set(scores) == set(VALIDATION_PROFILES)
    assert all(0.0 < v < 1e-4 for v in scores.values())
    for name, profile in VALIDATION_PROFILES.items():
        ds = load_csv(tmp_path / f"{name}.csv")
        cycles = {seg.cycle for seg in profile.segments}
        assert not any(c.startswith("wltc") for c in cycles)
        if name == "val_cd":
            assert ds.soc[0] - ds.soc[-1] > 0.3
        else:
            target = profile.segments[0].soc_target
            assert np.all(np.abs(ds.soc - target) < 0.05)
    before = (tmp_path / "val_cs.csv").stat().st_mtime_ns
    assert main(["--out", str(tmp_path)]) == 0  # existing records are kept
    assert (tmp_path / "val_cs.csv").stat().st_mtime_ns == before
    assert main(["--out", str(tmp_path), "--model", "nope.json"]) == 2
    assert "not found" in capsys.readouterr().err
