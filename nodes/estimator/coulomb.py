"""Coulomb counting on the measured current: the baseline every BMS starts from."""

from __future__ import annotations

import math

from nodes.estimator.base import check_initial_soc, inputs_ok

__all__ = ["CoulombEstimator"]


#: the nominal capacity a BMS knows [Ah]: the 48 V pack's, and the LG 18650HG2's datasheet value
NOMINAL_CAPACITY_AH = {"pack": 25.0, "cell": 3.0}


class CoulombEstimator:
    """SOC(k) = SOC(k-1) − I(k)·dt(k) / (3600·Q). No correction: sensor error drifts freely.

    ``capacity_Ah`` defaults to the nominal capacity of ``level`` (:data:`NOMINAL_CAPACITY_AH`).
    """

    name = "coulomb"

    def __init__(self, capacity_Ah: float | None = None, level: str = "pack") -> None:
        if level not in NOMINAL_CAPACITY_AH:
            raise ValueError(f"level must be 'cell' or 'pack', got {level!r}")
        if capacity_Ah is None:
            capacity_Ah = NOMINAL_CAPACITY_AH[level]
        if not (math.isfinite(capacity_Ah) and capacity_Ah > 0):
            raise ValueError(f"capacity_Ah must be a positive number, got {capacity_Ah!r}")
        self.level = level
        self.capacity_Ah = float(capacity_Ah)
        self.model_id = f"coulomb:{self.capacity_Ah:g}Ah"
        self._scale = 1.0 / (3600.0 * self.capacity_Ah)
        self._soc: float | None = None

    def reset(self, initial_soc: float) -> None:
        self._soc = check_initial_soc(initial_soc)

    def step(self, current_A: float, voltage_V: float, temperature_C: float, dt_s: float) -> float:
        if self._soc is None:
            raise RuntimeError("call reset(initial_soc) before step()")
        if inputs_ok(current_A, voltage_V, temperature_C, dt_s):
            self._soc -= current_A * dt_s * self._scale
        return self._soc

    def rehearse(
        self, current_A: float, voltage_V: float, temperature_C: float, dt_s: float
    ) -> float:
        """``step`` with the state left as it was (``Estimator`` docstring)."""
        soc = self._soc
        try:
            return self.step(current_A, voltage_V, temperature_C, dt_s)
        finally:
            self._soc = soc
