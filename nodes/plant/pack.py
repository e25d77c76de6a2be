"""The paper's 48 V pack (14s11p, 25 Ah, 51.2 V nominal): 1RC Thevenin model with a thermal node.

Physics only, no I/O. Positive current = discharge. Per step of ``dt_s`` with current ``I``
held constant (zero-order hold), from the state at the start of the step:

* SOC by coulomb counting: ``soc -= I dt / (3600 Q)`` (Q = ``capacity_Ah``).
* RC branch, exact for ZOH: ``v_rc = v_rc e^(-dt/tau1) + R1 I (1 - e^(-dt/tau1))``.
* Cell temperature, the paper's first-order model (eq. 4/5):
  ``tau_th dT/dt = T_amb + R_th P_cell - T`` with ``P_cell = R0 I^2 / (n_series n_parallel)``,
  integrated exactly for ZOH, so T -> T_amb + R_th P_cell under constant current.
* Terminal voltage at the end of the step: ``V = OCV(soc, T) - R0(soc, T) I - v_rc``
  (``use_rc=False`` gives the paper's R0-only model, ``v_rc = 0``).

Tables are the LG 18650HG2 cell tables (``data/cell_tables.json``, see ``derive_tables``) scaled
to the pack at equal I/Q: ``OCV_pack = n_series OCV_cell``,
``R_pack = n_series R_cell Q_cell / capacity_Ah``. OCV is interpolated linearly in SOC and T
and held at the table edges; R0 and R1 are interpolated linearly in SOC and, between the table
temperatures, linearly in ``ln R`` over ``1/T`` (piecewise Arrhenius); outside the table
temperatures R0 follows Arrhenius with the fitted activation energy, R1 and tau1 are held.

Out of range: the pack never clamps or wraps SOC. A sample whose SOC leaves 0..1, or whose
cell voltage (V / n_series, cells assumed balanced) leaves the cell limits, carries bits in
``flags`` (:class:`PackFlag`); with ``strict=True`` such a step raises ``ValueError`` instead
and leaves the state untouched.
"""

from __future__ import annotations

import enum
import json
import math
from bisect import bisect_right
from dataclasses import dataclass, field
from itertools import chain
from typing import NamedTuple

import numpy as np

from nodes import paths

GAS_CONSTANT_J_PER_MOL_K = 8.314462618
KELVIN = 273.15


class PackFlag(enum.IntFlag):
    """Bits of ``PackSample.flags``: why a sample is outside the pack's valid range."""

    OK = 0
    SOC_BELOW_0 = 1
    SOC_ABOVE_1 = 2
    CELL_UNDERVOLTAGE = 4
    CELL_OVERVOLTAGE = 8


