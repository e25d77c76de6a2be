"""The cell's equivalent-circuit model: OCV + R0 + two RC pairs + one-state hysteresis + a
first-order thermal node. Physics only, no I/O; positive current = discharge.

Per step of ``dt`` with the current ``I`` held constant (zero-order hold), every parameter taken
at the state at the start of the step (soc, T)::

    soc'  = soc − I dt / (3600 Q)
    v_i'  = v_i e^(−dt/τ_i) + R_i I (1 − e^(−dt/τ_i))                      (exact for ZOH)
    h'    = h e^(−|I| γ dt / (3600 Q)) − sgn(I) (1 − e^(…))                 (Plett, h → −1 on
                                                                           discharge)
    s     = −sgn(I) when |I| > i_eps, else the previous s                    (zero-state sign)
    V     = OCV(soc', T) + M h' + M0 s − R0 I − v_1' − v_2'
    R0    = max(R0(soc, T) + k(T) |I|, 0.2 R0(soc, T))
    P     = I (R0 I + v_1' + v_2')   (irreversible heat; "joule": R0 I²)
    T'    = T_amb + R_th P + (T − T_amb − R_th P) e^(−dt / (R_th C_th))      (exact for ZOH)

Tables: OCV on ``ocv_soc_grid`` (uniform) × ``temperature_grid_C``; R0, R1, R2, M on
``soc_grid`` (uniform) × temperature; τ1, τ2, γ, M0, k one per temperature. Between table
temperatures OCV, τ, γ, M, M0 are linear in T and the resistances linear in ln R over 1/T
(piecewise Arrhenius); beyond the table edges the resistances follow Arrhenius with
``activation_energy_J_per_mol`` and the rest is held. Q is the C/20 capacity at the ambient
temperature (``capacity_Ah`` at the cell temperatures measured in the C/20 tests,
``capacity_temperature_C``, linear in between, never falling with temperature), constant
over a run.

The parameters are identified from the LG 18650HG2 tests by ``nodes.plant.identify``.
"""

from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np

__all__ = ["CellModel", "CellState", "GAS_CONSTANT_J_PER_MOL_K", "KELVIN"]

GAS_CONSTANT_J_PER_MOL_K = 8.314462618
KELVIN = 273.15

#: (soc, v1_V, v2_V, h, s, temperature_C)
CellState = tuple[float, float, float, float, float, float]


def _per_temp(p: dict, key: str, default: float, nt: int) -> list[float]:
    if p.get(key) is None:
        return [default] * nt
    return [float(x) for x in p[key]]


