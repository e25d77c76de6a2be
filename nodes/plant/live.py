"""A run simulated on demand over one drive cycle, for the plant peer's ``--cycle`` source."""

from __future__ import annotations

from nodes.dataset import REQUIRED_COLUMNS, Dataset
from nodes.plant.cycles import CYCLE_NAMES
from nodes.plant.datasets import Profile, Segment, simulate_profile
from nodes.plant.vehicle import MODES

#: true initial SOC by strategy when none is given: the datasets' starting points
DEFAULT_SOC0 = {"cd": 0.80, "cs": 0.60}


def run_from_cycle(
    cycle: str,
    strategy: str = "cs",
    *,
    soc0: float | None = None,
    seed: int = 0,
    limit: int | None = None,
) -> Dataset:
    """Simulate ``cycle`` (10 Hz, 25 degC) in ``strategy`` ("cd" | "cs") as a run.

    A charge-sustaining run holds SOC near ``soc0``. ``limit`` keeps the first samples.
    """
    if cycle not in CYCLE_NAMES:
        raise ValueError(f"unknown drive cycle {cycle!r}; known: {', '.join(CYCLE_NAMES)}")
    if strategy not in MODES:
        raise ValueError(f"unknown strategy {strategy!r}; known: {', '.join(MODES)}")
    soc0 = DEFAULT_SOC0[strategy] if soc0 is None else float(soc0)
    if not 0.0 <= soc0 <= 1.0:
        raise ValueError(f"soc0={soc0!r} is outside 0..1")
    if limit is not None and limit < 1:
        raise ValueError(f"limit={limit!r} must be >= 1")
    profile = Profile(f"{cycle}_{strategy}", soc0, (Segment(cycle, strategy, soc0),))
    cols = simulate_profile(profile, seed)
    return Dataset(
        profile.name,
        *(cols[c] for c in REQUIRED_COLUMNS),
        extra={"speed_mps": cols["speed_mps"], "mode": cols["mode"]},
    ).head(limit)
