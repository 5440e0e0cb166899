"""Sparse 2D pose-graph optimisation (pure numpy + scipy.sparse).

Variables are poses (x, y, theta) in one frame. A constraint (a, b, z) says "pose b seen
from pose a is z" (T_a_b = z). Its residual, in a's frame, is
    r = sqrt_info @ (R_a^T (t_b - t_a) - z_t,  wrap(theta_b - theta_a - z_theta))
(the form Cartographer's optimiser uses). Constraints flagged ``robust`` get a Huber loss on
the norm of their whitened residual (scale ``huber_scale``): a wrong loop closure pulls
with a bounded force instead of a quadratic one.

The solver is Levenberg-Marquardt with iteratively reweighted least squares for the Huber
loss; each step solves the sparse normal equations with a sparse LU factorisation
(scipy.sparse.linalg.splu; J^T J of a pose graph is sparse and symmetric positive definite,
so a minimum-degree ordering of A^T + A and no pivoting keep its factor sparse: 3x faster
than the default ordering on a 1100-node graph).
One pose is held fixed (the gauge).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from protocol.params import Params, at_least, positive, require
from protocol.se2 import wrap


@dataclass(frozen=True)
class PoseGraphParams(Params):
    """Optimiser settings."""

    max_iterations: int = at_least(15, 1)  # most Levenberg-Marquardt iterations per solve
    tolerance: float = positive(1e-5)  # stop when the relative cost decrease is below this
    # robust constraints: Huber scale on the whitened residual norm (in standard deviations)
    huber_scale: float = positive(3.0)
    initial_damping: float = positive(1e-4)  # Levenberg-Marquardt damping, relative to diag(J^T J)


@dataclass(frozen=True)
class Constraints:
    """``m`` constraints: pose indices ``a`` [m] and ``b`` [m] (int), measured T_a_b ``z``
    [m, 3], whitening ``sqrt_info`` [m, 3, 3] (residual = sqrt_info @ error; for a diagonal
    standard deviation (s_x, s_y, s_theta) it is diag(1/s)), ``robust`` [m] bool."""

    a: np.ndarray
    b: np.ndarray
    z: np.ndarray
    sqrt_info: np.ndarray
    robust: np.ndarray

    def __post_init__(self):
        m = len(self.a)
        require(
            self.b.shape == (m,)
            and self.z.shape == (m, 3)
            and self.sqrt_info.shape == (m, 3, 3)
            and self.robust.shape == (m,),
            f"Constraints: inconsistent shapes a {self.a.shape}, b {self.b.shape}, "
            f"z {self.z.shape}, sqrt_info {self.sqrt_info.shape}, robust {self.robust.shape}",
        )


def diagonal_sqrt_info(sigma_xy_m: float, sigma_theta_rad: float, count: int = 1) -> np.ndarray:
    """[count, 3, 3] whitening of independent errors with standard deviations (m, m, rad)."""
    if not (sigma_xy_m > 0.0 and sigma_theta_rad > 0.0):
        raise ValueError("diagonal_sqrt_info: standard deviations must be > 0")
    return np.broadcast_to(
        np.diag([1.0 / sigma_xy_m, 1.0 / sigma_xy_m, 1.0 / sigma_theta_rad]), (count, 3, 3)
    ).copy()


def concatenated(*parts: Constraints) -> Constraints:
    return Constraints(
        *(
            np.concatenate([getattr(part, name) for part in parts])
            for name in ("a", "b", "z", "sqrt_info", "robust")
        )
    )


def _errors(poses: np.ndarray, constraints: Constraints):
    """Unwhitened errors [m, 3] and their Jacobians w.r.t. pose a and pose b [m, 3, 3]."""
    pa, pb = poses[constraints.a], poses[constraints.b]
    cos, sin = np.cos(pa[:, 2]), np.sin(pa[:, 2])
    dx, dy = pb[:, 0] - pa[:, 0], pb[:, 1] - pa[:, 1]
    e = np.empty((len(constraints.a), 3))
    e[:, 0] = cos * dx + sin * dy - constraints.z[:, 0]
    e[:, 1] = -sin * dx + cos * dy - constraints.z[:, 1]
    e[:, 2] = wrap(pb[:, 2] - pa[:, 2] - constraints.z[:, 2])
    Ja = np.zeros((len(constraints.a), 3, 3))
    Ja[:, 0, 0], Ja[:, 0, 1], Ja[:, 0, 2] = -cos, -sin, -sin * dx + cos * dy
    Ja[:, 1, 0], Ja[:, 1, 1], Ja[:, 1, 2] = sin, -cos, -cos * dx - sin * dy
    Ja[:, 2, 2] = -1.0
    Jb = np.zeros((len(constraints.a), 3, 3))
    Jb[:, 0, 0], Jb[:, 0, 1] = cos, sin
    Jb[:, 1, 0], Jb[:, 1, 1] = -sin, cos
    Jb[:, 2, 2] = 1.0
    return e, Ja, Jb


def _huber_weights(r: np.ndarray, robust: np.ndarray, scale: float) -> np.ndarray:
    norm = np.linalg.norm(r, axis=1)
    return np.where(robust & (norm > scale), scale / np.maximum(norm, 1e-300), 1.0)


def _cost(r: np.ndarray, robust: np.ndarray, scale: float) -> float:
    sq = np.sum(r * r, axis=1)
    norm = np.sqrt(sq)
    huber = np.where(norm > scale, 2.0 * scale * norm - scale * scale, sq)
    return float(np.sum(np.where(robust, huber, sq)))


def whitened_residuals(poses: np.ndarray, constraints: Constraints) -> np.ndarray:
    """[m, 3] residuals sqrt_info @ error of every constraint at ``poses``."""
    e, _, _ = _errors(np.asarray(poses, float), constraints)
    return np.einsum("mij,mj->mi", constraints.sqrt_info, e)


def optimize(poses, constraints: Constraints, fixed: int, params: PoseGraphParams) -> np.ndarray:
    """Poses [n, 3] minimising the (robust) sum of squared whitened residuals, started from
    ``poses``; pose ``fixed`` does not move. Returns a new array."""
    x = np.array(poses, float)
    n = len(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"optimize: poses must be [n, 3], got {x.shape}")
    if not 0 <= fixed < n:
        raise ValueError(f"optimize: fixed pose {fixed} is not one of the {n} poses")
    if len(constraints.a) and (
        min(constraints.a.min(), constraints.b.min()) < 0
        or max(constraints.a.max(), constraints.b.max()) >= n
    ):
        raise ValueError(f"optimize: a constraint refers to a pose outside 0..{n - 1}")
    if len(constraints.a) == 0 or n == 1:
        return x
    free = np.ones(n, bool)
    free[fixed] = False
    column = np.full(n, -1)
    column[free] = np.arange(n - 1)
    rows = np.arange(3 * len(constraints.a)).reshape(-1, 3)
    m3 = 3 * len(constraints.a)

    def jacobian(Ja, Jb, weights):
        blocks, cols_, rows_ = [], [], []
        for J, idx in ((Ja, constraints.a), (Jb, constraints.b)):
            SJ = np.einsum("mij,mjk->mik", constraints.sqrt_info, J) * np.sqrt(weights)[:, None, None]
            keep = free[idx]
            col0 = 3 * column[idx[keep]]
            blocks.append(SJ[keep].reshape(-1))
            rows_.append(np.broadcast_to(rows[keep][:, :, None], (keep.sum(), 3, 3)).reshape(-1))
            cols_.append((col0[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1).reshape(-1))
        return sparse.csr_matrix(
            (np.concatenate(blocks), (np.concatenate(rows_), np.concatenate(cols_))), shape=(m3, 3 * (n - 1))
        )

    e, Ja, Jb = _errors(x, constraints)
    r = np.einsum("mij,mj->mi", constraints.sqrt_info, e)
    cost = _cost(r, constraints.robust, params.huber_scale)
    damping = params.initial_damping
    for _ in range(params.max_iterations):
        weights = _huber_weights(r, constraints.robust, params.huber_scale)
        J = jacobian(Ja, Jb, weights)
        rw = (r * np.sqrt(weights)[:, None]).reshape(-1)
        H = (J.T @ J).tocsc()
        gradient = J.T @ rw
        diag = H.diagonal()
        improved = False
        for _ in range(8):
            A = H + sparse.diags(damping * np.maximum(diag, 1e-9), format="csc")
            step = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0).solve(-gradient)
            trial = x.copy()
            trial[free] += step.reshape(-1, 3)
            trial[:, 2] = wrap(trial[:, 2])
            e_t, Ja_t, Jb_t = _errors(trial, constraints)
            r_t = np.einsum("mij,mj->mi", constraints.sqrt_info, e_t)
            cost_t = _cost(r_t, constraints.robust, params.huber_scale)
            if cost_t <= cost:
                improved = True
                break
            damping *= 10.0
        if not improved:
            break
        decrease = (cost - cost_t) / max(cost, 1e-300)
        x, e, Ja, Jb, r, cost = trial, e_t, Ja_t, Jb_t, r_t, cost_t
        damping = max(damping / 10.0, 1e-12)
        if decrease < params.tolerance or math.isclose(cost, 0.0, abs_tol=1e-18):
            break
    return x
