"""Training pipeline for the NARX SOC networks, Levenberg–Marquardt throughout.

Methods (``TrainConfig.method``):

``open-loop`` — the paper's method: teacher forcing (the fed-back SOC is the reference), all
samples divided at random 70/15/15 (MATLAB ``dividerand``), Nguyen–Widrow start, ``trainlm``.

``observer`` — teacher forcing with *matched feedback perturbation*: every sample appears twice,
once as above and once with the fed-back SOC off by δ (|δ| ≤ ``feedback_offset``, denser near 0)
and the target off by the contracted offset ``δ − c(δ)``, with

    c(δ) = δ·dt/τ + (δ − clip(δ, ±band))·dt/τ_band.

The network thus learns to pull a wrong fed-back SOC toward the truth, using V (it is the only
evidence of δ), and the closed loop is a stable observer instead of an integrator that drifts.
The band asks for a slow pull near the truth and a fast one far from it, but the networks
cannot resolve it (that needs the truth to better than the band from V): what they learn is a
pull nearly linear in δ at a least-squares average rate, ≈ 310 s with the defaults
(``soc-hil evaluate`` reports it). The loop then settles at the offset of the network's
voltage-based SOC; a slower pull lets less of that offset through in a run of 1800 s but takes
longer to recover from a wrong start (README, "accuracy against recovery"). With temperature
among the inputs, the record is extended by temperature-augmented copies (:mod:`training.augment`).

``structured`` (the default; it gives the shipped models) — the observer built into the
network's structure instead of asked of it. One hidden neuron, in its linear range, carries the
coulomb count: its input is ``(1 − k)·SOC(t−1) + a·I(t) + b`` (a, b fitted to the training
record by least squares; they say the capacity), its output weight undoes its small input
weight. The other neurons form a voltage-based SOC estimate ``s(x)`` from the inputs, weighted
``k = dt/τ`` (τ = ``loop_tau_s``) at the output, so the closed loop is exactly

    SOC(t) = SOC(t−1) − coulomb step + k·(s(x(t)) − SOC(t−1))

a linear observer that pulls an error back with time constant τ and settles at the low-frequency
error of ``s``. ``s`` is fitted by LM (trainlm) twice: pointwise to the reference SOC, then on
what the loop passes, the reference error of ``s`` filtered by the loop's first-order low-pass
(exact Jacobian: the filtered Jacobian), early-stopped on fresh augmented records. Besides the
temperature copies, ``s`` learns from chunks of the training current replayed through the pack
model from other initial SOC and temperature (:func:`training.augment.replay_copies`), so that it
sees each current pattern at several states of charge.

``closed-loop`` — ``observer``, then LM on closed-loop (parallel) residuals: the network
runs on its own output over windows of the records, half of them started from a SOC off by up
to ±``perturbation`` and scored only after ``grace_s``; exact Jacobians by forward sensitivity
(:mod:`training.closed_loop`); windows divided 70/15/15, early stop on the validation windows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.signal import lfilter

from nodes.dataset import sample_period_s
from nodes.estimator.narx import (
    NarxArchitecture,
    NarxModel,
    input_series,
    regressors,
    scale,
    unscale,
)
from nodes.metrics import soc_metrics
from training.augment import replay_copies, temperature_copies
from training.closed_loop import Windows, closed_loop, make_windows
from training.lm import LMConfig, levenberg_marquardt
from training.narx_torch import flatten, forward, jacobian_analytic, jacobian_torch, nguyen_widrow

__all__ = [
    "TrainConfig",
    "Record",
    "train_narx",
    "model_from_theta",
    "run_closed_loop",
    "file_sha256",
]

log = logging.getLogger(__name__)

METHODS = ("structured", "open-loop", "observer", "closed-loop")


@dataclass(frozen=True)
class TrainConfig:
    """Training settings; the defaults reproduce the shipped models."""

    seed: int = 0
    method: str = "structured"
    epochs: int = 3000  # LM epoch limit of the open-loop (paper) method
    warm_start_epochs: int = 0  # observer: open-loop LM epochs before the observer stage
    observer_epochs: int = 300  # LM epoch limit of the observer stage
    closed_loop_epochs: int = 30  # LM epoch limit of the closed-loop stage
    row_stride: int = 4  # observer stage: every k-th teacher-forced sample
    feedback_offset: float = 0.15  # max |δ| of the fed-back SOC [fraction]
    offset_power: float = 2.0  # δ = ±feedback_offset·u^p, u ~ U(0, 1)
    exact_weight: float = 1.0  # observer stage: weight of the unperturbed rows
    feedback_jitter: float = 0.002  # extra offset of y(t-2), … [fraction]
    tau_s: float = 1000.0  # observer time constant near the truth [s]
    band: float = 0.01  # |δ| [fraction] beyond which the fast pull acts
    tau_band_s: float = 400.0  # observer time constant of the fast pull [s]
    temperature_copies: int = 2  # temperature-augmented copies (with a temperature input)
    augment_rc: bool = False  # augmented copies also move the RC-branch voltage with T
    window: int = 9000  # closed-loop window length [samples]
    perturbation: float = 0.1  # closed-loop: max |initial SOC offset| [fraction]
    grace_s: float = 600.0  # closed-loop: unscored start of perturbed windows [s]
    score_stride: int = 5  # closed-loop: score every k-th sample of a window
    starts: int = 1  # fits from independent starts; the best closed-loop validation is kept
    select_copies: int = 2  # fresh temperature-augmented copies in that validation (with T)
    max_attempts: int = 3  # total fits at most, more than ``starts`` while the best fit is poor
    accept_mape: float = 0.02  # closed-loop MAPE on the training record that ends the retries
    jacobian: str = "analytic"  # teacher-forced Jacobian: "analytic" or "torch" (torch.func)
    loop_tau_s: float = 300.0  # structured: time constant of the loop's pull [s]
    voltage_epochs: int = 300  # structured: LM epochs of the pointwise voltage-based SOC fit
    filtered_epochs: int = 100  # structured: LM epochs on the loop-filtered error
    filter_stride: int = 10  # structured: score every k-th sample of the filtered error
    coulomb_input_gain: float = 1e-4  # structured: input weight of the coulomb neuron
    replay_copies: int = 6  # structured: chunks of the current replayed through the pack
    replay_samples: int = 12000  # structured: length of a replayed chunk [samples]
    replay_checks: int = 3  # structured: fresh replayed chunks in the early stopping
    progress: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.jacobian not in ("analytic", "torch"):
            raise ValueError(f"jacobian must be 'analytic' or 'torch', got {self.jacobian!r}")
        for name in (
            "epochs",
            "observer_epochs",
            "closed_loop_epochs",
            "temperature_copies",
            "voltage_epochs",
            "filtered_epochs",
            "replay_copies",
            "replay_checks",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)!r}")
        for name in ("row_stride", "score_stride", "filter_stride", "replay_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)!r}")
        for name in ("feedback_offset", "perturbation", "band"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)!r}")
        for name in ("tau_s", "tau_band_s", "offset_power", "loop_tau_s", "coulomb_input_gain"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.starts < 1:
            raise ValueError(f"starts must be ≥ 1, got {self.starts!r}")
        if self.max_attempts < self.starts:
            raise ValueError(
                f"max_attempts must be ≥ starts ({self.starts}), got {self.max_attempts!r}"
            )
        if not self.accept_mape > 0:
            raise ValueError(f"accept_mape must be > 0, got {self.accept_mape!r}")
        if self.window < 10:
            raise ValueError(f"window must be ≥ 10 samples, got {self.window!r}")


@dataclass(frozen=True)
class Record:
    """One training record: measured current, voltage, cell temperature; reference SOC."""

    current_A: np.ndarray
    voltage_V: np.ndarray
    temperature_C: np.ndarray
    soc: np.ndarray
    current_true_A: np.ndarray | None = None


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _split(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random 70/15/15 division of ``n`` items (MATLAB ``dividerand``)."""
    perm = rng.permutation(n)
    n_tr, n_va = round(0.70 * n), round(0.15 * n)
    return np.sort(perm[:n_tr]), np.sort(perm[n_tr : n_tr + n_va]), np.sort(perm[n_tr + n_va :])


