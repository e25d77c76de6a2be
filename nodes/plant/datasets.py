"""The paper's training and test datasets: 10 Hz, 25 degC ambient, 48 V mild-hybrid driving.

* ``train``  -- 7532 s (75,320 samples) of US EPA cycles (UDDS, HWFET, US06), alternating
  charge-depleting and charge-sustaining driving at several SOC levels.
* ``test_a`` -- charge-depleting WLTC class 3a (not in the training set), SOC falls >= 0.3.
* ``test_b`` -- charge-sustaining WLTC class 3b (not in the training set), SOC within +-0.1.

Row k is the state at ``time_s = (k + 1) * 0.1``, after the current of row k flowed for 0.1 s
from the state of row k - 1 (row -1 = ``initial_soc`` at t = 0). ``current_true_A`` is the
pack current (rounded to 1 uA so that the file reproduces the coulomb count), ``current_A`` is
the current-sensor reading (see ``nodes.plant.sensor``), ``soc`` the reference.
The seed sets the current-sensor realisation of each dataset; the driving is fixed.
"""

from __future__ import annotations

import json
import logging
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nodes.dataset import write_csv
from nodes.plant.cycles import load_cycle, resample
from nodes.plant.pack import PackModel, PackParams, default_pack_params
from nodes.plant.sensor import CurrentSensorParams, measure_current
from nodes.plant.vehicle import EnergyManagement, VehicleParams, wheel_power_W

log = logging.getLogger(__name__)

DATASET_NAMES = ("train", "test_a", "test_b")
SAMPLE_PERIOD_S = 0.1
AMBIENT_C = 25.0


@dataclass(frozen=True)
class Segment:
    """One drive cycle driven in one energy-management mode (``soc_target`` for ``"cs"``)."""

    cycle: str
    mode: str
    soc_target: float = 0.0


@dataclass(frozen=True)
class Profile:
    name: str
    initial_soc: float
    segments: tuple[Segment, ...]
    duration_s: float | None = None  # truncate to exactly this long (None: the cycles' length)
    description: str = ""


PROFILES: dict[str, Profile] = {
    "train": Profile(
        "train",
        0.85,
        (
            Segment("udds", "cd"),
            Segment("us06", "cs", 0.65),
            Segment("hwfet", "cd"),
            Segment("udds", "cs", 0.80),
            Segment("us06", "cd"),
            Segment("hwfet", "cs", 0.50),
            Segment("udds", "cd"),
            Segment("hwfet", "cs", 0.35),
        ),
        duration_s=7532.0,
        description="US EPA cycles, CD and CS at several SOC levels",
    ),
    "test_a": Profile(
        "test_a", 0.80, (Segment("wltc_3a", "cd"),), description="WLTC class 3a, charge-depleting"
    ),
    "test_b": Profile(
        "test_b",
        0.60,
        (Segment("wltc_3b", "cs", 0.60),),
        description="WLTC class 3b, charge-sustaining at SOC 0.60",
    ),
}


def _profile_inputs(profile: Profile, dt_s: float):
    speed, accel, grade, modes, targets = [], [], [], [], []
    for seg in profile.segments:
        if seg.mode not in ("cd", "cs"):
            raise ValueError(f"unknown energy-management mode {seg.mode!r} in {profile.name}")
        v, a, g = resample(load_cycle(seg.cycle), dt_s)
        speed.append(v)
        accel.append(a)
        grade.append(g)
        modes.append(np.full(v.size, 1 if seg.mode == "cs" else 0, np.int8))
        targets.append(np.full(v.size, seg.soc_target))
    arrays = [np.concatenate(x) for x in (speed, accel, grade, modes, targets)]
    if profile.duration_s is not None:
        n = int(round(profile.duration_s / dt_s))
        if arrays[0].size < n:
            raise ValueError(
                f"profile {profile.name}: cycles last {arrays[0].size * dt_s} s, "
                f"shorter than duration_s={profile.duration_s}"
            )
        arrays = [x[:n] for x in arrays]
    return arrays


