"""Identify the plant's cell model (``nodes.plant.cell_model``) from the LG 18650HG2 tests.

Data: Kollmeyer, P., Vidal, C., Naguib, M., Skells, M.: "LG 18650HG2 Li-ion Battery Data and
Example Deep Neural Network xEV SOC Estimator Script", Mendeley Data, doi:10.17632/cp3473x7xv.3,
McMaster University.

    python -m nodes.plant.identify --data ../shared/data/lg_hg2 \
        --out nodes/plant/data/cell_model.json

Procedure (positive current = discharge; the files' sign is flipped on load):

1. OCV(SOC, T): the C/20 discharge (SOC = 1 − Ah / Q_C20) shifted, point by point, onto the
   end-of-rest voltages of the HPPC test's long rests (true open-circuit points at ~10 SOC
   levels; the shift is interpolated linearly in SOC and held beyond the last rest), made
   monotonic.
2. Electrical parameters, per temperature: R0, R1, R2 and the hysteresis M on a 0.05 SOC grid,
   and τ1, τ2, γ, M0 and the current dependence k of R0. For fixed (τ1, τ2, γ) the terminal
   voltage is linear in the tables (the RC states are exact ZOH filters of R(soc) I, with the SOC
   coulomb-counted and the measured temperature), so the fit is a variable-projection problem:
   ``scipy.optimize.least_squares`` over log(τ1, τ2, γ) and, inside, a bounded linear least
   squares (``scipy.optimize.lsq_linear``) with a second-difference smoothness penalty along SOC.
   Resistances are referred to the table temperature with an Arrhenius factor from the measured
   cell temperature (Ea fitted to the HPPC R0).
   * HPPC (all six temperatures): the first guess, and the only data at −20, −10, 0, 40 °C.
   * Drive cycles, the fit set :data:`FIT_CYCLES` (25 °C UDDS, LA92, Mixed1; 10 °C UDDS, HWFET):
     the tables at 25 and 10 °C. :data:`HELD_OUT` cycles are never used here.
   * Other temperatures: their HPPC tables times the drive/HPPC ratio of the nearest
     drive-cycle temperature.
3. Thermal: ``C_th dT/dt = P − (T − T_amb)/R_th``, P = I (R0 I + v1 + v2), T_amb = the first
   measured temperature of the run; (R_th, C_th) by ``least_squares`` on the measured
   temperatures of the fit cycles, P from the identified electrical model.

``--structure`` picks another of the compared structures (:data:`STRUCTS`); the choice of the
shipped one, by the error on the held-out cycles, is in docs/plant.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, lsq_linear

from nodes.plant.cell_model import GAS_CONSTANT_J_PER_MOL_K as R_GAS
from nodes.plant.cell_model import KELVIN, CellModel
from nodes.plant.derive_tables import CITATION, fit_arrhenius
from nodes.plant.derive_tables import TEMPERATURE_DIRS as TEMPS

SOC_GRID = np.round(np.linspace(0.0, 1.0, 21), 10)
OCV_GRID = np.round(np.linspace(0.0, 1.0, 101), 10)
FIT_CYCLES = {25.0: ["551_UDDS", "551_LA92", "551_Mixed1"], 10.0: ["576_UDDS", "576_HWFET"]}
HELD_OUT = {25.0: ["551_US06", "551_Mixed2"], 10.0: ["567_US06"]}
SMOOTH = 2.0  # second-difference penalty weight (per sqrt(sample))
I_EPS = 0.05  # A, zero-state hysteresis sign dead band

# structures: which linear groups and nonlinear params are used
STRUCTS = {
    "1rc": dict(n_rc=1, hyst=False, r0c=False),
    "2rc": dict(n_rc=2, hyst=False, r0c=False),
    "2rc_h": dict(n_rc=2, hyst=True, r0c=False),
    "2rc_h_r0dir": dict(n_rc=2, hyst=True, r0c=True),
    "2rc_h_r0i": dict(n_rc=2, hyst=True, r0c=False, r0i=True),  # R0 + k |I|
}


# ----------------------------------------------------------------------------- loading
def _load_raw(path: Path) -> dict:
    """Time, V, I (positive = discharge), T, Capacity of a raw test file; drive cycles also
    the SOC reference (the cumulative capacity too, which ``nodes.dataset`` does not read)."""
    with open(path) as fh:
        head = fh.readline().strip().split(",")
    cols = [
        head.index(c)
        for c in ("Time [s]", "Voltage [V]", "Current [A]", "Temperature [degC]", "Capacity [Ah]")
    ]
    extra = [head.index(c) for c in ("SOC [-]", "Cumulative_Capacity_Ah") if c in head]
    a = np.genfromtxt(path, delimiter=",", skip_header=1, usecols=cols + extra)
    d = {"t": a[:, 0], "v": a[:, 1], "i": -a[:, 2], "T": a[:, 3], "q": a[:, 4]}
    if extra:
        d["soc_ref"], d["cc"] = a[:, 5], a[:, 6]
    keep = np.concatenate([[True], np.diff(d["t"]) > 1e-6])  # drop duplicate time stamps
    return {k: v[keep] for k, v in d.items()}


def char_files(data: Path, name: str):
    """The C/20 discharge and HPPC tests of ``data/characterization/<name>``; FileNotFoundError
    naming the folder and the file pattern missing there."""
    folder = data / "characterization" / name
    found = []
    for pattern in ("*C20DisCh_parsed.csv", "*HPPC_parsed.csv"):
        hits = sorted(folder.glob(pattern))
        if not hits:
            raise FileNotFoundError(
                f"--data {data}: no {pattern} in {folder} (the LG HG2 folder has "
                "characterization/ and drive_cycles/)"
            )
        found.append(_load_raw(hits[0]))
    return tuple(found)


def cycle_path(data: Path, temp: float, stem: str) -> Path:
    return (
        data / "drive_cycles" / ("25degC" if temp == 25.0 else "10degC") / f"{stem}_processed.csv"
    )


# ----------------------------------------------------------------------------- OCV
def hppc_rests(h: dict, q_c20: float, min_s: float = 1800.0):
    """(soc, V) at the end of every >= 30 min zero-current rest of the discharge part."""
    z = np.abs(h["i"]) < 1e-3
    edges = np.flatnonzero(np.diff(z.astype(int)) != 0)
    st, en = np.concatenate([[0], edges + 1]), np.concatenate([edges, [len(z) - 1]])
    kmin = int(np.argmin(h["q"]))
    pts = [
        (1.0 + h["q"][e] / q_c20, h["v"][e])
        for s, e in zip(st, en, strict=True)
        if z[s] and h["t"][e] - h["t"][s] > min_s and e <= kmin + 1
    ]
    return np.array(pts)


def make_monotonic(y, step=1e-4):
    y = np.array(y, float)
    for j in range(1, len(y)):
        y[j] = max(y[j], y[j - 1] + step)
    return y


def ocv_curve(c20: dict, h: dict):
    """(OCV on OCV_GRID, Q_C20 [Ah], rest points) at one temperature."""
    k_end = int(np.argmin(c20["v"]))
    q_c20 = float(-c20["q"][k_end])
    m = np.zeros(len(c20["v"]), bool)
    m[: k_end + 1] = c20["i"][: k_end + 1] > 0.05
    soc = 1.0 + c20["q"][m] / q_c20
    o = np.argsort(soc)
    v_c20 = np.interp(OCV_GRID, soc[o], c20["v"][m][o])
    rest = hppc_rests(h, q_c20)
    rest = rest[(rest[:, 0] > 0.0) & (rest[:, 0] < 1.0)]
    shift_pts = rest[:, 1] - np.interp(rest[:, 0], soc[o], c20["v"][m][o])
    r = np.argsort(rest[:, 0])
    shift = np.interp(OCV_GRID, rest[r, 0], shift_pts[r])  # held beyond the end points
    return make_monotonic(v_c20 + shift), q_c20, rest


# ----------------------------------------------------------------------------- regressors
def hat(soc, grid=SOC_GRID):
    """(n, len(grid)) linear-interpolation weights, clamped at the ends."""
    ds = grid[1] - grid[0]
    u = np.clip((soc - grid[0]) / ds, 0.0, len(grid) - 1 - 1e-12)
    k = np.floor(u).astype(int)
    f = u - k
    w = np.zeros((len(soc), len(grid)))
    w[np.arange(len(soc)), k] = 1.0 - f
    w[np.arange(len(soc)), k + 1] = f
    return w


def lin_filter(log_a, u, chunk=400.0):
    """x_k = a_k x_{k-1} + (1 - a_k) u_k, x_0 = 0 (u: (n,) or (n, m)), vectorised in chunks."""
    u = np.asarray(u, float)
    n = len(log_a)
    out = np.empty_like(u)
    x = np.zeros(u.shape[1:])
    b = -np.expm1(log_a)
    L = np.cumsum(-log_a)
    s = 0
    while s < n:
        e = int(np.searchsorted(L, L[s] + chunk, side="right"))
        e = max(e, s + 1)
        dcum = L[s:e] - L[s] - log_a[s]  # decay since the end of sample s-1
        g = np.exp(dcum)
        gb = g * b[s:e]
        acc = np.cumsum((gb[:, None] * u[s:e]) if u.ndim > 1 else gb * u[s:e], axis=0)
        gi = np.exp(-dcum)
        out[s:e] = (gi[:, None] if u.ndim > 1 else gi) * (x + acc)
        x = out[e - 1]
        s = e
    return out


def prep_run(d: dict, q_ah: float, soc0: float, t_ref: float, ea: float, ocv_fn):
    """Samples 1..n-1 of a run with start-of-step soc/T (what the simulator uses)."""
    t, i, T = d["t"], d["i"], d["T"]
    dt = np.diff(t)
    soc = soc0 - np.concatenate([[0.0], np.cumsum(i[1:] * dt)]) / (3600.0 * q_ah)
    s_prev, T_prev = soc[:-1], T[:-1]
    arr = np.exp(ea / R_GAS * (1.0 / (T_prev + KELVIN) - 1.0 / (t_ref + KELVIN)))
    ik = i[1:]
    sg = np.zeros(len(ik))  # zero-state sign (held in the dead band)
    last = 0.0
    for k, x in enumerate(ik):
        if abs(x) > I_EPS:
            last = -1.0 if x > 0 else 1.0
        sg[k] = last
    return {
        "dt": dt,
        "i": ik,
        "w": hat(s_prev),
        "arr": arr,
        "sg": sg,
        "q": q_ah,
        "y": d["v"][1:] - ocv_fn(soc[1:], T_prev),
        "soc": soc,
    }


def design(runs, struct, theta):
    """Stacked regressor matrix A, target y; theta = (tau1, tau2, gamma) as needed."""
    st = STRUCTS[struct]
    blocks, ys = [], []
    for r in runs:
        i, w, arr = r["i"], r["w"], r["arr"]
        iw = (i * arr)[:, None] * w
        cols = []
        if st["r0c"]:
            cols += [-iw * (i >= 0)[:, None], -iw * (i < 0)[:, None]]
        else:
            cols += [-iw]
        cols.append(-lin_filter(-r["dt"] / theta[0], iw))
        if st["n_rc"] >= 2:
            cols.append(-lin_filter(-r["dt"] / theta[1], iw))
        if st["hyst"]:
            g = theta[st["n_rc"]]
            hst = lin_filter(-np.abs(i) * g * r["dt"] / (3600.0 * r["q"]), -np.sign(i))
            cols.append(hst[:, None] * w)
            cols.append(r["sg"][:, None])
        if st.get("r0i"):
            cols.append(-(i * np.abs(i) * arr)[:, None])
        blocks.append(np.hstack(cols))
        ys.append(r["y"])
    return np.vstack(blocks), np.concatenate(ys)


def groups(struct):
    st = STRUCTS[struct]
    names = ["r0"] + (["r0c"] if st["r0c"] else []) + ["r1"] + (["r2"] if st["n_rc"] >= 2 else [])
    names += ["m"] if st["hyst"] else []
    return names  # each has len(SOC_GRID) knots; hysteresis adds scalar m0 at the end


def penalty(struct, n_samples):
    ng, ns = len(groups(struct)), len(SOC_GRID)
    d2 = np.diff(np.eye(ns), 2, axis=0)
    p = np.zeros(
        (
            ng * (ns - 2),
            ng * ns
            + (1 if STRUCTS[struct]["hyst"] else 0)
            + (1 if STRUCTS[struct].get("r0i") else 0),
        )
    )
    for g in range(ng):
        p[g * (ns - 2) : (g + 1) * (ns - 2), g * ns : (g + 1) * ns] = d2
    return SMOOTH * np.sqrt(n_samples) * p


def solve_linear(A, y, struct):
    P = penalty(struct, len(y))
    ns = len(SOC_GRID)
    lo = np.full(A.shape[1], 0.0)
    hi = np.full(A.shape[1], 1.0)
    e = len(A[0]) - (1 if STRUCTS[struct].get("r0i") else 0)  # end of the hysteresis block
    if STRUCTS[struct]["hyst"]:
        lo[e - 1 - ns : e - 1], hi[e - 1 - ns : e - 1] = 0.0, 0.2  # M >= 0
        lo[e - 1], hi[e - 1] = -0.05, 0.05  # M0
    if STRUCTS[struct].get("r0i"):
        lo[-1], hi[-1] = -2e-3, 2e-3  # dR0/d|I| [ohm/A]
    res = lsq_linear(
        np.vstack([A, P]), np.concatenate([y, np.zeros(len(P))]), bounds=(lo, hi), method="bvls"
    )
    return res.x


def fit_runs(runs, struct, theta0):
    """Variable projection: least_squares over log(theta), lsq_linear inside."""
    st = STRUCTS[struct]
    n_nl = st["n_rc"] + (1 if st["hyst"] else 0)
    th0 = np.log(np.asarray(theta0[:n_nl], float))
    lo = np.log([0.2, 10.0, 1.0][:n_nl]) if st["n_rc"] >= 2 else np.log([0.2, 1.0][:n_nl])
    hi = (
        np.log([30.0, 3000.0, 2000.0][:n_nl])
        if st["n_rc"] >= 2
        else np.log([3000.0, 2000.0][:n_nl])
    )
    th0 = np.clip(th0, lo + 1e-6, hi - 1e-6)
    cache = {}

    def resid(lt):
        A, y = design(runs, struct, np.exp(lt))
        x = solve_linear(A, y, struct)
        cache[tuple(lt)] = x
        return A @ x - y

    sol = least_squares(
        resid, th0, bounds=(lo, hi), diff_step=0.02, x_scale=1.0, xtol=1e-4, ftol=1e-6, max_nfev=40
    )
    theta = np.exp(sol.x)
    x = cache.get(tuple(sol.x))
    if x is None:
        A, y = design(runs, struct, theta)
        x = solve_linear(A, y, struct)
    return unpack(struct, theta, x), float(np.sqrt(np.mean(sol.fun**2)))


def unpack(struct, theta, x):
    st, ns = STRUCTS[struct], len(SOC_GRID)
    out = {}
    for gi, g in enumerate(groups(struct)):
        out[g] = x[gi * ns : (gi + 1) * ns]
    out["tau1"] = float(theta[0])
    if st["n_rc"] >= 2:
        out["tau2"] = float(theta[1])
    e = len(x) - (1 if st.get("r0i") else 0)
    if st["hyst"]:
        out["gamma"] = float(theta[st["n_rc"]])
        out["m0"] = float(x[e - 1])
    if st.get("r0i"):
        out["k_r0"] = float(x[-1])
    return out


# ----------------------------------------------------------------------------- HPPC runs
def hppc_run(h: dict, q_c20: float):
    """Discharge part of the HPPC test (stop after the last rest, before any warm-up/recharge),
    with long zero-current stretches thinned to ~1 s samples (exact for ZOH at I = 0)."""
    kmin = int(np.argmin(h["q"]))
    z = np.abs(h["i"]) < 1e-3
    e = kmin
    while e + 1 < len(z) and z[e + 1] and h["t"][e + 1] - h["t"][kmin] < 3700:
        e += 1
    T0 = h["T"][0]
    ok = np.abs(h["T"][: e + 1] - T0) < 4.0
    e = int(np.flatnonzero(ok)[-1]) if not ok.all() else e
    d = {k: v[: e + 1] for k, v in h.items()}
    # thinning: keep a sample if it or a neighbour carries current, or every ~1 s in rests
    i = d["i"]
    nz = np.abs(i) >= 1e-3
    near = nz | np.roll(nz, 1) | np.roll(nz, -1)
    tt = d["t"]
    grid_keep = np.concatenate([[True], np.floor(tt[1:]) != np.floor(tt[:-1])])
    keep = near | grid_keep
    keep[0] = keep[-1] = True
    # a kept zero-current sample after dropped ones must have I = 0 over the merged step: true
    dd = {k: v[keep] for k, v in d.items()}
    return dd


# ----------------------------------------------------------------------------- thermal
def thermal_sim(t, p, T0, t_amb, rth, cth):
    dt = np.diff(t)
    a = np.exp(-dt / (rth * cth))
    tinf = t_amb + rth * p
    out = np.empty(len(t))
    x = T0
    out[0] = x
    for k in range(1, len(t)):
        x = tinf[k - 1] + (x - tinf[k - 1]) * a[k - 1]
        out[k] = x
    return out


def fit_thermal(items):
    """items: (t, P[1:], T_meas, T_amb). least_squares over log(R_th, C_th)."""

    def resid(lp):
        rth, cth = np.exp(lp)
        return np.concatenate(
            [thermal_sim(t, p, Tm[0], ta, rth, cth) - Tm for t, p, Tm, ta in items]
        )

    sol = least_squares(
        resid,
        np.log([5.0, 50.0]),
        bounds=(np.log([0.3, 5.0]), np.log([100.0, 2000.0])),
        x_scale=1.0,
        diff_step=1e-3,
    )
    rth, cth = np.exp(sol.x)
    return float(rth), float(cth), float(np.sqrt(np.mean(sol.fun**2)))


# ----------------------------------------------------------------------------- pipeline
class Ocv:
    def __init__(self, temps, tables):
        self.temps = np.asarray(temps, float)
        self.tab = np.asarray(tables, float)

    def __call__(self, soc, T):
        soc = np.clip(soc, 0.0, 1.0)
        T = np.clip(T, self.temps[0], self.temps[-1])
        j = np.clip(np.searchsorted(self.temps, T, side="right") - 1, 0, len(self.temps) - 2)
        wl = (T - self.temps[j]) / (self.temps[j + 1] - self.temps[j])
        u = soc / (OCV_GRID[1] - OCV_GRID[0])
        k = np.clip(np.floor(u).astype(int), 0, len(OCV_GRID) - 2)
        f = u - k
        a = self.tab[j, k] + f * (self.tab[j, k + 1] - self.tab[j, k])
        b = self.tab[j + 1, k] + f * (self.tab[j + 1, k + 1] - self.tab[j + 1, k])
        return (1 - wl) * a + wl * b


def characterise(data: Path):
    temps, ocvs, caps, hppcs, r0s, cap_temps = [], [], [], {}, [], []
    for name, temp in sorted(TEMPS.items(), key=lambda kv: kv[1]):
        c20, h = char_files(data, name)
        ocv, q, _rest = ocv_curve(c20, h)
        temps.append(temp)
        ocvs.append(ocv)
        caps.append(q)
        cap_temps.append(round(float(np.median(c20["T"][c20["i"] > 0.05])), 2))
        hppcs[temp] = hppc_run(h, q)
        r0s.append(hppc_r0(hppcs[temp]))
    ea, _ = fit_arrhenius(np.asarray(temps), np.asarray(r0s))
    return temps, Ocv(temps, ocvs), caps, hppcs, ea, cap_temps


def hppc_r0(h):
    """Median instantaneous dV/dI at discharge-pulse starts (>= 2 A steps from rest)."""
    i, v = h["i"], h["v"]
    k = np.flatnonzero((np.abs(i[:-1]) < 1e-3) & (i[1:] > 2.0))
    return float(np.median((v[k] - v[k + 1]) / (i[k + 1] - i[k])))


def drive_runs(data, temp, stems, ocv, caps, temps, ea):
    q = caps[temps.index(temp)]
    runs, raw = [], []
    for s in stems:
        d = _load_raw(cycle_path(data, temp, s))
        soc0 = min(1.0, float(d["soc_ref"][0]))
        runs.append(prep_run(d, q, soc0, temp, ea, ocv))
        d["q_model"] = q
        raw.append(d)
    return runs, raw


def to_params(temps, ocv, caps, ea, per_t, struct, thermal):
    st = STRUCTS[struct]
    p = {
        "source": CITATION,
        "structure": struct,
        "n_rc": st["n_rc"],
        "current_sign": "positive = discharge",
        "temperature_grid_C": list(temps),
        "soc_grid": SOC_GRID.tolist(),
        "ocv_soc_grid": OCV_GRID.tolist(),
        "ocv_V": np.round(ocv.tab, 6).tolist(),
        "capacity_Ah": [round(c, 5) for c in caps],
        "activation_energy_J_per_mol": round(ea, 1),
        "r0_ohm": [],
        "r1_ohm": [],
        "tau1_s": [],
        "hyst_i_eps_A": I_EPS,
        "thermal": thermal,
    }
    keys = ["r0", "r1"] + (["r2"] if st["n_rc"] >= 2 else []) + (["r0c"] if st["r0c"] else [])
    keys += ["m"] if st["hyst"] else []
    names = {"r0": "r0_ohm", "r1": "r1_ohm", "r2": "r2_ohm", "r0c": "r0c_ohm", "m": "hyst_m_V"}
    for k in keys:
        p[names[k]] = [
            np.round(np.maximum(per_t[T][k], 1e-6 if k != "m" else 0.0), 7).tolist() for T in temps
        ]
    p["tau1_s"] = [round(per_t[T]["tau1"], 4) for T in temps]
    if st["n_rc"] >= 2:
        p["tau2_s"] = [round(per_t[T]["tau2"], 3) for T in temps]
    if st["hyst"]:
        p["hyst_gamma"] = [round(per_t[T]["gamma"], 3) for T in temps]
        p["hyst_m0_V"] = [round(per_t[T]["m0"], 6) for T in temps]
    if st.get("r0i"):
        p["r0_k_ohm_per_A"] = [round(per_t[T]["k_r0"], 8) for T in temps]
    return p


def correct_other_temps(temps, hppc_fit, drive_fit, struct):
    """Tables at temperatures without drive cycles: HPPC tables x drive/HPPC ratio of the
    nearest drive temperature (SOC-median over 0.1..0.9 for tables)."""
    mid = (SOC_GRID >= 0.1) & (SOC_GRID <= 0.9)
    out = {}
    for T in temps:
        if T in drive_fit:
            out[T] = drive_fit[T]
            continue
        ref = 10.0 if T <= 10.0 else 25.0
        d, h0, h = drive_fit[ref], hppc_fit[ref], hppc_fit[T]
        o = {}
        for k, v in h.items():
            if isinstance(v, np.ndarray):
                if k == "m":  # hysteresis: not resolved by HPPC pulses, keep drive value
                    o[k] = d[k].copy()
                else:
                    ratio = np.median(d[k][mid] / np.maximum(h0[k][mid], 1e-6))
                    o[k] = v * ratio
            elif k in ("gamma", "m0"):
                o[k] = d[k]
            elif k == "k_r0":  # HPPC value (pulses up to 18 A resolve it), scaled like R0
                o[k] = v * np.median(d["r0"][mid] / np.maximum(h0["r0"][mid], 1e-6))
            else:
                o[k] = v * d[k] / h0[k]
        out[T] = o
    return out


def identify(data: Path, struct: str = "2rc_h_r0i", log=None):
    """The cell model dict (see ``nodes/plant/data/cell_model.json``) and the raw fits."""
    log = log or (lambda text: logging.getLogger(__name__).info("%s", text))
    temps, ocv, caps, hppcs, ea, cap_temps = characterise(data)
    log(f"Ea(R0, HPPC) = {ea / 1000:.1f} kJ/mol; Q_C20 = {np.round(caps, 4).tolist()}")
    theta0 = (2.0, 60.0, 50.0) if STRUCTS[struct]["n_rc"] >= 2 else (10.0, 50.0)
    hppc_fit = {}
    for T in temps:
        h = hppcs[T]
        run = prep_run(h, caps[temps.index(T)], 1.0, T, ea, ocv)
        hppc_fit[T], rms = fit_runs([run], struct, theta0)
        log(
            f"HPPC {T:5.1f} degC: rms {1e3 * rms:.1f} mV  tau {hppc_fit[T]['tau1']:.2f}"
            f"/{hppc_fit[T].get('tau2', 0):.1f} s"
        )
    drive_fit, fit_raw = {}, []
    for T, stems in FIT_CYCLES.items():
        runs, raw = drive_runs(data, T, stems, ocv, caps, temps, ea)
        drive_fit[T], rms = fit_runs(runs, struct, theta0)
        fit_raw += [(T, d) for d in raw]
        log(
            f"drive {T:4.1f} degC: rms {1e3 * rms:.1f} mV  tau {drive_fit[T]['tau1']:.2f}"
            f"/{drive_fit[T].get('tau2', 0):.1f} s"
        )
    per_t = correct_other_temps(temps, hppc_fit, drive_fit, struct)
    p = to_params(
        temps,
        ocv,
        caps,
        ea,
        per_t,
        struct,
        {"r_th_K_per_W": 10.0, "c_th_J_per_K": 50.0, "heat": "bernardi"},
    )
    p["capacity_temperature_C"] = cap_temps
    # thermal from the fit cycles with the electrical model run on the measured temperature
    cell = CellModel(p)
    items = []
    for _T, d in fit_raw:
        ploss = run_losses(cell, d)
        items.append((d["t"], ploss, d["T"], float(d["T"][0])))
    rth, cth, trms = fit_thermal(items)
    p["thermal"] = {
        "r_th_K_per_W": round(rth, 4),
        "c_th_J_per_K": round(cth, 3),
        "tau_th_s": round(rth * cth, 1),
        "heat": "bernardi",
        "t_amb": "first measured temperature of the run",
        "fit_rms_K": round(trms, 4),
    }
    log(f"thermal: R_th {rth:.2f} K/W, C_th {cth:.1f} J/K, tau {rth * cth:.0f} s, rms {trms:.3f} K")
    return p, dict(hppc=hppc_fit, drive=drive_fit)


def run_losses(cell: CellModel, d: dict) -> np.ndarray:
    """Heat per step [W] of the electrical model run on the measured temperature."""
    state = (min(1.0, float(d["soc_ref"][0])), 0.0, 0.0, 0.0, 0.0, float(d["T"][0]))
    q = d["q_model"]
    t, i, tm = d["t"].tolist(), d["i"].tolist(), d["T"].tolist()
    ta = tm[0]
    pl = [0.0] * (len(t) - 1)
    for k in range(1, len(t)):
        state = state[:5] + (tm[k - 1],)
        state, _v, pl[k - 1] = cell.step(state, i[k], t[k] - t[k - 1], ta, q)
    return np.array(pl)


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m nodes.plant.identify", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument(
        "--data",
        type=Path,
        required=True,
        help="LG HG2 folder (has characterization/ and drive_cycles/)",
    )
    ap.add_argument("--out", type=Path, required=True, help="cell model to write (.json)")
    ap.add_argument(
        "--structure",
        default="2rc_h_r0i",
        choices=sorted(STRUCTS),
        help="model structure (default: 2rc_h_r0i, the shipped one)",
    )
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from nodes.errors import UserError
    from nodes.runtime import check_output_file

    try:  # before the identification, which takes a minute
        check_output_file(a.out, f"bad --out {str(a.out)!r}", suffix=".json")
        if not a.data.is_dir():
            raise UserError(f"bad --data {str(a.data)!r}: not a folder")
        p, _ = identify(a.data, a.structure)
        a.out.write_text(json.dumps(p, indent=1) + "\n")
    except (UserError, OSError) as exc:
        ap.error(str(exc))
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