class CellModel:
    """A compiled cell model (plain Python floats: the step does no numpy).

    ``params``: the dict of ``nodes/plant/data/cell_model.json``. ``thermal`` overrides its
    thermal keys (``r_th_K_per_W``, ``c_th_J_per_K``, ``heat``); ``use_rc=False`` drops both RC
    pairs and ``use_hysteresis=False`` the hysteresis (the paper's R0-only model has neither).
    Raises ``ValueError`` naming a missing or malformed key.
    """

    def __init__(
        self,
        params: dict,
        *,
        thermal: dict | None = None,
        use_rc: bool = True,
        use_hysteresis: bool = True,
    ) -> None:
        try:
            tg = [float(x) for x in params["temperature_grid_C"]]
            sg = [float(x) for x in params["soc_grid"]]
            og = [float(x) for x in params["ocv_soc_grid"]]
            nt = len(tg)
            ocv = np.asarray(params["ocv_V"], float)
            tabs = {k: np.asarray(params[k], float) for k in ("r0_ohm", "r1_ohm")}
            tabs["r2_ohm"] = np.asarray(params.get("r2_ohm") or np.full((nt, len(sg)), 1e-9))
            tabs["hyst_m_V"] = np.asarray(params.get("hyst_m_V") or np.zeros((nt, len(sg))))
            self.capacity_Ah = [float(x) for x in params["capacity_Ah"]]
            # the cell temperatures measured during the C/20 tests (the chamber set points
            # are the table's temperatures; the cell reads up to 1.5 K off them)
            self.capacity_T = [float(x) for x in params.get("capacity_temperature_C", tg)]
            # capacity does not fall with temperature: a lower value at a higher temperature
            # (the 40 °C test's cell, 2.69 Ah against 2.78 Ah at 25 °C) is cell-to-cell spread
            self.capacity_Ah = np.maximum.accumulate(self.capacity_Ah).tolist()
            self.tau1 = [float(x) for x in params["tau1_s"]]
            th = {**params["thermal"], **(thermal or {})}
            self.r_th = float(th["r_th_K_per_W"])
            self.c_th = float(th["c_th_J_per_K"])
            self.heat = str(th.get("heat", "bernardi"))
        except KeyError as exc:
            raise ValueError(f"cell model: missing key {exc.args[0]!r}") from None
        if ocv.shape != (nt, len(og)):
            raise ValueError(f"cell model: ocv_V must have shape {(nt, len(og))}, got {ocv.shape}")
        for k, a in tabs.items():
            if a.shape != (nt, len(sg)):
                raise ValueError(f"cell model: {k} must have shape {(nt, len(sg))}")
        if self.heat not in ("bernardi", "joule"):
            raise ValueError(f"cell model: heat must be 'bernardi' or 'joule', got {self.heat!r}")
        if not (self.r_th > 0 and self.c_th > 0):
            raise ValueError("cell model: r_th_K_per_W and c_th_J_per_K must be > 0")
        for name, grid in (("soc_grid", sg), ("ocv_soc_grid", og)):
            steps = np.diff(grid)
            if len(grid) < 2 or not np.allclose(steps, steps[0]) or steps[0] <= 0:
                raise ValueError(f"cell model: {name} must be uniform and increasing")
        if len(tg) < 2 or np.any(np.diff(tg) <= 0):
            raise ValueError("cell model: temperature_grid_C must be increasing (>= 2 points)")
        self.use_rc, self.use_hysteresis = bool(use_rc), bool(use_hysteresis)
        self.tg, self.sg, self.og = tg, sg, og
        self.inv_tk = [1.0 / (t + KELVIN) for t in tg]
        self._s0, self._ds, self._ns = sg[0], sg[1] - sg[0], len(sg)
        self._o0, self._dso, self._no = og[0], og[1] - og[0], len(og)
        self._ocv = ocv.tolist()
        self._ln_r0 = np.log(np.maximum(tabs["r0_ohm"], 1e-9)).tolist()
        self._ln_r1 = np.log(np.maximum(tabs["r1_ohm"], 1e-9)).tolist()
        self._ln_r2 = np.log(np.maximum(tabs["r2_ohm"], 1e-9)).tolist()
        self._m = tabs["hyst_m_V"].tolist()
        self.tau2 = _per_temp(params, "tau2_s", 100.0, nt)
        self.gamma = _per_temp(params, "hyst_gamma", 0.0, nt)
        self.m0 = _per_temp(params, "hyst_m0_V", 0.0, nt)
        self.k_r0 = _per_temp(params, "r0_k_ohm_per_A", 0.0, nt)
        self.i_eps = float(params.get("hyst_i_eps_A", 0.05))
        self.n_rc = int(params.get("n_rc", 2)) if use_rc else 0
        self._ea_r = float(params.get("activation_energy_J_per_mol", 0.0)) / (
            GAS_CONSTANT_J_PER_MOL_K
        )
        self._hyst = use_hysteresis and any(g > 0 for g in self.gamma)

    # ------------------------------------------------------------------ scalar pieces
    def _tseg(self, temp: float) -> tuple[int, float, float, float]:
        """(j, weight in 1/T, weight in T, ln-factor beyond the table edge) at ``temp``."""
        tg = self.tg
        x = 1.0 / (temp + KELVIN)
        if temp <= tg[0]:
            return 0, 0.0, 0.0, self._ea_r * (x - self.inv_tk[0])
        if temp >= tg[-1]:
            return len(tg) - 2, 1.0, 1.0, self._ea_r * (x - self.inv_tk[-1])
        j = bisect_right(tg, temp) - 1
        w = (x - self.inv_tk[j]) / (self.inv_tk[j + 1] - self.inv_tk[j])
        return j, w, (temp - tg[j]) / (tg[j + 1] - tg[j]), 0.0

    def capacity_at(self, temp: float) -> float:
        """C/20 capacity [Ah] at the cell temperature ``temp`` [°C] (linear in the measured
        temperature of the C/20 tests, held beyond them)."""
        return float(np.interp(temp, self.capacity_T, self.capacity_Ah))

    def ocv(self, soc: float, temp: float) -> float:
        """Open-circuit voltage [V] at (soc, temp)."""
        j, _, wl, _ = self._tseg(temp)
        return self._ocv_at(soc, j, wl)

    def _ocv_at(self, soc: float, j: int, wl: float) -> float:
        u = (soc - self._o0) / self._dso
        if u <= 0.0:
            k, f = 0, 0.0
        elif u >= self._no - 1:
            k, f = self._no - 2, 1.0
        else:
            k = int(u)
            f = u - k
        a, b = self._ocv[j], self._ocv[j + 1]
        lo = a[k] + f * (a[k + 1] - a[k])
        return lo + wl * (b[k] + f * (b[k + 1] - b[k]) - lo)

    def lookup(self, soc: float, temp: float):
        """Parameters at (soc, temp): (R0 without the |I| term, k, R1, τ1, R2, τ2, M, M0, γ,
        j, wl) with R in Ω, τ in s, M and M0 in V."""
        j, w, wl, lx = self._tseg(temp)
        u = (soc - self._s0) / self._ds
        if u <= 0.0:
            k, f = 0, 0.0
        elif u >= self._ns - 1:
            k, f = self._ns - 2, 1.0
        else:
            k = int(u)
            f = u - k

        jp, k1 = j + 1, k + 1
        ex = math.exp(lx) if lx else 1.0
        a, b = self._ln_r0[j], self._ln_r0[jp]
        lo = a[k] + f * (a[k1] - a[k])
        r0 = math.exp(lo + w * (b[k] + f * (b[k1] - b[k]) - lo)) * ex
        a, b = self._ln_r1[j], self._ln_r1[jp]
        lo = a[k] + f * (a[k1] - a[k])
        r1 = math.exp(lo + w * (b[k] + f * (b[k1] - b[k]) - lo)) * ex
        a, b = self._ln_r2[j], self._ln_r2[jp]
        lo = a[k] + f * (a[k1] - a[k])
        r2 = math.exp(lo + w * (b[k] + f * (b[k1] - b[k]) - lo)) * ex
        a, b = self._m[j], self._m[jp]
        lo = a[k] + f * (a[k1] - a[k])
        m = lo + wl * (b[k] + f * (b[k1] - b[k]) - lo)
        kr, t1, t2, m0, g = self.k_r0, self.tau1, self.tau2, self.m0, self.gamma
        return (
            r0,
            (kr[j] + w * (kr[jp] - kr[j])) * ex,
            r1,
            t1[j] + wl * (t1[jp] - t1[j]),
            r2,
            t2[j] + wl * (t2[jp] - t2[j]),
            m,
            m0[j] + wl * (m0[jp] - m0[j]),
            g[j] + wl * (g[jp] - g[j]),
            j,
            wl,
        )

    # ------------------------------------------------------------------ the step
    def step(
        self,
        state: CellState,
        current_A: float,
        dt_s: float,
        ambient_C: float,
        capacity_Ah: float,
        lk=None,
    ) -> tuple[CellState, float, float]:
        """One ZOH step; returns (new state, terminal voltage [V], heat [W]). ``lk``: the
        :meth:`lookup` at the state (saves computing it twice). Pure."""
        soc, v1, v2, h, s, tc = state
        r0, kr, r1, tau1, r2, tau2, m, m0, g, j, wl = lk or self.lookup(soc, tc)
        i = current_A
        ai = -i if i < 0.0 else i
        if kr != 0.0:
            r0 = max(r0 + kr * ai, 0.2 * r0)
        soc_n = soc - i * dt_s / (3600.0 * capacity_Ah)
        if self.n_rc >= 1:
            a1 = math.exp(-dt_s / tau1)
            v1 = v1 * a1 + r1 * i * (1.0 - a1)
        if self.n_rc >= 2:
            a2 = math.exp(-dt_s / tau2)
            v2 = v2 * a2 + r2 * i * (1.0 - a2)
        hyst = 0.0
        if self._hyst:
            if g > 0.0:
                e = math.exp(-ai * g * dt_s / (3600.0 * capacity_Ah))
                h = h * e - (1.0 - e) * (1.0 if i > 0.0 else (-1.0 if i < 0.0 else 0.0))
            if ai > self.i_eps:
                s = -1.0 if i > 0.0 else 1.0
            hyst = m * h + m0 * s
        v = self._ocv_at(soc_n, j, wl) + hyst - r0 * i - v1 - v2
        p = r0 * i * i if self.heat == "joule" else i * (r0 * i + v1 + v2)
        tinf = ambient_C + self.r_th * p
        tc = tinf + (tc - tinf) * math.exp(-dt_s / (self.r_th * self.c_th))
        return (soc_n, v1, v2, h, s, tc), v, p

    def hysteresis_V(self, state: CellState, lk) -> float:
        """The hysteresis voltage M h + M0 s [V] of a state."""
        if not self._hyst:
            return 0.0
        return lk[6] * state[3] + lk[7] * state[4]

    # ------------------------------------------------------------------ vectorised tables
    def table(self, name: str, soc, temperature_C) -> np.ndarray:
        """``name`` in ocv_V, r0_ohm, r1_ohm, r2_ohm, tau1_s, tau2_s at arrays (broadcast), by
        the same rules as :meth:`lookup` and :meth:`ocv` (R0 without its |I| term)."""
        soc, temp = np.broadcast_arrays(np.asarray(soc, float), np.asarray(temperature_C, float))
        tg = np.asarray(self.tg)
        inv = 1.0 / (temp + KELVIN)
        inv_g = np.asarray(self.inv_tk)
        tc = np.clip(temp, tg[0], tg[-1])
        j = np.clip(np.searchsorted(tg, tc, side="right") - 1, 0, tg.size - 2)
        wl = (tc - tg[j]) / (tg[j + 1] - tg[j])
        w = np.clip((inv - inv_g[j]) / (inv_g[j + 1] - inv_g[j]), 0.0, 1.0)
        lx = np.where(
            temp <= tg[0],
            self._ea_r * (inv - inv_g[0]),
            np.where(temp >= tg[-1], self._ea_r * (inv - inv_g[-1]), 0.0),
        )
        if name in ("tau1_s", "tau2_s"):
            v = np.asarray(self.tau1 if name == "tau1_s" else self.tau2)
            return v[j] + wl * (v[j + 1] - v[j])
        ocv = name == "ocv_V"
        x0, dx, n = (self._o0, self._dso, self._no) if ocv else (self._s0, self._ds, self._ns)
        u = np.clip((soc - x0) / dx, 0.0, n - 1)
        k = np.minimum(u.astype(int), n - 2)
        f = u - k
        tab = np.asarray(
            {
                "ocv_V": self._ocv,
                "r0_ohm": self._ln_r0,
                "r1_ohm": self._ln_r1,
                "r2_ohm": self._ln_r2,
            }[name]
        )
        lo = tab[j, k] + f * (tab[j, k + 1] - tab[j, k])
        hi = tab[j + 1, k] + f * (tab[j + 1, k + 1] - tab[j + 1, k])
        if ocv:
            return lo + wl * (hi - lo)
        return np.exp(lo + w * (hi - lo) + lx)
