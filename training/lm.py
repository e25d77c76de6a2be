"""Levenberg–Marquardt with the semantics of MATLAB's ``trainlm``.

Each epoch: residuals e and Jacobian J at θ; step Δθ = −(JᵀJ + μI)⁻¹Jᵀe; accept it if the
training MSE falls (then μ ← μ·0.1), otherwise μ ← μ·10 and retry, until μ > μ_max. Stops on
``epochs``, MSE ≤ ``goal``, gradient ‖2Jᵀe/N‖ ≤ ``min_grad``, μ > ``mu_max`` or ``max_fail``
consecutive epochs without a new best validation MSE (then the best-validation θ is returned).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

__all__ = ["LMConfig", "LMResult", "levenberg_marquardt"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LMConfig:
    """trainlm parameters (defaults: the paper's training set-up)."""

    epochs: int = 3000
    mu: float = 1e-3
    mu_dec: float = 0.1
    mu_inc: float = 10.0
    mu_max: float = 1e10
    goal: float = 9e-15
    min_grad: float = 9e-12
    max_fail: int = 6
    progress: bool = True
    desc: str = "LM"

    def __post_init__(self) -> None:
        if self.epochs < 0:
            raise ValueError(f"epochs must be ≥ 0, got {self.epochs!r}")
        if not (self.mu > 0 and 0 < self.mu_dec < 1 < self.mu_inc and self.mu_max > self.mu):
            raise ValueError(
                f"bad mu settings: mu={self.mu}, mu_dec={self.mu_dec}, "
                f"mu_inc={self.mu_inc}, mu_max={self.mu_max}"
            )
        if self.max_fail < 1:
            raise ValueError(f"max_fail must be ≥ 1, got {self.max_fail!r}")


@dataclass
class LMResult:
    theta: np.ndarray
    epochs: int
    stop_reason: str
    train_mse: float
    val_mse: float
    best_epoch: int
    mu: float
    history: list[dict] = field(default_factory=list)


def levenberg_marquardt(
    theta0: np.ndarray,
    residual_jacobian: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    residual: Callable[[np.ndarray], np.ndarray],
    validation_mse: Callable[[np.ndarray], float] | None = None,
    config: LMConfig = LMConfig(),
) -> LMResult:
    """Minimise mean(residual(θ)²) from ``theta0`` (float64, shape (P,)).

    ``residual_jacobian(θ) -> (e (N,), J (N, P))``; ``residual(θ) -> e`` (cheaper, for trial
    steps); ``validation_mse(θ)`` drives early stopping (none: no early stopping).
    """
    cfg = config
    theta = np.array(theta0, dtype=np.float64)
    p = theta.size
    eye = torch.eye(p, dtype=torch.float64)
    mu = cfg.mu
    e = residual(theta)
    perf = float(np.mean(e * e))
    best_val = validation_mse(theta) if validation_mse else math.nan
    best_theta, best_epoch, fails = theta.copy(), 0, 0
    history: list[dict] = []
    reason = "epochs"
    epoch = 0
    bar = tqdm(
        total=cfg.epochs,
        desc=cfg.desc,
        disable=None if cfg.progress else True,
        leave=False,
        dynamic_ncols=True,
    )
    try:
        for epoch in range(1, cfg.epochs + 1):
            if perf <= cfg.goal:
                reason = "goal"
                epoch -= 1
                break
            e, J = residual_jacobian(theta)
            Jt = torch.from_numpy(np.ascontiguousarray(J))
            et = torch.from_numpy(np.ascontiguousarray(e))
            jj = Jt.T @ Jt
            je = Jt.T @ et
            grad = 2.0 * float(torch.linalg.vector_norm(je)) / e.size
            if grad <= cfg.min_grad:
                reason = "min_grad"
                epoch -= 1
                break
            accepted = False
            while mu <= cfg.mu_max:
                try:
                    step = torch.linalg.solve(jj + mu * eye, -je).numpy()
                except RuntimeError:  # singular: treat as a failed step
                    step = None
                if step is not None and np.all(np.isfinite(step)):
                    trial = theta + step
                    e2 = residual(trial)
                    perf2 = float(np.mean(e2 * e2)) if np.all(np.isfinite(e2)) else math.inf
                    if perf2 < perf:
                        theta, perf = trial, perf2
                        mu *= cfg.mu_dec
                        accepted = True
                        break
                mu *= cfg.mu_inc
            if not accepted:
                reason = "mu_max"
                break
            mu = max(mu, 1e-20)
            if validation_mse:
                val = validation_mse(theta)
                if val < best_val:
                    best_val, best_theta, best_epoch, fails = val, theta.copy(), epoch, 0
                else:
                    fails += 1
            else:
                val, best_theta, best_epoch = math.nan, theta.copy(), epoch
            history.append({"epoch": epoch, "mse": perf, "val_mse": val, "mu": mu, "grad": grad})
            bar.update(1)
            bar.set_postfix(mse=f"{perf:.3e}", val=f"{val:.3e}", mu=f"{mu:.0e}", fail=fails)
            if validation_mse and fails >= cfg.max_fail:
                reason = "validation"
                break
    finally:
        bar.close()
    if validation_mse:
        theta = best_theta
        e = residual(theta)
        perf = float(np.mean(e * e))
    log.info(
        "%s: stop=%s after %s epochs, mse=%.3e, best val=%.3e (epoch %s)",
        cfg.desc,
        reason,
        epoch,
        perf,
        best_val,
        best_epoch,
    )
    return LMResult(
        theta=theta,
        epochs=epoch,
        stop_reason=reason,
        train_mse=perf,
        val_mse=float(best_val),
        best_epoch=best_epoch,
        mu=mu,
        history=history,
    )