class _Scaled:
    """A record's scaled input series and scaled reference."""

    def __init__(self, arch, model_scaling, current_A, voltage_V, temperature_C, ys, dt_s=None):
        x_min, x_max = model_scaling
        self.xs = scale(input_series(arch, current_A, voltage_V, temperature_C, dt_s), x_min, x_max)
        self.ys = ys


def _teacher_rows(
    arch,
    recs: list[_Scaled],
    cfg: TrainConfig,
    rng,
    period: float,
    y_span: float,
    observer: bool,
    stride: int,
):
    """Teacher-forced regressor rows and targets of all records (optionally perturbed)."""
    depth = max(max(arch.input_delays), max(arch.output_delays))
    n_fb = len(arch.output_delays)
    to_scaled = 2.0 / y_span
    zs, ts, ws = [], [], []
    for rec in recs:
        z = regressors(arch, rec.xs, rec.ys)[depth::stride]
        t = rec.ys[depth::stride]
        zs.append(z)
        ts.append(t)
        ws.append(np.full(t.size, cfg.exact_weight if observer else 1.0))
        if observer:
            u = rng.uniform(-1.0, 1.0, t.size)
            delta = np.sign(u) * np.abs(u) ** cfg.offset_power * cfg.feedback_offset * to_scaled
            band = cfg.band * to_scaled
            pull = delta * (period / cfg.tau_s) + (delta - np.clip(delta, -band, band)) * (
                period / cfg.tau_band_s
            )
            zp = z.copy()
            zp[:, -n_fb:] += delta[:, None]
            # Older fed-back outputs get their own jitter: the network must not extrapolate
            # from y(t-1) − y(t-2), which would make the loop oscillate.
            for j in range(1, n_fb):
                zp[:, -n_fb + j] += rng.uniform(-1.0, 1.0, t.size) * cfg.feedback_jitter * to_scaled
            zs.append(zp)
            ts.append(t + delta - pull)
            ws.append(np.ones(t.size))
    return np.concatenate(zs), np.concatenate(ts), np.sqrt(np.concatenate(ws))


