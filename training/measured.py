"""NARX estimators for a measured cell: trained on measured drive cycles (cell level).

The structured method of :mod:`training.train` (a coulomb-count neuron plus a voltage-based SOC
``s`` pulling with ``loop_tau_s``), on several measured files at once:

* the current enters dt-weighted (``nodes.estimator.narx``): the files' steps are irregular
  (0.5–1.1 s around a 1 s median) and the coulomb neuron must count the charge that flowed;
* ``s`` is fitted to the measured files together with ``synthetic`` records: the files' own
  currents, scaled by a random gain (0.7–1.5), replayed through the identified cell model
  (``nodes.plant``, fitted on the same training files) from a random ambient temperature
  (0–35 °C) and from full charge or a random SOC. The measured files cover two temperatures and
  one path each from full to empty; the replays show ``s`` the same current patterns at other
  temperatures, amplitudes and states of charge;
* the loop-filtered fit runs its epoch budget (what generalises is chosen by the
  leave-one-cycle-out selection of :mod:`training.lg_hg2`, not by a split of these records);
* the coulomb neuron counts with the capacity the files' reference was counted with: the
  least-squares fit, through the origin, of the reference's fall against the cumulative measured
  charge over all files (a fit of the per-step differences would be attenuated by the
  resampled current's noise), and no step at zero current.

Positive current = discharge throughout; SOC as a fraction.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

from nodes.dataset import Dataset, discharged_Ah, sample_dt_s
from nodes.estimator.narx import NarxArchitecture, NarxModel, input_series, scale
from nodes.metrics import soc_metrics
from training.train import (
    TrainConfig,
    _fit_structured,
    _Scaled,
    check_scaling,
    model_from_theta,
    run_closed_loop,
)

__all__ = ["MeasuredConfig", "cell_replays", "train_measured"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class MeasuredConfig:
    """Settings of :func:`train_measured` beyond :class:`TrainConfig`."""

    synthetic: int = 10  # replayed records that ``s`` is fitted on
    gain: tuple[float, float] = (0.7, 1.5)  # current gain of a replay
    ambient_C: tuple[float, float] = (0.0, 35.0)  # ambient (and initial cell) temperature
    soc_floor: float = 0.03  # a replay ends below this SOC

    def __post_init__(self) -> None:
        if self.synthetic < 0:
            raise ValueError(f"synthetic must be ≥ 0, got {self.synthetic!r}")
        if not 0 < self.gain[0] <= self.gain[1]:
            raise ValueError(f"gain must be 0 < lo ≤ hi, got {self.gain!r}")


def cell_replays(
    datasets: list[Dataset], n: int, rng: np.random.Generator, mcfg: MeasuredConfig
) -> list[tuple[np.ndarray, ...]]:
    """``n`` replays ``(current_A, voltage_V, temperature_C, soc, dt_s)`` of the measured cells'
    currents through the identified cell model (module docstring), each of shape (m,), m ≥ 1000.
    The shipped pack model at equal I/Q is the cell: pack current = cell current × Q_pack /
    Q_cell, cell voltage = pack voltage / n_series."""
    from nodes.plant.pack import PackModel, default_pack_params

    params = default_pack_params()
    to_pack = params.capacity_Ah / params.cell_capacity_Ah
    out: list[tuple[np.ndarray, ...]] = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 50 * max(n, 1):
            raise ValueError("no replay of the training currents stays inside the cell's limits")
        ds = datasets[int(rng.integers(len(datasets)))]
        gain = float(rng.uniform(*mcfg.gain))
        amb = float(rng.uniform(*mcfg.ambient_C))
        full = bool(rng.random() < 0.5)
        soc0 = 1.0 if full else float(rng.uniform(0.4, 1.0))
        k0 = 0 if full else int(rng.integers(0, ds.n // 2))
        cur = ds.current_A[k0:] * gain
        dt = sample_dt_s(ds.time_s)[k0:]
        pack = PackModel(params, soc0, amb, amb)
        advance = pack._advance
        rows = []
        for i, h in zip(cur.tolist(), dt.tolist(), strict=True):
            v, s, temp, _vrc, flags = advance(i * to_pack, h)
            if flags or s < mcfg.soc_floor:
                break
            rows.append((v / params.n_series, temp, s))
        if len(rows) < 1000:
            continue
        m = len(rows)
        v, temp, s = (np.array(c) for c in zip(*rows, strict=True))
        out.append((cur[:m].copy(), v, temp, s, dt[:m].copy()))
    return out


def reference_capacity_Ah(datasets: list[Dataset]) -> float:
    """The capacity [Ah] the files' reference SOC was counted with: least squares through the
    origin of the reference's fall against the cumulative measured charge, over all files."""
    num = den = 0.0
    for d in datasets:
        charge_Ah = discharged_Ah(d.time_s, d.current_A)
        fall = d.soc[0] - d.soc
        num += float(charge_Ah @ charge_Ah)
        den += float(charge_Ah @ fall)
    if not den > 0:
        raise ValueError("the files' reference SOC does not fall with the discharged charge")
    return num / den