@dataclass(frozen=True, kw_only=True, eq=False)
class PackParams:
    """Pack-level parameters (already scaled from the cell). Tables have shape (n_temp, n_soc)."""

    soc_grid: np.ndarray
    temperature_grid_C: np.ndarray
    ocv_table_V: np.ndarray
    r0_table_ohm: np.ndarray
    r1_table_ohm: np.ndarray
    tau1_table_s: np.ndarray
    activation_energy_J_per_mol: float
    n_series: int = 14
    n_parallel: int = 11
    capacity_Ah: float = 25.0
    cell_capacity_Ah: float = 2.78074
    use_rc: bool = True
    # paper Table 1 (thermal); T_amb is the PackModel's ambient_C. The dynamics use tau_th_s
    # and r_th_K_per_W (eq. 5); m, c_p, A, h are kept for reference only (they disagree).
    cell_mass_kg: float = 0.05
    cell_cp_J_per_kgK: float = 925.0
    cell_area_m2: float = 15.3e-3
    h_W_per_m2K: float = 5.0
    tau_th_s: float = 2000.0
    r_th_K_per_W: float = 279.0
    cell_voltage_min_V: float = 2.5
    cell_voltage_max_V: float = 4.2
    source: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        soc = np.asarray(self.soc_grid, float)
        temp = np.asarray(self.temperature_grid_C, float)
        shape = (temp.size, soc.size)
        if soc.ndim != 1 or soc.size < 2 or np.any(np.diff(soc) <= 0):
            raise ValueError(f"soc_grid must be strictly increasing, got {self.soc_grid!r}")
        if temp.ndim != 1 or temp.size < 1 or np.any(np.diff(temp) <= 0):
            raise ValueError(
                f"temperature_grid_C must be strictly increasing, got {self.temperature_grid_C!r}"
            )
        object.__setattr__(self, "soc_grid", soc)
        object.__setattr__(self, "temperature_grid_C", temp)
        for name in ("ocv_table_V", "r0_table_ohm", "r1_table_ohm", "tau1_table_s"):
            arr = np.asarray(getattr(self, name), float)
            if arr.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)) or (name != "ocv_table_V" and np.any(arr <= 0)):
                raise ValueError(f"{name} must be finite (and > 0 for R and tau)")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in ("n_series", "n_parallel"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}")
        for name in (
            "capacity_Ah",
            "cell_capacity_Ah",
            "tau_th_s",
            "r_th_K_per_W",
            "cell_voltage_max_V",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite positive number, got {value!r}")
        if not (0 <= self.cell_voltage_min_V < self.cell_voltage_max_V):
            raise ValueError(
                f"cell voltage limits {self.cell_voltage_min_V!r}..{self.cell_voltage_max_V!r}"
            )
        if not math.isfinite(self.activation_energy_J_per_mol):
            raise ValueError(
                f"activation_energy_J_per_mol={self.activation_energy_J_per_mol!r} not finite"
            )

    @property
    def n_cells(self) -> int:
        return self.n_series * self.n_parallel

    @property
    def convective_r_th_K_per_W(self) -> float:
        """1 / (h A) from Table 1's h and A: 13.1 K/W, not the table's R_th (see README)."""
        return 1.0 / (self.h_W_per_m2K * self.cell_area_m2)

    @property
    def convective_tau_th_s(self) -> float:
        """m c_p / (h A) from Table 1: 605 s, not the table's tau_th (see README)."""
        return self.cell_mass_kg * self.cell_cp_J_per_kgK * self.convective_r_th_K_per_W

    @property
    def voltage_min_V(self) -> float:
        return self.n_series * self.cell_voltage_min_V

    @property
    def voltage_max_V(self) -> float:
        return self.n_series * self.cell_voltage_max_V


def load_cell_tables() -> dict:
    """The shipped LG 18650HG2 cell tables (``data/cell_tables.json``) as a dict."""
    text = paths.tables_file().read_text()
    return json.loads(text)


def pack_params_from_cell(tables: dict, **overrides) -> PackParams:
    """Scale cell tables (a ``derive_tables`` dict) to the pack at equal I/Q; apply overrides.

    Overriding ``capacity_Ah`` or ``n_series`` rescales the tables (a bigger or longer pack of the
    same cells); use ``dataclasses.replace`` on a PackParams to change one field alone.
    """
    n_series = overrides.get("n_series", 14)
    capacity_Ah = overrides.get("capacity_Ah", 25.0)
    cell_q = overrides.get("cell_capacity_Ah", tables["reference_capacity_Ah"])
    for name, value in (
        ("n_series", n_series),
        ("capacity_Ah", capacity_Ah),
        ("cell_capacity_Ah", cell_q),
    ):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    r_scale = n_series * cell_q / capacity_Ah
    base = {
        "soc_grid": np.asarray(tables["soc_grid"]),
        "temperature_grid_C": np.asarray(tables["temperature_grid_C"]),
        "ocv_table_V": n_series * np.asarray(tables["ocv_V"]),
        "r0_table_ohm": r_scale * np.asarray(tables["r0_ohm"]),
        "r1_table_ohm": r_scale * np.asarray(tables["r1_ohm"]),
        "tau1_table_s": np.asarray(tables["tau1_s"]),
        "activation_energy_J_per_mol": float(tables["activation_energy_J_per_mol"]),
        "cell_capacity_Ah": cell_q,
        "source": tables.get("source", ""),
    }
    known = set(PackParams.__dataclass_fields__)
    bad = sorted(set(overrides) - known)
    if bad:
        raise ValueError(f"unknown PackParams field(s): {', '.join(bad)}")
    base.update(overrides)
    return PackParams(**base)


_DEFAULT_TABLES: dict | None = None


def default_pack_params(**overrides) -> PackParams:
    """PackParams from the shipped tables; keyword overrides replace fields.

    An unknown field raises ValueError naming it.
    """
    global _DEFAULT_TABLES
    if _DEFAULT_TABLES is None:
        _DEFAULT_TABLES = load_cell_tables()
    return pack_params_from_cell(_DEFAULT_TABLES, **overrides)


# ---------------------------------------------------------------- vectorised table look-ups
def _check_inputs(soc, temperature_C):
    soc = np.asarray(soc, float)
    temp = np.asarray(temperature_C, float)
    if not np.all(np.isfinite(soc)):
        raise ValueError(f"soc must be finite, got {soc!r}")
    if not np.all(np.isfinite(temp)) or np.any(temp <= -KELVIN):
        raise ValueError(f"temperature_C must be finite and above -273.15, got {temp!r}")
    return soc, temp


def _soc_weights(params: PackParams, soc: np.ndarray):
    g = params.soc_grid
    s = np.clip(soc, g[0], g[-1])
    i = np.clip(np.searchsorted(g, s, side="right") - 1, 0, g.size - 2)
    return i, (s - g[i]) / (g[i + 1] - g[i])


def _temp_weights(params: PackParams, temp: np.ndarray, arrhenius: bool):
    """Index j, weight w (linear in T or in 1/T), and the 1/T beyond the grid edge (or 0)."""
    g = params.temperature_grid_C
    if g.size == 1:
        zero = np.zeros_like(temp)
        return zero.astype(int), zero, zero
    t = np.clip(temp, g[0], g[-1])
    j = np.clip(np.searchsorted(g, t, side="right") - 1, 0, g.size - 2)
    if arrhenius:
        inv = 1.0 / (t + KELVIN)
        inv_g = 1.0 / (g + KELVIN)
        w = (inv - inv_g[j]) / (inv_g[j + 1] - inv_g[j])
    else:
        w = (t - g[j]) / (g[j + 1] - g[j])
    beyond = 1.0 / (temp + KELVIN) - 1.0 / (t + KELVIN)
    return j, w, beyond


def _bilinear(table: np.ndarray, i, fs, j, wt):
    jp = np.minimum(j + 1, table.shape[0] - 1)
    lo = table[j, i] + fs * (table[j, i + 1] - table[j, i])
    hi = table[jp, i] + fs * (table[jp, i + 1] - table[jp, i])
    return lo + wt * (hi - lo)


def _scalar_or_array(x: np.ndarray):
    return float(x) if x.ndim == 0 else x


def _lookup(
    params: PackParams, table: np.ndarray, soc, temperature_C, *, arrhenius: bool, log: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear look-up of a (n_temp, n_soc) table (of its log when `log`); also returns how far
    beyond the table temperatures each point lies (the Arrhenius extrapolation term)."""
    soc, temp = _check_inputs(soc, temperature_C)
    i, fs = _soc_weights(params, soc)
    j, wt, beyond = _temp_weights(params, temp, arrhenius=arrhenius)
    return _bilinear(np.log(table) if log else table, i, fs, j, wt), beyond


def ocv_V(params: PackParams, soc, temperature_C):
    """Pack open-circuit voltage [V] at SOC (fraction) and cell temperature [degC]; vectorised."""
    v, _ = _lookup(params, params.ocv_table_V, soc, temperature_C, arrhenius=False, log=False)
    return _scalar_or_array(v)


def r0_ohm(params: PackParams, soc, temperature_C):
    """Pack ohmic resistance R0 [ohm]; Arrhenius in T between and beyond the table temperatures."""
    ln_r, beyond = _lookup(
        params, params.r0_table_ohm, soc, temperature_C, arrhenius=True, log=True
    )
    ea_over_r = params.activation_energy_J_per_mol / GAS_CONSTANT_J_PER_MOL_K
    return _scalar_or_array(np.exp(ln_r + ea_over_r * beyond))


def r1_ohm(params: PackParams, soc, temperature_C):
    """Pack RC-branch resistance R1 [ohm] (held at the table edges)."""
    ln_r, _ = _lookup(params, params.r1_table_ohm, soc, temperature_C, arrhenius=True, log=True)
    return _scalar_or_array(np.exp(ln_r))


def tau1_s(params: PackParams, soc, temperature_C):
    """RC-branch time constant tau1 = R1 C1 [s] (held at the table edges)."""
    tau, _ = _lookup(params, params.tau1_table_s, soc, temperature_C, arrhenius=False, log=False)
    return _scalar_or_array(tau)


def c1_F(params: PackParams, soc, temperature_C):
    """RC-branch capacitance C1 = tau1 / R1 [F]."""
    return tau1_s(params, soc, temperature_C) / r1_ohm(params, soc, temperature_C)


# ---------------------------------------------------------------------------- the model
class PackSample(NamedTuple):
    """State at the end of one step: terminal voltage [V], SOC, cell temperature [degC]."""

    voltage_V: float
    soc: float
    temperature_C: float
    v_rc_V: float
    flags: int


class _Tables:
    """Plain-float copies of the tables for the per-step scalar path (no numpy per step)."""

    def __init__(self, p: PackParams):
        self.sg = p.soc_grid.tolist()
        self.tg = p.temperature_grid_C.tolist()
        self.inv_tg = [1.0 / (t + KELVIN) for t in self.tg]
        self.ocv = p.ocv_table_V.tolist()
        self.lr0 = np.log(p.r0_table_ohm).tolist()
        self.lr1 = np.log(p.r1_table_ohm).tolist()
        self.tau = p.tau1_table_s.tolist()
        self.ea_r = p.activation_energy_J_per_mol / GAS_CONSTANT_J_PER_MOL_K

    def lookup(self, soc: float, temp: float) -> tuple[float, float, float, float]:
        """(ocv_V, r0_ohm, r1_ohm, tau1_s) at one state, the same rules as the vector functions."""
        sg, tg = self.sg, self.tg
        s = sg[0] if soc < sg[0] else sg[-1] if soc > sg[-1] else soc
        i = min(bisect_right(sg, s) - 1, len(sg) - 2)
        fs = (s - sg[i]) / (sg[i + 1] - sg[i])
        if len(tg) == 1:
            j = jp = 0
            wl = wa = beyond = 0.0
        else:
            t = tg[0] if temp < tg[0] else tg[-1] if temp > tg[-1] else temp
            j = min(bisect_right(tg, t) - 1, len(tg) - 2)
            jp = j + 1
            wl = (t - tg[j]) / (tg[jp] - tg[j])
            inv = 1.0 / (t + KELVIN)
            wa = (inv - self.inv_tg[j]) / (self.inv_tg[jp] - self.inv_tg[j])
            beyond = 1.0 / (temp + KELVIN) - inv

        def bil(tab, w):
            a, b = tab[j], tab[jp]
            lo = a[i] + fs * (a[i + 1] - a[i])
            hi = b[i] + fs * (b[i + 1] - b[i])
            return lo + w * (hi - lo)

        return (
            bil(self.ocv, wl),
            math.exp(bil(self.lr0, wa) + self.ea_r * beyond),
            math.exp(bil(self.lr1, wa)),
            bil(self.tau, wl),
        )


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
    exactly. State: ``soc``, ``temperature_C``, ``v_rc_V``, ``time_s``.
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
        self._tab = _Tables(params)
        self._q_As = params.capacity_Ah * 3600.0
        self._loss_scale = params.r_th_K_per_W / params.n_cells
        self._v_lo = params.voltage_min_V
        self._v_hi = params.voltage_max_V
        self.soc = soc0
        self.temperature_C = t0
        self.v_rc_V = 0.0
        self.time_s = 0.0
        self._lk = self._tab.lookup(soc0, t0)

    @property
    def open_circuit_voltage_V(self) -> float:
        return self._lk[0]

    def current_limits_A(self, dt_s: float, margin_V: float = 0.0) -> tuple[float, float]:
        """(most negative, most positive) current [A] keeping the terminal voltage of the next
        step within the cell limits (shrunk by ``margin_V`` a cell), from the present state."""
        ocv, r0, r1, tau = self._lk
        a = math.exp(-dt_s / tau) if self.params.use_rc else 1.0
        r = r0 + (r1 * (1.0 - a) if self.params.use_rc else 0.0)
        base = ocv - self.v_rc_V * a
        ns = self.params.n_series
        i_min = (base - (self._v_hi - ns * margin_V)) / r
        i_max = (base - (self._v_lo + ns * margin_V)) / r
        return i_min, i_max

    def _advance(self, current_A: float, dt_s: float) -> PackSample:
        ocv, r0, r1, tau = self._lk
        soc = self.soc - current_A * dt_s / self._q_As
        if self.params.use_rc:
            a = math.exp(-dt_s / tau)
            v_rc = self.v_rc_V * a + r1 * current_A * (1.0 - a)
        else:
            v_rc = 0.0
        t_ss = self.ambient_C + self._loss_scale * r0 * current_A * current_A
        temp = t_ss + (self.temperature_C - t_ss) * math.exp(-dt_s / self.params.tau_th_s)
        lk = self._tab.lookup(soc, temp)
        v = lk[0] - lk[1] * current_A - v_rc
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
        self.soc, self.temperature_C, self.v_rc_V, self._lk = soc, temp, v_rc, lk
        self.time_s += dt_s
        return PackSample(v, soc, temp, v_rc, int(flags))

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


__all__ = [
    "PackFlag",
    "PackModel",
    "PackParams",
    "PackSample",
    "c1_F",
    "default_pack_params",
    "load_cell_tables",
    "ocv_V",
    "pack_params_from_cell",
    "r0_ohm",
    "r1_ohm",
    "tau1_s",
]
