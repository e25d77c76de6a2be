"""Pack current sensor: what the BMS reads instead of the true current.

Model (deterministic for a given ``numpy.random.Generator``, drawn once per dataset): an
open-loop Hall-effect automotive current probe of accuracy class 1 % of a 100 A full scale,
written as the bound ``|error| <= offset_max + gain_error_max |I| + drift_max + noise_max =
0.5 A + 0.5 % of reading`` (<= 1 A = 1 % FS for |I| <= 100 A):

* offset: constant over the dataset, uniform in +-``offset_max_A`` (0.4 A: the residual after
  the BMS's zero calibration). It does not average out: coulomb counting on the reading drifts
  by offset x time, as it does on a vehicle;
* gain error: constant, uniform in +-``gain_error_max`` (relative);
* drift: optional slow (thermal) wander, a sum of three sinusoids with periods 300..3000 s and
  random phases, peak amplitude ``drift_max_A`` in total (0 by default);
* noise: white Gaussian, std ``noise_std_A``, clipped at +-``noise_max_A``;
* resolution: the reading is quantised to ``resolution_A``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CurrentSensorParams:
    full_scale_A: float = 100.0
    offset_max_A: float = 0.4
    gain_error_max: float = 0.005
    drift_max_A: float = 0.0
    noise_std_A: float = 0.05
    noise_max_A: float = 0.1
    resolution_A: float = 0.001

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"CurrentSensorParams.{name}={value!r} must be finite and >= 0")

    def error_bound_A(self, current_A) -> np.ndarray:
        """Worst-case |error| [A] at the true current(s) ``current_A`` (before quantisation)."""
        return (
            self.offset_max_A
            + self.drift_max_A
            + self.noise_max_A
            + self.gain_error_max * np.abs(np.asarray(current_A, float))
        )


def measure_current(
    current_true_A, time_s, rng: np.random.Generator, params: CurrentSensorParams | None = None
) -> np.ndarray:
    """Sensor reading [A] for true currents ``current_true_A`` at ``time_s``, shape (n,)."""
    p = params or CurrentSensorParams()
    i = np.asarray(current_true_A, float)
    t = np.asarray(time_s, float)
    if i.shape != t.shape or i.ndim != 1:
        raise ValueError(f"current_true_A {i.shape} and time_s {t.shape} must be equal 1-D shapes")
    offset = rng.uniform(-p.offset_max_A, p.offset_max_A)
    gain = rng.uniform(-p.gain_error_max, p.gain_error_max)
    weights = rng.dirichlet(np.ones(3))
    periods = rng.uniform(300.0, 3000.0, 3)
    phases = rng.uniform(0.0, 2 * np.pi, 3)
    drift = sum(
        p.drift_max_A * w * np.sin(2 * np.pi * t / T + ph)
        for w, T, ph in zip(weights, periods, phases, strict=True)
    )
    noise = np.clip(rng.normal(0.0, p.noise_std_A, i.shape), -p.noise_max_A, p.noise_max_A)
    reading = i * (1.0 + gain) + offset + drift + noise
    if p.resolution_A > 0:
        reading = np.round(reading / p.resolution_A) * p.resolution_A
    return np.clip(reading, -p.full_scale_A, p.full_scale_A)