def train_measured(
    arch: NarxArchitecture,
    datasets: list[Dataset],
    cfg: TrainConfig | None = None,
    mcfg: MeasuredConfig | None = None,
    data_info: dict | None = None,
) -> NarxModel:
    """Train a structured NARX network on measured cell-level ``datasets`` (module docstring);
    the model's ``trained_on`` says cell level, the capacity its coulomb neuron counts with and
    the voltage range of the files."""
    cfg = cfg or TrainConfig()
    mcfg = mcfg or MeasuredConfig()
    if cfg.method != "structured":
        raise ValueError(f"measured cells are trained by the structured method, not {cfg.method!r}")
    if not datasets or any(d.level != "cell" for d in datasets):
        raise ValueError("train_measured needs one or more cell-level measured files")
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    period = float(np.median(np.concatenate([np.diff(d.time_s) for d in datasets])))
    arch = dataclasses.replace(arch, sample_period_s=period, current_input="dt-weighted")
    measured = [
        (d.current_A, d.voltage_V, d.temperature_C, d.soc, sample_dt_s(d.time_s)) for d in datasets
    ]
    synthetic = cell_replays(datasets, mcfg.synthetic, rng, mcfg)
    raws = [input_series(arch, c, v, t, dt) for c, v, t, _s, dt in measured + synthetic]
    x_min = np.min([r.min(axis=0) for r in raws], axis=0)
    x_max = np.max([r.max(axis=0) for r in raws], axis=0)
    y_min, y_max = 0.0, 1.0
    check_scaling(arch, x_min, x_max, y_min, y_max)

    def scaled(recs) -> list[_Scaled]:
        return [
            _Scaled(arch, (x_min, x_max), c, v, t, scale(s, y_min, y_max), dt)
            for c, v, t, s, dt in recs
        ]

    recs = scaled(measured + synthetic)
    capacity_Ah = reference_capacity_Ah(datasets)
    # scaled SOC step per scaled (dt-weighted) current, and no step at zero current
    j = arch.inputs.index("current_A")
    a = -(x_max[j] - x_min[j]) / (y_max - y_min) * period / 3600.0 / capacity_Ah
    b = -a * float(scale(0.0, x_min[j], x_max[j]))
    report: dict = {}
    theta = _fit_structured(
        arch, recs, recs[: len(measured)], cfg, rng, period, report, coulomb=(a, b)
    )
    report["coulomb"]["capacity_Ah"] = capacity_Ah
    v_all = np.concatenate([d.voltage_V for d in datasets])
    model = model_from_theta(
        arch,
        theta,
        (x_min, x_max, y_min, y_max),
        trained_on={
            "level": "cell",
            "capacity_Ah": round(capacity_Ah, 5),
            "voltage_range_V": [float(v_all.min()), float(v_all.max())],
        },
    )
    fits = {}
    for d, (c, v, t, s, dt) in zip(datasets, measured, strict=True):
        est = run_closed_loop(model, c, v, t, float(s[0]), dt)
        fits[d.name] = soc_metrics(s, est)
    report["train_files_closed_loop"] = fits
    report["synthetic_records"] = len(synthetic)
    report["seconds"] = round(time.perf_counter() - t_start, 2)
    model.training = {
        "data": data_info or {},
        "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "progress"},
        "measured_config": dataclasses.asdict(mcfg),
        **report,
    }
    log.info(
        "trained layout%s on %d measured files in %.1f s",
        arch.layout,
        len(datasets),
        report["seconds"],
    )
    return model
