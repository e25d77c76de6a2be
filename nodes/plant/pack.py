"""The paper's 48 V pack (14s11p, 25 Ah, 51.2 V nominal) as the identified LG 18650HG2 cell
model scaled at equal I/Q. Physics only, no I/O. Positive current = discharge.

The cell (``nodes.plant.cell_model``: OCV + R0 + two RC pairs + one-state hysteresis + a
first-order thermal node, identified and validated on measured drive cycles of the cell by
``nodes.plant.identify``) carries the pack current scaled to the cell at equal I/Q,
``I_cell = I_pack · Q_cell / Q_pack``; the pack voltage is ``n_series · V_cell``, every cell has
the cell model's temperature (cells balanced and equally cooled). Each step holds the current
constant over ``dt_s`` (zero-order hold) from the state at its start.

Thermal model (per cell): ``C_th dT/dt = P − (T − T_amb) / R_th``. The default ("identified")
has R_th and C_th fitted to the measured cell temperatures; ``thermal="paper"`` gives the
paper's Table 1 values (R_th = 279 K/W, τ_th = 2000 s, P = R0 I²), which the paper's own m, c_p,
h and A contradict and which heat every dataset's cells to 50–60 °C (see docs/plant.md).

Out of range: the pack never clamps or wraps SOC. A sample whose SOC leaves 0..1, or whose
cell voltage leaves the cell limits, carries bits in ``flags`` (:class:`PackFlag`); with
``strict=True`` such a step raises ``ValueError`` instead and leaves the state untouched.
"""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass, field
from itertools import chain
from typing import NamedTuple

import numpy as np

from nodes import paths
from nodes.plant.cell_model import GAS_CONSTANT_J_PER_MOL_K, KELVIN, CellModel

__all__ = [
    "GAS_CONSTANT_J_PER_MOL_K",
    "KELVIN",
    "THERMAL_PRESETS",
    "PackFlag",
    "PackModel",
    "PackParams",
    "PackSample",
    "c1_F",
    "default_pack_params",
    "load_cell_model",
    "ocv_V",
    "r0_ohm",
    "r1_ohm",
    "tau1_s",
]

#: thermal parameters per cell: the identified fit, and the paper's Table 1 as printed
THERMAL_PRESETS: dict[str, dict | None] = {
    "identified": None,  # the cell model's own (fitted to the measured cell temperatures)
    "paper": {"r_th_K_per_W": 279.0, "c_th_J_per_K": 2000.0 / 279.0, "heat": "joule"},
}


class PackFlag(enum.IntFlag):
    """Out-of-range conditions of one sample (bits of ``PackSample.flags``)."""

    SOC_BELOW_0 = 1
    SOC_ABOVE_1 = 2
    CELL_UNDERVOLTAGE = 4
    CELL_OVERVOLTAGE = 8


def load_cell_model() -> dict:
    """The shipped cell model parameters (``nodes/plant/data/cell_model.json``) as a dict."""
    return json.loads(paths.cell_model_file().read_text())


