"""Closed-loop (parallel) NARX residuals and their exact Jacobian over windows.

A window starts at sample ``t0`` with the fed-back outputs y(t0-1), y(t0-2), … set to given
values (the reference, or a perturbed reference to teach recovery from a wrong start) and then
runs the network on its own outputs for L steps, as the deployed estimator does. The Jacobian of
every closed-loop output with respect to θ follows from the forward-sensitivity recursion

    dy(t)/dθ = ∂f/∂θ |_z(t) + Σ_d ∂f/∂y(t-d) · dy(t-d)/dθ,

vectorised over windows (numpy; torch.func checks it in the tests).
"""

from __future__ import annotations

import numpy as np

from nodes.estimator.narx import NarxArchitecture

__all__ = ["Windows", "make_windows", "closed_loop"]


class Windows:
    """Closed-loop training windows: inputs, initial fed-back values, targets and weights."""

    def __init__(
        self, x_in: np.ndarray, y_init: np.ndarray, target: np.ndarray, weight: np.ndarray
    ) -> None:
        self.x_in = np.ascontiguousarray(x_in)  # (B, L, R_in) scaled input regressors
        self.y_init = np.ascontiguousarray(y_init)  # (B, D) scaled, column k = y(t0-1-k)
        self.target = np.ascontiguousarray(target)  # (B, L) scaled reference
        self.weight = np.ascontiguousarray(weight)  # (B, L) residual weights ≥ 0
        self._sqrt_w = np.sqrt(self.weight)
        self._keep = self.weight.reshape(-1) > 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.target.shape

    def residual(self, y: np.ndarray) -> np.ndarray:
        """Weighted residual vector (rows of zero weight dropped)."""
        return ((y - self.target) * self._sqrt_w).reshape(-1)[self._keep]

    def jacobian_rows(self, J: np.ndarray) -> np.ndarray:
        p = J.shape[-1]
        return (J * self._sqrt_w[:, :, None]).reshape(-1, p)[self._keep]

    def mse(self, y: np.ndarray) -> float:
        """Weighted MSE of closed-loop outputs ``y`` (B, L)."""
        return float(np.sum(self.weight * (y - self.target) ** 2) / np.sum(self.weight))


def make_windows(
    x_in_all: np.ndarray,
    ys_all: np.ndarray,
    starts: np.ndarray,
    length: int,
    depth: int,
    offsets: np.ndarray,
    grace: int = 0,
) -> Windows:
    """Windows of ``length`` samples starting at ``starts`` (each ≥ ``depth``).

    ``x_in_all`` (n, R_in): input regressors of the whole record; ``ys_all`` (n,): scaled
    reference; ``offsets`` (B,): added to the initial fed-back values (scaled units). A window
    with a non-zero offset gets zero residual weight on its first ``grace`` steps: it is asked to
    have recovered by then, not how.
    """
    starts = np.asarray(starts, dtype=np.int64)
    offsets = np.asarray(offsets, dtype=np.float64)
    if starts.min() < depth or starts.max() + length > ys_all.size:
        raise ValueError("window outside the record")
    idx = starts[:, None] + np.arange(length)[None, :]
    y_init = np.stack([ys_all[starts - 1 - k] for k in range(depth)], axis=1) + offsets[:, None]
    weight = np.ones((starts.size, length))
    weight[offsets != 0, :grace] = 0.0
    return Windows(x_in_all[idx], y_init, ys_all[idx], weight)


def closed_loop(theta: np.ndarray, arch: NarxArchitecture, win: Windows, jacobian: bool = True):
    """Closed-loop outputs (B, L) and, with ``jacobian``, dy/dθ (B, L, P)."""
    h_n = arch.hidden
    r = arch.n_regressors
    x_in = win.x_in
    b, length, r_in = x_in.shape
    n_fb = len(arch.output_delays)
    i = h_n * r
    W1 = theta[:i].reshape(h_n, r)
    b1, W2, b2 = theta[i : i + h_n], theta[i + h_n : i + 2 * h_n], theta[i + 2 * h_n]
    W1_in, W1_fb = W1[:, :r_in], W1[:, r_in:]
    pre_in = x_in @ W1_in.T + b1  # (B, L, H): the input part does not depend on the loop
    depth = win.y_init.shape[1]
    hist = [win.y_init[:, k].copy() for k in range(depth)]
    y_out = np.empty((b, length))
    delays = arch.output_delays
    if not jacobian:
        for k in range(length):
            fb = np.stack([hist[d - 1] for d in delays], axis=1)
            y = np.tanh(pre_in[:, k] + fb @ W1_fb.T) @ W2 + b2
            hist = [y] + hist[:-1]
            y_out[:, k] = y
        return y_out, None
    p = theta.size
    J = np.empty((b, length, p))
    s_hist = [np.zeros((b, p)) for _ in range(depth)]
    ones = np.ones((b, 1))
    for k in range(length):
        fb = np.stack([hist[d - 1] for d in delays], axis=1)
        h = np.tanh(pre_in[:, k] + fb @ W1_fb.T)
        y = h @ W2 + b2
        g = (1.0 - h * h) * W2  # (B, H)
        z = np.concatenate([x_in[:, k], fb], axis=1)  # (B, R)
        s = np.concatenate([(g[:, :, None] * z[:, None, :]).reshape(b, -1), g, h, ones], axis=1)
        dfb = g @ W1_fb  # (B, n_fb): ∂f/∂y(t-d)
        for j in range(n_fb):
            s += dfb[:, j : j + 1] * s_hist[delays[j] - 1]
        s_hist = [s] + s_hist[:-1]
        hist = [y] + hist[:-1]
        y_out[:, k] = y
        J[:, k] = s
    return y_out, J
