"""Extended Kalman filter on a 1RC Thevenin model of the pack, with its own cell parameters.

State ``x = [soc, v_rc_V]``; per step of ``dt`` with the measured current ``I`` (positive =
discharge) and the measured cell temperature ``T``::

    soc⁻  = soc − I·dt / (3600·Q)
    v_rc⁻ = a·v_rc + R1(T)·(1 − a)·I,        a = exp(−dt / τ1(T))
    V     = OCV(soc⁻, T) − R0(T)·I − v_rc⁻   (measurement)

Process noise: the current sensor error (``current_noise_A``, as a random walk of the SOC and
of v_rc); measurement noise ``voltage_noise_V``. The model is what the EKF's parameter file
says (``nodes/estimator/models/ekf_cell.json``, identified from the LG HG2 HPPC tests by
``training/identify_ekf.py``): OCV from about a dozen rest points per test temperature, and one
R0, R1, τ1 per temperature. It is sampled once on a fine SOC × temperature grid and
interpolated bilinearly per step. It never reads the plant's tables.
"""

from __future__ import annotations

import dataclasses
import json
import math
from bisect import bisect_right
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from nodes import paths
from nodes.estimator.base import check_initial_soc, inputs_ok

__all__ = ["EkfEstimator", "EkfCellParams", "load_ekf_params"]

GAS_CONSTANT_J_PER_MOL_K = 8.314462618
KELVIN = 273.15


@dataclass(frozen=True)
class EkfCellParams:
    """The EKF's pack model: OCV points and R0, R1, τ1 per test temperature (pack level)."""

    capacity_Ah: float
    temperatures_C: tuple[float, ...]
    ocv_soc: tuple[tuple[float, ...], ...]
    ocv_V: tuple[tuple[float, ...], ...]
    r0_ohm: tuple[float, ...]
    r1_ohm: tuple[float, ...]
    tau1_s: tuple[float, ...]
    activation_energy_J_per_mol: float
    n_series: int = 14
    cell_capacity_Ah: float = 2.78074  # the cell's C/20 capacity at 25 °C, the I/Q rule's

    def at_cell_level(self) -> EkfCellParams:
        """The same model for one cell: OCV / n_series, R · Q_pack / (n_series · Q_cell), the
        cell's capacity (the I/Q rule the pack parameters were scaled by, undone)."""
        r_scale = self.capacity_Ah / (self.n_series * self.cell_capacity_Ah)
        return dataclasses.replace(
            self,
            capacity_Ah=self.cell_capacity_Ah,
            ocv_V=tuple(tuple(v / self.n_series for v in row) for row in self.ocv_V),
            r0_ohm=tuple(r * r_scale for r in self.r0_ohm),
            r1_ohm=tuple(r * r_scale for r in self.r1_ohm),
            n_series=1,
        )

    def tables(self, soc, temp_C) -> tuple[np.ndarray, ...]:
        """(OCV [V], R0 [Ω], R1 [Ω], τ1 [s]) at grids ``soc`` (m,) × ``temp_C`` (k,): (k, m)."""
        soc = np.asarray(soc, float)
        temps = np.asarray(self.temperatures_C, float)
        rows = np.array(
            [np.interp(soc, s, v) for s, v in zip(self.ocv_soc, self.ocv_V, strict=True)]
        )
        out_ocv, out_r = [], {"r0": [], "r1": [], "tau": []}
        inv = 1.0 / (temps + KELVIN)
        for t in np.asarray(temp_C, float):
            out_ocv.append(_interp_rows(t, temps, rows))
            x = 1.0 / (t + KELVIN)
            edge = 0 if t < temps[0] else -1 if t > temps[-1] else None
            for key, vals in (("r0", self.r0_ohm), ("r1", self.r1_ohm)):
                lr = np.log(np.asarray(vals))
                if edge is None:  # piecewise Arrhenius: linear in ln R over 1/T
                    out_r[key].append(math.exp(np.interp(x, inv[::-1], lr[::-1])))
                else:
                    ea = self.activation_energy_J_per_mol / GAS_CONSTANT_J_PER_MOL_K
                    out_r[key].append(math.exp(lr[edge] + ea * (x - inv[edge])))
            out_r["tau"].append(float(np.interp(t, temps, self.tau1_s)))
        shape = (len(out_ocv), soc.size)
        return (
            np.asarray(out_ocv),
            *(np.broadcast_to(np.asarray(out_r[k])[:, None], shape) for k in ("r0", "r1", "tau")),
        )