@dataclass(frozen=True, eq=False)
class PackParams:
    """The pack: its cell model and how the cells are arranged (equal I/Q scaling)."""

    cell: CellModel = field(repr=False)
    n_series: int = 14
    n_parallel: int = 11
    capacity_Ah: float = 25.0
    #: the cell capacity the pack's 25 Ah corresponds to (C/20 at 25 °C)
    cell_capacity_Ah: float = 2.78074
    thermal: str = "identified"
    cell_voltage_min_V: float = 2.5
    cell_voltage_max_V: float = 4.2
    # the paper's Table 1, kept for reference (its R_th/τ_th are the "paper" preset)
    cell_mass_kg: float = 0.05
    cell_cp_J_per_kgK: float = 925.0
    cell_area_m2: float = 15.3e-3
    h_W_per_m2K: float = 5.0

    def __post_init__(self) -> None:
        for name in ("n_series", "n_parallel"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}")
        for name in ("capacity_Ah", "cell_capacity_Ah", "cell_voltage_max_V"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite positive number, got {value!r}")
        if not (0 <= self.cell_voltage_min_V < self.cell_voltage_max_V):
            raise ValueError(
                f"cell voltage limits {self.cell_voltage_min_V!r}..{self.cell_voltage_max_V!r}"
            )

    @property
    def current_scale(self) -> float:
        """Cell current per pack ampere at equal I/Q."""
        return self.cell_capacity_Ah / self.capacity_Ah

    @property
    def resistance_scale(self) -> float:
        """Pack ohms per cell ohm at equal I/Q: ``n_series · Q_cell / Q_pack``."""
        return self.n_series * self.current_scale

    @property
    def n_cells(self) -> int:
        return self.n_series * self.n_parallel

    @property
    def r_th_K_per_W(self) -> float:
        return self.cell.r_th

    @property
    def tau_th_s(self) -> float:
        return self.cell.r_th * self.cell.c_th

    @property
    def convective_r_th_K_per_W(self) -> float:
        """1 / (h A) from Table 1's h and A: 13.1 K/W (the table prints 279 K/W)."""
        return 1.0 / (self.h_W_per_m2K * self.cell_area_m2)

    @property
    def convective_tau_th_s(self) -> float:
        """m c_p / (h A) from Table 1: 605 s (the table prints 2000 s)."""
        return self.cell_mass_kg * self.cell_cp_J_per_kgK * self.convective_r_th_K_per_W

    @property
    def voltage_min_V(self) -> float:
        return self.n_series * self.cell_voltage_min_V

    @property
    def voltage_max_V(self) -> float:
        return self.n_series * self.cell_voltage_max_V

    def capacity_at(self, temperature_C: float) -> float:
        """Pack capacity [Ah] at ``temperature_C``: the cell's C/20 capacity, scaled."""
        return self.capacity_Ah * self.cell.capacity_at(temperature_C) / self.cell_capacity_Ah


_DEFAULT_MODEL: dict | None = None


def default_pack_params(
    *, thermal: str = "identified", use_rc: bool = True, use_hysteresis: bool = True, **overrides
) -> PackParams:
    """PackParams of the shipped cell model. ``thermal``: "identified" (default) or "paper";
    ``use_rc=False``/``use_hysteresis=False`` drop those parts (``use_rc=False,
    use_hysteresis=False`` is the paper's R0-only model). Other keywords replace PackParams
    fields; an unknown one, or an unknown thermal preset, raises ValueError naming it."""
    global _DEFAULT_MODEL
    if thermal not in THERMAL_PRESETS:
        raise ValueError(f"unknown thermal model {thermal!r}; known: {', '.join(THERMAL_PRESETS)}")
    known = set(PackParams.__dataclass_fields__) - {"cell", "thermal"}
    bad = sorted(set(overrides) - known)
    if bad:
        raise ValueError(f"unknown PackParams field(s): {', '.join(bad)}")
    if _DEFAULT_MODEL is None:
        _DEFAULT_MODEL = load_cell_model()
    cell = CellModel(
        _DEFAULT_MODEL,
        thermal=THERMAL_PRESETS[thermal],
        use_rc=use_rc,
        use_hysteresis=use_hysteresis,
    )
    return PackParams(cell=cell, thermal=thermal, **overrides)


# ---------------------------------------------------------------- vectorised pack look-ups
def _check_inputs(soc, temperature_C):
    soc = np.asarray(soc, float)
    temp = np.asarray(temperature_C, float)
    if not np.all(np.isfinite(soc)):
        raise ValueError(f"soc must be finite, got {soc!r}")
    if not np.all(np.isfinite(temp)) or np.any(temp <= -KELVIN):
        raise ValueError(f"temperature_C must be finite and above -273.15, got {temp!r}")
    return soc, temp


def _table(params: PackParams, name: str, soc, temperature_C, scale: float):
    soc, temp = _check_inputs(soc, temperature_C)
    out = params.cell.table(name, soc, temp) * scale
    return float(out) if out.ndim == 0 else out


def ocv_V(params: PackParams, soc, temperature_C):
    """Pack open-circuit voltage [V] at SOC (fraction) and cell temperature [°C]; vectorised."""
    return _table(params, "ocv_V", soc, temperature_C, params.n_series)


def r0_ohm(params: PackParams, soc, temperature_C):
    """Pack ohmic resistance R0 [Ω] at small current (the |I| term left out); vectorised."""
    return _table(params, "r0_ohm", soc, temperature_C, params.resistance_scale)


def r1_ohm(params: PackParams, soc, temperature_C):
    """Pack resistance of the fast RC pair R1 [Ω]; vectorised."""
    return _table(params, "r1_ohm", soc, temperature_C, params.resistance_scale)


def tau1_s(params: PackParams, soc, temperature_C):
    """Time constant of the fast RC pair τ1 [s]; vectorised."""
    return _table(params, "tau1_s", soc, temperature_C, 1.0)


def c1_F(params: PackParams, soc, temperature_C):
    """Capacitance of the fast RC pair C1 = τ1 / R1 [F] (pack)."""
    return tau1_s(params, soc, temperature_C) / r1_ohm(params, soc, temperature_C)


# ---------------------------------------------------------------------------- the model
class PackSample(NamedTuple):
    """State at the end of one step: terminal voltage [V], SOC, cell temperature [°C], the
    RC pairs' voltage [V] and the out-of-range flags."""

    voltage_V: float
    soc: float
    temperature_C: float
    v_rc_V: float
    flags: int


def _finite(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


class PackModel:
    """Stateful pack: ``step`` advances one sample, ``simulate`` a whole current series.

    Both run the same scalar update, so ``simulate(I, dt)`` equals ``[step(i, dt) for i in I]``
    exactly. State: ``soc``, ``temperature_C``, ``v_rc_V`` (both RC pairs), ``time_s``; the
    hysteresis state starts at 0. The capacity is the cell's C/20 capacity at ``ambient_C``.
    """

    def __init__(
        self,
        params: PackParams,
        soc0: float,
        temperature_C0: float = 25.0,
        ambient_C: float = 25.0,
        *,
        strict: bool = False,
    ):
        soc0 = _finite("soc0", soc0)
        if not 0.0 <= soc0 <= 1.0:
            raise ValueError(f"soc0={soc0!r} is outside 0..1")
        t0 = _finite("temperature_C0", temperature_C0)
        amb = _finite("ambient_C", ambient_C)
        for name, t in (("temperature_C0", t0), ("ambient_C", amb)):
            if t <= -KELVIN:
                raise ValueError(f"{name}={t!r} is below absolute zero")
        self.params = params
        self.ambient_C = amb
        self.strict = strict
        self._cell = params.cell
        self._i_scale = params.current_scale
        self._ns = params.n_series
        self._per_cell = 1.0 / params.n_cells  # heat of one cell per pack watt
        self._q_cell_Ah = params.cell.capacity_at(amb)
        self._v_lo = params.voltage_min_V
        self._v_hi = params.voltage_max_V
        self._state = (soc0, 0.0, 0.0, 0.0, 0.0, t0)
        self._lk = self._cell.lookup(soc0, t0)
        self.time_s = 0.0

    @property
    def soc(self) -> float:
        return self._state[0]

    @property
    def temperature_C(self) -> float:
        return self._state[5]

    @property
    def v_rc_V(self) -> float:
        return self._ns * (self._state[1] + self._state[2])

    @property
    def capacity_Ah(self) -> float:
        """The pack capacity of this run [Ah] (at its ambient temperature)."""
        return self._q_cell_Ah / self._i_scale

    @property
    def open_circuit_voltage_V(self) -> float:
        """OCV plus hysteresis voltage of the present state [V] (the terminal voltage at rest)."""
        return self._ns * self._rest_cell_V()

    def _rest_cell_V(self) -> float:
        """Cell OCV plus hysteresis of the present state [V], from the cached look-up."""
        st, lk = self._state, self._lk
        return self._cell._ocv_at(st[0], lk[9], lk[10]) + self._cell.hysteresis_V(st, lk)

    def current_limits_A(self, dt_s: float, margin_V: float = 0.0) -> tuple[float, float]:
        """(most negative, most positive) pack current [A] keeping the terminal voltage of the
        next step within the cell limits (shrunk by ``margin_V`` a cell), from the present
        state (linearised: the SOC change and the current dependence of R0 left out)."""
        st, lk = self._state, self._lk
        r0, _k, r1, tau1, r2, tau2 = lk[:6]
        cell = self._cell
        a1 = math.exp(-dt_s / tau1) if cell.n_rc >= 1 else 1.0
        a2 = math.exp(-dt_s / tau2) if cell.n_rc >= 2 else 1.0
        r = (
            r0
            + (r1 * (1.0 - a1) if cell.n_rc >= 1 else 0.0)
            + (r2 * (1.0 - a2) if cell.n_rc >= 2 else 0.0)
        )
        base = self._rest_cell_V() - st[1] * a1 - st[2] * a2
        lo_V = self._v_lo / self._ns + margin_V
        hi_V = self._v_hi / self._ns - margin_V
        return (base - hi_V) / r / self._i_scale, (base - lo_V) / r / self._i_scale

    def _advance(self, current_A: float, dt_s: float) -> PackSample:
        cell_I = current_A * self._i_scale
        state, v_cell, _p = self._cell.step(
            self._state, cell_I, dt_s, self.ambient_C, self._q_cell_Ah, self._lk
        )
        soc = state[0]
        v = self._ns * v_cell
        flags = 0
        if soc < 0.0:
            flags |= PackFlag.SOC_BELOW_0
        elif soc > 1.0:
            flags |= PackFlag.SOC_ABOVE_1
        if v < self._v_lo:
            flags |= PackFlag.CELL_UNDERVOLTAGE
        elif v > self._v_hi:
            flags |= PackFlag.CELL_OVERVOLTAGE
        if flags and self.strict:
            raise ValueError(
                f"pack out of range at time_s={self.time_s + dt_s:.6g}: "
                f"{PackFlag(flags)!r}, soc={soc:.6g}, voltage_V={v:.6g}, current_A={current_A!r}"
            )
        self._state = state
        self._lk = self._cell.lookup(soc, state[5])
        self.time_s += dt_s
        return PackSample(v, soc, state[5], self._ns * (state[1] + state[2]), int(flags))

    def step(self, current_A: float, dt_s: float) -> PackSample:
        """Apply ``current_A`` (positive = discharge) for ``dt_s`` seconds; the state at the end."""
        current_A = _finite("current_A", current_A)
        dt_s = _finite("dt_s", dt_s)
        if dt_s <= 0.0:
            raise ValueError(f"dt_s={dt_s!r} must be positive")
        return self._advance(current_A, dt_s)

    def simulate(self, current_A, dt_s: float) -> dict[str, np.ndarray]:
        """Apply a current series [A], shape (n,), one sample per ``dt_s``; advances the state.

        Returns arrays of shape (n,): ``voltage_V, soc, temperature_C, v_rc_V, flags`` (the state
        after each sample, as ``step`` returns it) and ``time_s`` (end of each sample).
        """
        cur = np.asarray(current_A, dtype=float)
        if cur.ndim != 1:
            raise ValueError(f"current_A must be 1-D, got shape {cur.shape}")
        bad = np.flatnonzero(~np.isfinite(cur))
        if bad.size:
            raise ValueError(f"current_A[{bad[0]}]={float(cur[bad[0]])!r} is not finite")
        dt_s = _finite("dt_s", dt_s)
        if dt_s <= 0.0:
            raise ValueError(f"dt_s={dt_s!r} must be positive")
        t0 = self.time_s
        adv = self._advance
        rows = [adv(i, dt_s) for i in cur.tolist()]
        out = np.fromiter(chain.from_iterable(rows), float, count=5 * len(rows)).reshape(-1, 5)
        return {
            "time_s": t0 + dt_s * np.arange(1, len(rows) + 1),
            "voltage_V": out[:, 0],
            "soc": out[:, 1],
            "temperature_C": out[:, 2],
            "v_rc_V": out[:, 3],
            "flags": out[:, 4].astype(np.int64),
        }