def simulate_profile(
    profile: Profile,
    seed: int = 0,
    *,
    pack_params: PackParams | None = None,
    vehicle: VehicleParams | None = None,
    sensor: CurrentSensorParams | None = None,
    dt_s: float = SAMPLE_PERIOD_S,
    progress: Callable[[int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Drive ``profile`` with the vehicle + energy management in closed loop with the pack.

    Returns the dataset columns (``nodes.dataset.COLUMNS``) and ``flags`` as arrays of shape (n,).
    """
    params = pack_params or default_pack_params()
    ems = EnergyManagement(vehicle)
    speed, accel, grade, mode, target = _profile_inputs(profile, dt_s)
    wheel = wheel_power_W(ems.params, speed, accel, grade)
    pack = PackModel(params, profile.initial_soc, AMBIENT_C, AMBIENT_C)
    n = speed.size
    cur = np.empty(n)
    out = np.empty((n, 4))
    flags = np.empty(n, np.int64)
    voltage = pack.open_circuit_voltage_V
    margin = ems.params.bms_margin_V
    modes = ("cd", "cs")
    wheel_l, speed_l, mode_l, target_l = (
        wheel.tolist(),
        speed.tolist(),
        mode.tolist(),
        target.tolist(),
    )
    chunk = 2000
    for k in range(n):
        pm = ems.em_power_W(modes[mode_l[k]], wheel_l[k], speed_l[k], pack.soc, target_l[k])
        i = ems.current_A(ems.battery_power_W(pm), voltage, pack.current_limits_A(dt_s, margin))
        i = round(i, 6)
        s = pack.step(i, dt_s)
        voltage = s.voltage_V
        cur[k] = i
        out[k] = (s.voltage_V, s.temperature_C, s.soc, s.v_rc_V)
        flags[k] = s.flags
        if progress is not None and (k + 1) % chunk == 0:
            progress(chunk)
    if progress is not None and n % chunk:
        progress(n % chunk)
    time_s = dt_s * np.arange(1, n + 1)
    rng = np.random.default_rng(
        [seed, DATASET_NAMES.index(profile.name)] if profile.name in DATASET_NAMES else seed
    )
    return {
        "time_s": time_s,
        "current_A": measure_current(cur, time_s, rng, sensor),
        "current_true_A": cur,
        "voltage_V": out[:, 0],
        "temperature_C": out[:, 1],
        "soc": out[:, 2],
        "speed_mps": speed,
        "mode": mode.astype(np.int64),
        "flags": flags,
    }


def generate(out_dir: Path, seed: int = 0, progress: bool = True) -> dict[str, Path]:
    """Write ``train.csv``, ``test_a.csv``, ``test_b.csv`` and ``datasets.json`` to out_dir."""
    from tqdm import tqdm

    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    params = default_pack_params()
    sizes = {
        name: _profile_inputs(PROFILES[name], SAMPLE_PERIOD_S)[0].size for name in DATASET_NAMES
    }
    seed = int(seed)
    paths: dict[str, Path] = {}
    meta = {
        "seed": seed,
        "sample_period_s": SAMPLE_PERIOD_S,
        "ambient_C": AMBIENT_C,
        # what the plant counts charge with: the pack's capacity at the ambient temperature
        "capacity_Ah": params.capacity_at(AMBIENT_C),
        "datasets": {},
    }
    with tqdm(
        total=sum(sizes.values()),
        unit="sample",
        unit_scale=True,
        desc="datasets",
        disable=None if progress else True,
    ) as bar:
        for name in DATASET_NAMES:
            prof = PROFILES[name]
            cols = simulate_profile(prof, seed, pack_params=params, progress=bar.update)
            bad = np.flatnonzero(cols["flags"])
            if bad.size:
                raise ValueError(
                    f"dataset {name}: pack out of range at sample {bad[0]} "
                    f"(flags={cols['flags'][bad[0]]})"
                )
            paths[name] = write_csv(out_dir / f"{name}.csv", cols)
            meta["datasets"][name] = {
                "file": paths[name].name,
                "samples": int(cols["time_s"].size),
                "initial_soc": prof.initial_soc,
                "description": prof.description,
                "segments": [[s.cycle, s.mode, s.soc_target] for s in prof.segments],
                "soc_range": [float(cols["soc"].min()), float(cols["soc"].max())],
                "voltage_range_V": [float(cols["voltage_V"].min()), float(cols["voltage_V"].max())],
                "current_true_range_A": [
                    float(cols["current_true_A"].min()),
                    float(cols["current_true_A"].max()),
                ],
                "temperature_range_C": [
                    float(cols["temperature_C"].min()),
                    float(cols["temperature_C"].max()),
                ],
            }
            log.info("wrote %s (%d samples)", paths[name], cols["time_s"].size)
    (out_dir / "datasets.json").write_text(json.dumps(meta, indent=1) + "\n")
    return paths
