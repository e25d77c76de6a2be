"""The NARX network in torch (float64) as a function of one flat parameter vector.

Parameter order in the flat vector θ (length H·(R+2)+1, H hidden neurons, R regressors):
``W1`` (H×R, row-major), ``b1`` (H), ``W2`` (H), ``b2`` (1) — the numpy runtime's arrays.
"""

from __future__ import annotations

import numpy as np
import torch

from nodes.estimator.narx import NarxArchitecture

__all__ = [
    "unflatten",
    "flatten",
    "forward",
    "jacobian_torch",
    "jacobian_analytic",
    "closed_loop_torch",
    "nguyen_widrow",
]


def unflatten(theta: torch.Tensor, hidden: int, n_regressors: int):
    """(W1 (H,R), b1 (H,), W2 (H,), b2 ()) views of ``theta``."""
    h, r = hidden, n_regressors
    i = h * r
    return theta[:i].reshape(h, r), theta[i : i + h], theta[i + h : i + 2 * h], theta[i + 2 * h]


def flatten(W1, b1, W2, b2) -> np.ndarray:
    """Flat float64 parameter vector from the four arrays."""
    return np.concatenate([np.ravel(W1), np.ravel(b1), np.ravel(W2), np.atleast_1d(b2)]).astype(
        np.float64
    )


def forward(theta: torch.Tensor, z: torch.Tensor, hidden: int) -> torch.Tensor:
    """Scaled network output for regressor rows ``z`` (n, R) → (n,)."""
    W1, b1, W2, b2 = unflatten(theta, hidden, z.shape[-1])
    return torch.tanh(z @ W1.T + b1) @ W2 + b2


def jacobian_torch(theta: torch.Tensor, z: torch.Tensor, hidden: int) -> torch.Tensor:
    """∂output/∂θ, shape (n, P), by forward-mode autodiff (``torch.func.jacfwd``)."""
    return torch.func.jacfwd(lambda th: forward(th, z, hidden))(theta)


def jacobian_analytic(theta: torch.Tensor, z: torch.Tensor, hidden: int) -> torch.Tensor:
    """∂output/∂θ, shape (n, P), in closed form (one hidden tanh layer)."""
    W1, b1, W2, _ = unflatten(theta, hidden, z.shape[-1])
    h = torch.tanh(z @ W1.T + b1)
    g = (1.0 - h * h) * W2  # ∂y/∂(pre-activation), (n, H)
    n = z.shape[0]
    dW1 = (g[:, :, None] * z[:, None, :]).reshape(n, -1)
    return torch.cat([dW1, g, h, torch.ones(n, 1, dtype=z.dtype)], dim=1)


def closed_loop_torch(
    theta: torch.Tensor,
    arch: NarxArchitecture,
    x_in: torch.Tensor,
    y_init: torch.Tensor,
) -> torch.Tensor:
    """Closed-loop run of the network over windows, differentiable in ``theta``.

    ``x_in``: input part of the regressors (B, L, R_in); ``y_init``: scaled fed-back outputs
    before the window (B, D), column k = y(t0-1-k), D = max output delay. Returns (B, L).
    """
    hist = [y_init[:, k] for k in range(y_init.shape[1])]
    out = []
    W1, b1, W2, b2 = unflatten(theta, arch.hidden, arch.n_regressors)
    for k in range(x_in.shape[1]):
        fb = torch.stack([hist[d - 1] for d in arch.output_delays], dim=1)
        z = torch.cat([x_in[:, k, :], fb], dim=1)
        y = torch.tanh(z @ W1.T + b1) @ W2 + b2
        hist = [y] + hist[:-1]
        out.append(y)
    return torch.stack(out, dim=1)


def nguyen_widrow(hidden: int, n_regressors: int, rng: np.random.Generator) -> np.ndarray:
    """Nguyen–Widrow initial weights for inputs in [-1, 1] (MATLAB ``initnw``), flat θ."""
    beta = 0.7 * hidden ** (1.0 / n_regressors)
    W1 = rng.uniform(-1.0, 1.0, size=(hidden, n_regressors))
    W1 *= beta / np.linalg.norm(W1, axis=1, keepdims=True)
    b1 = beta * np.linspace(-1.0, 1.0, hidden) * np.sign(W1[:, 0])
    W2 = rng.uniform(-1.0, 1.0, size=hidden)
    b2 = rng.uniform(-1.0, 1.0)
    return flatten(W1, b1, W2, b2)
