"""Temperature augmentation of a training record from the cell characterisation tables.

The training record covers cell temperature and SOC along one path only (the pack warms as it
is discharged), so a network with a temperature input would learn temperature as a proxy of SOC
and extrapolate badly elsewhere (cool pack at mid SOC, for example). Each augmented copy shifts
the cell temperature by a slowly varying offset and moves the terminal voltage by what the
pack's OCV(SOC, T) and R0(SOC, T) tables say that shift does::

    T' = max(T + ΔT(t), T_min)
    V' = V + OCV(soc, T') − OCV(soc, T) − (R0(soc, T') − R0(soc, T))·I_true

(ΔT piecewise constant over blocks, low-pass filtered with the thermal time constant; the RC
branch is left as recorded). Current, SOC and their sensor errors are unchanged.

:func:`replay_copies` goes further: it replays chunks of the recorded true current through the
pack model itself from other initial SOC and temperature, so the same current pattern is seen at
several states of charge, with consistent RC and thermal response.
"""

from __future__ import annotations

import numpy as np

__all__ = ["temperature_copies", "replay_copies"]


def temperature_copies(
    soc,
    current_true_A,
    voltage_V,
    temperature_C,
    n_copies: int,
    rng: np.random.Generator,
    shift_C: tuple[float, float] = (-30.0, 10.0),
    block_samples: int = 3000,
    smoothing_samples: int = 2000,
    floor_C: float | None = None,
    rc: bool = True,
    dt_s: float = 0.1,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n_copies`` augmented ``(voltage_V, temperature_C)`` series, each shape (n,).

    ``floor_C``: lowest temperature produced (default: the record's minimum, the ambient).
    ``rc``: also move V by the temperature change of the RC-branch voltage; ``dt_s`` [s]: the
    record's sample period (for the RC branch).
    """
    from nodes.plant.pack import default_pack_params, ocv_V, r0_ohm, r1_ohm, tau1_s

    def v_rc(temp_C: np.ndarray) -> np.ndarray:
        a = np.exp(-dt_s / tau1_s(params, soc_c, temp_C))
        b = r1_ohm(params, soc_c, temp_C) * cur * (1.0 - a)
        out_v = np.empty(n)
        acc = 0.0
        for k, (ak, bk) in enumerate(zip(a.tolist(), b.tolist(), strict=True)):
            acc = ak * acc + bk
            out_v[k] = acc
        return out_v

    params = default_pack_params()
    soc = np.asarray(soc, dtype=np.float64)
    cur = np.asarray(current_true_A, dtype=np.float64)
    v = np.asarray(voltage_V, dtype=np.float64)
    temp = np.asarray(temperature_C, dtype=np.float64)
    n = soc.size
    floor = float(temp.min()) if floor_C is None else float(floor_C)
    soc_c = np.clip(soc, 0.0, 1.0)
    ocv0 = ocv_V(params, soc_c, temp)
    r00 = r0_ohm(params, soc_c, temp)
    rc0 = v_rc(temp) if rc else None
    a = np.exp(-1.0 / smoothing_samples)
    out = []
    for _ in range(n_copies):
        n_blocks = n // block_samples + 1
        step = np.repeat(rng.uniform(shift_C[0], shift_C[1], n_blocks), block_samples)[:n]
        shift = np.empty(n)
        acc = step[0]
        for k, s in enumerate(step.tolist()):  # first-order lag: temperatures do not jump
            acc = a * acc + (1.0 - a) * s
            shift[k] = acc
        t2 = np.maximum(temp + shift, floor)
        v2 = v + ocv_V(params, soc_c, t2) - ocv0 - (r0_ohm(params, soc_c, t2) - r00) * cur
        if rc:
            v2 = v2 - (v_rc(t2) - rc0)
        out.append((v2, t2))
    return out


def replay_copies(
    current_true_A,
    current_A,
    n_copies: int,
    rng: np.random.Generator,
    chunk_samples: int = 12000,
    soc_range: tuple[float, float] = (0.25, 0.85),
    temperature_C0: tuple[float, float] = (25.0, 40.0),
    ambient_C: float = 25.0,
    dt_s: float = 0.1,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Chunks of the recorded current replayed through the pack from other initial states.

    Returns ``n_copies`` tuples ``(current_A, voltage_V, temperature_C, soc)`` of shape
    (chunk_samples,) (at most half the record): the sensor reading of a random chunk, and the
    pack's response to its true current from a random initial SOC (the chunk stays inside
    ``soc_range``) and cell temperature (uniform in ``temperature_C0`` [°C]); chunks that hit a
    pack limit are drawn again.
    """
    from nodes.plant.pack import PackModel, default_pack_params

    params = default_pack_params()
    cur = np.asarray(current_true_A, dtype=np.float64)
    meas = np.asarray(current_A, dtype=np.float64)
    n = cur.size
    chunk_samples = min(chunk_samples, n // 2)
    if chunk_samples < 10:
        raise ValueError(f"record of {n} samples too short to replay chunks of it")
    q = params.capacity_Ah * 3600.0
    out = []
    tries = 0
    while len(out) < n_copies:
        tries += 1
        if tries > 50 * max(n_copies, 1):
            raise ValueError(
                f"no chunk of {chunk_samples} samples of the record stays inside "
                f"the SOC range {soc_range}: use shorter chunks"
            )
        k0 = int(rng.integers(0, n - chunk_samples))
        c = cur[k0 : k0 + chunk_samples]
        dsoc = -np.cumsum(c) * dt_s / q
        lo = soc_range[0] - dsoc.min()
        hi = soc_range[1] - max(dsoc.max(), 0.0)
        if hi <= lo:
            continue
        soc0 = float(rng.uniform(lo, hi))
        t0 = float(rng.uniform(*temperature_C0))
        sim = PackModel(params, soc0, t0, ambient_C).simulate(c, dt_s)
        if sim["flags"].any():
            continue
        out.append(
            (
                meas[k0 : k0 + chunk_samples].copy(),
                sim["voltage_V"],
                sim["temperature_C"],
                sim["soc"],
            )
        )
    return out