def _lm_teacher(arch, z_all, t_all, sw_all, theta0, epochs, cfg: TrainConfig, rng, desc):
    """LM on teacher-forced rows; ``sw_all``: square roots of the row weights."""
    tr, va, te = _split(t_all.size, rng)
    z_tr, z_va, z_te = (torch.from_numpy(np.ascontiguousarray(z_all[ix])) for ix in (tr, va, te))
    t_tr, t_va, t_te = t_all[tr], t_all[va], t_all[te]
    s_tr, s_va, s_te = sw_all[tr], sw_all[va], sw_all[te]
    jac = jacobian_analytic if cfg.jacobian == "analytic" else jacobian_torch
    hid = arch.hidden

    def out(theta, z):
        with torch.no_grad():
            return forward(torch.from_numpy(theta), z, hid).numpy()

    def res_jac(theta):
        jt = jac(torch.from_numpy(theta), z_tr, hid).numpy()
        return (out(theta, z_tr) - t_tr) * s_tr, jt * s_tr[:, None]

    def res(theta):
        return (out(theta, z_tr) - t_tr) * s_tr

    def val(theta):
        return float(np.mean(((out(theta, z_va) - t_va) * s_va) ** 2))

    lm = levenberg_marquardt(
        theta0, res_jac, res, val, LMConfig(epochs=epochs, progress=cfg.progress, desc=desc)
    )
    err_te = ((out(lm.theta, z_te) - t_te) * s_te) ** 2
    test_mse = float(np.mean(err_te)) if err_te.size else math.nan  # NaN: no test share
    info = {
        "rows": int(t_all.size),
        "epochs": lm.epochs,
        "stop": lm.stop_reason,
        "best_epoch": lm.best_epoch,
        "train_mse": lm.train_mse,
        "val_mse": lm.val_mse,
        "test_mse": test_mse,
    }
    return lm.theta, info