def _interp_rows(x: float, xp: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``np.interp(x, xp, rows[:, j])`` for every column j at once (the same arithmetic)."""
    if x <= xp[0]:
        return rows[0].copy()
    if x >= xp[-1]:
        return rows[-1].copy()
    j = int(np.searchsorted(xp, x, side="right")) - 1
    slope = (rows[j + 1] - rows[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + rows[j]


@lru_cache(maxsize=8)
def _grid(params: EkfCellParams) -> _Grid:
    """The look-up grid of ``params``, built once (read-only, shared by all estimators)."""
    return _Grid(params)


@lru_cache(maxsize=2)
def _shipped_params(level: str = "pack") -> EkfCellParams:
    p = load_ekf_params()
    return p.at_cell_level() if level == "cell" else p


def load_ekf_params(path=None) -> EkfCellParams:
    """The EKF's parameter file (default: the shipped ``ekf_cell.json``).

    Raises ``ValueError`` naming the bad key for a malformed file.
    """
    src = paths.ekf_params_file() if path is None else path
    d = json.loads(src.read_text())
    try:
        p = EkfCellParams(
            capacity_Ah=float(d["capacity_Ah"]),
            temperatures_C=tuple(float(t) for t in d["temperatures_C"]),
            ocv_soc=tuple(tuple(float(x) for x in r) for r in d["ocv_soc"]),
            ocv_V=tuple(tuple(float(x) for x in r) for r in d["ocv_V"]),
            r0_ohm=tuple(float(x) for x in d["r0_ohm"]),
            r1_ohm=tuple(float(x) for x in d["r1_ohm"]),
            tau1_s=tuple(float(x) for x in d["tau1_s"]),
            activation_energy_J_per_mol=float(d["activation_energy_J_per_mol"]),
            n_series=int(d.get("n_series", 14)),
            cell_capacity_Ah=float(d.get("cell_reference_capacity_Ah", 2.78074)),
        )
    except KeyError as exc:
        raise ValueError(f"EKF parameter file {src}: missing key {exc.args[0]!r}") from None
    n = len(p.temperatures_C)
    for key in ("ocv_soc", "ocv_V", "r0_ohm", "r1_ohm", "tau1_s"):
        if len(getattr(p, key)) != n:
            raise ValueError(f"EKF parameter file {src}: {key} needs {n} entries")
    for k, (s, v) in enumerate(zip(p.ocv_soc, p.ocv_V, strict=True)):
        if len(s) != len(v) or len(s) < 2 or np.any(np.diff(s) <= 0) or np.any(np.diff(v) <= 0):
            raise ValueError(
                f"EKF parameter file {src}: ocv_soc/ocv_V[{k}] must be increasing "
                "pairs of equal length"
            )
    return p


class _Grid:
    """Bilinear scalar look-up of the model sampled on a fine SOC × temperature grid."""

    def __init__(
        self,
        params: EkfCellParams,
        soc_step: float = 0.005,
        t_min_C: float = -20.0,
        t_max_C: float = 60.0,
        t_step_C: float = 1.0,
    ) -> None:
        self.sg = np.round(np.arange(0.0, 1.0 + soc_step / 2, soc_step), 12)
        self.tg = np.arange(t_min_C, t_max_C + t_step_C / 2, t_step_C)
        self.tabs = [
            np.asarray(tab, dtype=float).tolist() for tab in params.tables(self.sg, self.tg)
        ]
        self.ds = soc_step
        self.t0, self.dt = float(self.tg[0]), t_step_C
        self.ns, self.nt = self.sg.size, self.tg.size
        self._sg = self.sg.tolist()

    def lookup(self, soc: float, temp: float) -> tuple[list[float], float]:
        """([ocv, r0, r1, tau1], dOCV/dSOC) at (soc, temp), held at the grid edges."""
        s = min(max(soc, 0.0), 1.0)
        i = min(bisect_right(self._sg, s) - 1, self.ns - 2)
        fs = (s - self._sg[i]) / self.ds
        x = (min(max(temp, self.t0), self.t0 + self.dt * (self.nt - 1)) - self.t0) / self.dt
        j = min(int(x), self.nt - 2)
        ft = x - j
        vals = []
        slope = 0.0
        for k, tab in enumerate(self.tabs):
            lo, hi = tab[j], tab[j + 1]
            a = lo[i] + ft * (hi[i] - lo[i])
            b = lo[i + 1] + ft * (hi[i + 1] - lo[i + 1])
            vals.append(a + fs * (b - a))
            if k == 0:
                slope = (b - a) / self.ds
        return vals, slope


class EkfEstimator:
    """EKF SOC estimator (1RC model, its own parameters). See the module docstring."""

    name = "ekf"

    def __init__(
        self,
        params: EkfCellParams | None = None,
        current_noise_A: float | None = None,
        voltage_noise_V: float | None = None,
        initial_soc_std: float = 0.1,
        level: str = "pack",
    ) -> None:
        """``level``: "pack" or "cell" for the shipped parameters (ignored with ``params``, whose
        ``n_series`` says it). The noise defaults (1 A and 50 mV at pack level) scale with it."""
        if level not in ("cell", "pack"):
            raise ValueError(f"level must be 'cell' or 'pack', got {level!r}")
        params = params or _shipped_params(level)
        self.level = "cell" if params.n_series == 1 else "pack"
        cell = self.level == "cell"
        if current_noise_A is None:
            current_noise_A = 1.0 * params.capacity_Ah / 25.0 if cell else 1.0
        if voltage_noise_V is None:
            voltage_noise_V = 0.05 / 14.0 if cell else 0.05
        for key, val in (
            ("current_noise_A", current_noise_A),
            ("voltage_noise_V", voltage_noise_V),
            ("initial_soc_std", initial_soc_std),
        ):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{key} must be a positive number, got {val!r}")
        self.params = params
        self._grid = _grid(params)
        self._q_As = 3600.0 * float(params.capacity_Ah)
        self._sig_i = float(current_noise_A)
        self._r = float(voltage_noise_V) ** 2
        self._p0 = float(initial_soc_std) ** 2
        self._p22_0 = 1e-4 / 14.0**2 if cell else 1e-4  # v_rc variance [V²]: 10 mV at the pack
        self.model_id = f"ekf:1rc-hppc:{params.capacity_Ah:g}Ah"
        self._soc: float | None = None

    def reset(self, initial_soc: float) -> None:
        self._soc = check_initial_soc(initial_soc)
        self._vrc = 0.0
        # covariance [[p11, p12], [p12, p22]]
        self._p11, self._p12, self._p22 = self._p0, 0.0, self._p22_0

    def step(self, current_A: float, voltage_V: float, temperature_C: float, dt_s: float) -> float:
        if self._soc is None:
            raise RuntimeError("call reset(initial_soc) before step()")
        if not inputs_ok(current_A, voltage_V, temperature_C, dt_s):
            return self._soc
        i, v, t, dt = float(current_A), float(voltage_V), float(temperature_C), float(dt_s)
        (_, _, r1, tau), _ = self._grid.lookup(self._soc, t)
        a = math.exp(-dt / tau)
        soc = self._soc - i * dt / self._q_As
        vrc = a * self._vrc + r1 * (1.0 - a) * i
        # current-sensor error drives both states: q = var(dI)·dt² scaled into each state
        q_soc = (self._sig_i * dt / self._q_As) ** 2 * 10.0
        q_v = (self._sig_i * r1 * (1.0 - a)) ** 2
        p11 = self._p11 + q_soc
        p12 = a * self._p12
        p22 = a * a * self._p22 + q_v
        (ocv, r0, _, _), docv = self._grid.lookup(soc, t)
        h1, h2 = docv, -1.0
        innov = v - (ocv - r0 * i - vrc)
        ph1 = p11 * h1 + p12 * h2
        ph2 = p12 * h1 + p22 * h2
        s = h1 * ph1 + h2 * ph2 + self._r
        k1, k2 = ph1 / s, ph2 / s
        soc += k1 * innov
        vrc += k2 * innov
        self._p11 = p11 - k1 * ph1
        self._p12 = p12 - k1 * ph2
        self._p22 = p22 - k2 * ph2
        self._soc, self._vrc = soc, vrc
        return soc

    def rehearse(
        self, current_A: float, voltage_V: float, temperature_C: float, dt_s: float
    ) -> float:
        """``step`` with the state left as it was (``Estimator`` docstring)."""
        if self._soc is None:
            raise RuntimeError("call reset(initial_soc) before rehearse()")
        state = self._soc, self._vrc, self._p11, self._p12, self._p22
        try:
            return self.step(current_A, voltage_V, temperature_C, dt_s)
        finally:
            self._soc, self._vrc, self._p11, self._p12, self._p22 = state