def _lm_closed_loop(arch, recs: list[_Scaled], theta, cfg: TrainConfig, rng, period, y_span):
    r_in = arch.n_regressors - len(arch.output_delays)
    depth = max(arch.output_delays)
    length = cfg.window
    grace = min(int(round(cfg.grace_s / period)), length // 2)
    to_scaled = 2.0 / y_span
    blocks = []  # (record index, start)
    x_ins = []
    for j, rec in enumerate(recs):
        x_ins.append(np.ascontiguousarray(regressors(arch, rec.xs, rec.ys)[:, :r_in]))
        n_blocks = (rec.ys.size - depth) // length
        blocks += [(j, depth + length * b) for b in range(n_blocks)]
    if len(blocks) < 7:
        raise ValueError(f"window of {length} samples too long for the training record")
    offs = rng.choice([-1.0, 1.0], len(blocks)) * rng.uniform(0.5, 1.0, len(blocks))
    offs *= cfg.perturbation * to_scaled
    tr, va, _te = _split(len(blocks), rng)

    def build(ix) -> Windows:
        parts = []
        for j in range(len(recs)):
            sel = [k for k in ix if blocks[k][0] == j]
            if not sel:
                continue
            copies = 2 if cfg.perturbation > 0 else 1
            st = np.array([blocks[k][1] for k in sel] * copies)
            off = np.concatenate([np.zeros(len(sel)), offs[sel]][:copies])
            parts.append(make_windows(x_ins[j], recs[j].ys, st, length, depth, off, grace))
        w = Windows(
            np.concatenate([p.x_in for p in parts]),
            np.concatenate([p.y_init for p in parts]),
            np.concatenate([p.target for p in parts]),
            np.concatenate([p.weight for p in parts]),
        )
        if cfg.score_stride > 1:
            keep = (np.arange(length) % cfg.score_stride) == cfg.score_stride - 1
            w = Windows(w.x_in, w.y_init, w.target, w.weight * keep[None, :])
        return w

    w_tr, w_va = build(tr), build(va)

    def res_jac(th):
        y, J = closed_loop(th, arch, w_tr, jacobian=True)
        return w_tr.residual(y), w_tr.jacobian_rows(J)

    def res(th):
        y, _ = closed_loop(th, arch, w_tr, jacobian=False)
        return w_tr.residual(y) if np.all(np.isfinite(y)) else np.full(1, np.inf)

    def val(th):
        y, _ = closed_loop(th, arch, w_va, jacobian=False)
        return w_va.mse(y) if np.all(np.isfinite(y)) else math.inf

    lm = levenberg_marquardt(
        theta,
        res_jac,
        res,
        val,
        LMConfig(
            epochs=cfg.closed_loop_epochs,
            progress=cfg.progress,
            desc=f"layout{arch.layout} closed-loop LM",
        ),
    )
    info = {
        "windows_train": int(w_tr.shape[0]),
        "windows_val": int(w_va.shape[0]),
        "window": length,
        "epochs": lm.epochs,
        "stop": lm.stop_reason,
        "best_epoch": lm.best_epoch,
        "train_mse": lm.train_mse,
        "val_mse": lm.val_mse,
    }
    return lm.theta, info


def _current_column(arch) -> int:
    """Regressor column of the current at delay 0."""
    return arch.inputs.index("current_A") * len(arch.input_delays) + arch.input_delays.index(0)


def coulomb_fit(arch, recs: list[_Scaled]) -> tuple[float, float]:
    """Least-squares ``(a, b)`` of the scaled SOC step ``y(t) − y(t−1) ≈ a·I(t) + b`` over
    the records ``recs`` (each record's own steps)."""
    col = arch.inputs.index("current_A")
    i_s = np.concatenate([r.xs[1:, col] for r in recs])
    dy = np.concatenate([np.diff(r.ys) for r in recs])
    a, b = np.linalg.lstsq(np.column_stack([i_s, np.ones(i_s.size)]), dy, rcond=None)[0]
    return float(a), float(b)


def loop_filter(x: np.ndarray, k: float) -> np.ndarray:
    """The structured loop's error response: e(t) = (1 − k)·e(t−1) + k·x(t), along axis 0."""
    return lfilter([k], [1.0, -(1.0 - k)], x, axis=0)


def structured_theta(
    arch, theta_v: np.ndarray, k: float, coulomb: tuple[float, float], gain: float
) -> np.ndarray:
    """Flat θ of the structured network from the voltage-based SOC's θ (``hidden − 1`` neurons).

    Neuron ``hidden − 1`` carries ``(1 − k)·y(t−1) + a·I(t) + b`` through tanh at input weight
    ``gain`` (error ≈ gain²·u³/3, below 1e-8 for gain 1e-4); the others are ``s``, weighted k.
    """
    h_v, r = arch.hidden - 1, arch.n_regressors
    r_in = r - len(arch.output_delays)
    i = h_v * r_in
    W1 = np.zeros((arch.hidden, r))
    b1 = np.zeros(arch.hidden)
    W2 = np.zeros(arch.hidden)
    W1[:h_v, :r_in] = theta_v[:i].reshape(h_v, r_in)
    b1[:h_v] = theta_v[i : i + h_v]
    W2[:h_v] = k * theta_v[i + h_v : i + 2 * h_v]
    col = _current_column(arch)
    a, b = coulomb
    W1[h_v, col] = gain * a
    W1[h_v, r_in + arch.output_delays.index(1)] = gain * (1.0 - k)
    b1[h_v] = gain * b
    W2[h_v] = 1.0 / gain
    return flatten(W1, b1, W2, k * float(theta_v[-1]))


def _fit_structured(
    arch,
    recs: list[_Scaled],
    val_recs: list[_Scaled],
    cfg: TrainConfig,
    rng,
    period: float,
    report: dict,
    coulomb: tuple[float, float] | None = None,
) -> np.ndarray:
    """Flat θ of the structured network; the coulomb neuron's scaled step ``(a, b)`` is
    ``coulomb``, or fitted on the first record by :func:`coulomb_fit`."""
    if "current_A" not in arch.inputs or 0 not in arch.input_delays or 1 not in arch.output_delays:
        raise ValueError("the structured method needs current_A at delay 0 and SOC(t-1) fed back")
    if arch.hidden < 2:
        raise ValueError("the structured method needs ≥ 2 hidden neurons")
    r_in = arch.n_regressors - len(arch.output_delays)
    depth = max(max(arch.input_delays), max(arch.output_delays))
    arch_v = dataclasses.replace(arch, hidden=arch.hidden - 1)
    name = f"layout{arch.layout}"
    z_recs = [np.ascontiguousarray(regressors(arch, r.xs, r.ys)[depth:, :r_in]) for r in recs]
    y_recs = [r.ys[depth:] for r in recs]
    z_all = np.concatenate([z[:: cfg.row_stride] for z in z_recs])
    t_all = np.concatenate([y[:: cfg.row_stride] for y in y_recs])
    theta_v = nguyen_widrow(arch_v.hidden, r_in, rng)
    theta_v, report["voltage_soc"] = _lm_teacher(
        arch_v,
        z_all,
        t_all,
        np.ones(t_all.size),
        theta_v,
        cfg.voltage_epochs,
        cfg,
        rng,
        f"{name} voltage-based SOC LM",
    )
    k = period / cfg.loop_tau_s
    if cfg.filtered_epochs:
        hid = arch_v.hidden
        z_t = [torch.from_numpy(z) for z in z_recs]
        z_v = [
            torch.from_numpy(np.ascontiguousarray(regressors(arch, r.xs, r.ys)[depth:, :r_in]))
            for r in val_recs
        ]
        y_v = [r.ys[depth:] for r in val_recs]
        step = cfg.filter_stride

        def out(theta, z):
            with torch.no_grad():
                return forward(torch.from_numpy(theta), z, hid).numpy()

        def res(theta, zs=z_t, ys=y_recs):
            return np.concatenate(
                [loop_filter(out(theta, z) - y, k)[::step] for z, y in zip(zs, ys, strict=True)]
            )

        def res_jac(theta):
            th = torch.from_numpy(theta)
            jac = np.concatenate(
                [loop_filter(jacobian_analytic(th, z, hid).numpy(), k)[::step] for z in z_t]
            )
            return res(theta), jac

        def val(theta):
            return float(np.mean(res(theta, z_v, y_v) ** 2))

        lm = levenberg_marquardt(
            theta_v,
            res_jac,
            res,
            val,
            LMConfig(
                epochs=cfg.filtered_epochs, progress=cfg.progress, desc=f"{name} loop-filtered LM"
            ),
        )
        theta_v = lm.theta
        report["loop_filtered"] = {
            "rows": int(res(theta_v).size),
            "epochs": lm.epochs,
            "stop": lm.stop_reason,
            "best_epoch": lm.best_epoch,
            "train_mse": lm.train_mse,
            "val_mse": lm.val_mse,
        }
    if coulomb is None:
        coulomb = coulomb_fit(arch, recs[:1])
    report["coulomb"] = {"a": coulomb[0], "b": coulomb[1], "loop_tau_s": cfg.loop_tau_s}
    return structured_theta(arch, theta_v, k, coulomb, cfg.coulomb_input_gain)


def _fit(
    arch,
    recs,
    cfg: TrainConfig,
    rng,
    period: float,
    y_span: float,
    report: dict,
    val_recs: list | None = None,
) -> np.ndarray:
    """One training run of the configured method from a Nguyen–Widrow start; flat θ."""
    if cfg.method == "structured":
        return _fit_structured(arch, recs, val_recs or recs[:1], cfg, rng, period, report)
    theta0 = nguyen_widrow(arch.hidden, arch.n_regressors, rng)
    name = f"layout{arch.layout}"
    if cfg.method == "open-loop":
        z, t, sw = _teacher_rows(arch, recs, cfg, rng, period, y_span, False, 1)
        theta, report["open_loop"] = _lm_teacher(
            arch, z, t, sw, theta0, cfg.epochs, cfg, rng, f"{name} open-loop LM"
        )
        return theta
    if cfg.warm_start_epochs:
        z, t, sw = _teacher_rows(arch, recs[:1], cfg, rng, period, y_span, False, cfg.row_stride)
        theta0, report["warm_start"] = _lm_teacher(
            arch, z, t, sw, theta0, cfg.warm_start_epochs, cfg, rng, f"{name} open-loop LM"
        )
    z, t, sw = _teacher_rows(arch, recs, cfg, rng, period, y_span, True, cfg.row_stride)
    theta, report["observer"] = _lm_teacher(
        arch, z, t, sw, theta0, cfg.observer_epochs, cfg, rng, f"{name} observer LM"
    )
    if cfg.method == "closed-loop" and cfg.closed_loop_epochs > 0:
        theta, report["closed_loop"] = _lm_closed_loop(arch, recs, theta, cfg, rng, period, y_span)
    return theta


def model_from_theta(arch, theta: np.ndarray, scaling: tuple, **fields) -> NarxModel:
    """The model of flat parameters ``theta`` (:func:`training.narx_torch.flatten` order) with
    ``scaling`` = (x_min, x_max, y_min, y_max); ``fields``: other NarxModel fields."""
    x_min, x_max, y_min, y_max = scaling
    h, r = arch.hidden, arch.n_regressors
    i = h * r
    return NarxModel(
        arch=arch,
        x_min=x_min,
        x_max=x_max,
        y_min=y_min,
        y_max=y_max,
        W1=theta[:i].reshape(h, r),
        b1=theta[i : i + h],
        W2=theta[i + h : i + 2 * h],
        b2=float(theta[i + 2 * h]),
        **fields,
    )


def check_scaling(arch, x_min, x_max, y_min: float, y_max: float) -> None:
    """ValueError naming each input (or the SOC) that is constant over the training data: a
    network cannot scale it to [-1, 1]. `x_min`/`x_max`: shape (len(arch.inputs),)."""
    flat = [
        f"{name} (always {lo:g})"
        for name, lo, hi in zip(arch.inputs, x_min, x_max, strict=True)
        if not hi > lo
    ]
    if not y_max > y_min:
        flat.append(f"the reference SOC (always {y_min:g})")
    if flat:
        hint = " (--no-temperature drops it)" if "temperature_C" in " ".join(flat) else ""
        raise ValueError(
            f"the training data has a constant {', '.join(flat)}: a network cannot scale it"
            f"{hint}; train on data where it varies"
        )


def train_narx(
    arch: NarxArchitecture,
    time_s,
    record: Record,
    cfg: TrainConfig = TrainConfig(),
    data_info: dict | None = None,
) -> NarxModel:
    """Train a NARX network on one record; returns the model (training report in ``.training``)."""
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    period = sample_period_s(time_s)
    arch = dataclasses.replace(arch, sample_period_s=period)
    soc = np.asarray(record.soc, dtype=np.float64)
    raw = input_series(arch, record.current_A, record.voltage_V, record.temperature_C)
    x_min, x_max = raw.min(axis=0), raw.max(axis=0)
    y_min, y_max = float(soc.min()), float(soc.max())
    check_scaling(arch, x_min, x_max, y_min, y_max)
    ys = scale(soc, y_min, y_max)
    recs = [
        _Scaled(arch, (x_min, x_max), record.current_A, record.voltage_V, record.temperature_C, ys)
    ]
    uses_temp = "temperature_C" in arch.inputs
    n_copies = cfg.temperature_copies if (uses_temp and cfg.method != "open-loop") else 0
    cur_true = record.current_true_A if record.current_true_A is not None else record.current_A
    if n_copies:
        for v2, t2 in temperature_copies(
            soc,
            cur_true,
            record.voltage_V,
            record.temperature_C,
            n_copies,
            rng,
            rc=cfg.augment_rc,
            dt_s=period,
        ):
            recs.append(_Scaled(arch, (x_min, x_max), record.current_A, v2, t2, ys))

    def replayed(n: int, rng_r: np.random.Generator) -> list[_Scaled]:
        return [
            _Scaled(arch, (x_min, x_max), c2, v2, t2, scale(s2, y_min, y_max))
            for c2, v2, t2, s2 in replay_copies(
                cur_true,
                record.current_A,
                n,
                rng_r,
                cfg.replay_samples,
                (y_min, y_max),
                dt_s=period,
            )
        ]

    if cfg.replay_copies and cfg.method == "structured":
        recs += replayed(cfg.replay_copies, rng)
    val_recs = []
    if cfg.method == "structured":
        # early stopping of the loop-filtered fit: a copy neither trained on nor used in checks
        copies = (
            temperature_copies(
                soc,
                cur_true,
                record.voltage_V,
                record.temperature_C,
                1,
                np.random.default_rng([cfg.seed, 3000]),
                rc=cfg.augment_rc,
                dt_s=period,
            )
            if n_copies
            else []
        )
        val_recs = [
            _Scaled(arch, (x_min, x_max), record.current_A, v2, t2, ys) for v2, t2 in copies
        ]
        if cfg.replay_checks:
            val_recs += replayed(cfg.replay_checks, np.random.default_rng([cfg.seed, 4000]))
    # Validation of whole fits (which start is kept): closed loop over the training record and
    # over fresh temperature-augmented copies of it (shifts not trained on), from the true SOC.
    checks = [(record.voltage_V, record.temperature_C)]
    if n_copies and cfg.select_copies:
        checks += temperature_copies(
            soc,
            cur_true,
            record.voltage_V,
            record.temperature_C,
            cfg.select_copies,
            np.random.default_rng([cfg.seed, 1000]),
            rc=cfg.augment_rc,
            dt_s=period,
        )
    attempts = 1 if cfg.method == "open-loop" else cfg.max_attempts
    starts = 1 if cfg.method == "open-loop" else cfg.starts
    best: tuple[float, NarxModel, dict] | None = None
    fits = []
    for attempt in range(attempts):
        # attempt 0 continues the seed's stream; another start gets its own seeded stream
        rng_a = rng if attempt == 0 else np.random.default_rng([cfg.seed, attempt])
        report: dict = {}
        theta = _fit(arch, recs, cfg, rng_a, period, y_max - y_min, report, val_recs)
        model = model_from_theta(arch, theta, (x_min, x_max, y_min, y_max))
        scores = []
        for v_c, t_c in checks:
            est = run_closed_loop(model, record.current_A, v_c, t_c, float(soc[0]))
            scores.append(
                soc_metrics(soc, est)
                if np.all(np.isfinite(est))
                else {"mspe": math.inf, "mape": math.inf}
            )
        fit = scores[0]
        score = float(np.mean([sc["mspe"] for sc in scores]))
        fits.append({"mspe": fit["mspe"], "mape": fit["mape"], "validation_mspe": score})
        report["train_record_closed_loop"] = fit
        report["validation_closed_loop_mspe"] = score
        report["start"] = attempt
        if best is None or score < best[0]:
            best = (score, model, report)
        if attempt + 1 >= starts and best[2]["train_record_closed_loop"]["mape"] <= cfg.accept_mape:
            break
        if attempt + 1 >= starts:
            log.warning(
                "layout%s: best closed-loop MAPE %.3g on the training record > %.3g "
                "after %s fits, trying another start",
                arch.layout,
                best[2]["train_record_closed_loop"]["mape"],
                cfg.accept_mape,
                attempt + 1,
            )
    _, model, report = best
    report["attempts"] = len(fits)
    if len(fits) > 1:
        report["fits"] = fits
    report["temperature_copies"] = n_copies
    report["seconds"] = round(time.perf_counter() - t_start, 2)
    model.training = {
        "data": data_info or {},
        "config": {k: v for k, v in asdict(cfg).items() if k != "progress"},
        **report,
    }
    log.info(
        "trained layout%s in %.1f s: %s",
        arch.layout,
        report["seconds"],
        report["train_record_closed_loop"],
    )
    return model


def run_closed_loop(
    model: NarxModel, current_A, voltage_V, temperature_C, initial_soc: float, dt_s=None
) -> np.ndarray:
    """Closed-loop SOC over a whole record with the training code path (vectorised inputs);
    ``dt_s`` (n,): each sample's step, for a dt-weighted current.

    Equals the numpy runtime (:class:`nodes.estimator.narx.NarxEstimator`) to rounding.
    """
    arch = model.arch
    xs = scale(
        input_series(arch, current_A, voltage_V, temperature_C, dt_s), model.x_min, model.x_max
    )
    r_in = arch.n_regressors - len(arch.output_delays)
    x_in = regressors(arch, xs, np.zeros(xs.shape[0]))[:, :r_in]
    depth = max(arch.output_delays)
    n = xs.shape[0]
    ys0 = scale(float(initial_soc), model.y_min, model.y_max)
    w = Windows(x_in[None], np.full((1, depth), ys0), np.zeros((1, n)), np.ones((1, n)))
    theta = flatten(model.W1, model.b1, model.W2, model.b2)
    y, _ = closed_loop(theta, arch, w, jacobian=False)
    return unscale(y[0], model.y_min, model.y_max)
