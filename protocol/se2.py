"""SE(2) rigid transforms as (x, y, theta) arrays.

``T_a_b`` maps points from frame b into frame a; a pose of a robot in frame a is the
transform ``T_a_robot``. Angles in radians, wrapped to [-pi, pi).
"""

from __future__ import annotations

import numpy as np


def wrap(theta):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def compose(T_a_b, T_b_c) -> np.ndarray:
    """T_a_c = T_a_b * T_b_c. Broadcasts over leading dimensions."""
    T_a_b, T_b_c = np.asarray(T_a_b, float), np.asarray(T_b_c, float)
    c, s = np.cos(T_a_b[..., 2]), np.sin(T_a_b[..., 2])
    x = T_a_b[..., 0] + c * T_b_c[..., 0] - s * T_b_c[..., 1]
    y = T_a_b[..., 1] + s * T_b_c[..., 0] + c * T_b_c[..., 1]
    return np.stack([x, y, wrap(T_a_b[..., 2] + T_b_c[..., 2])], axis=-1)


def inverse(T_a_b) -> np.ndarray:
    """T_b_a."""
    T_a_b = np.asarray(T_a_b, float)
    c, s = np.cos(T_a_b[..., 2]), np.sin(T_a_b[..., 2])
    x = -c * T_a_b[..., 0] - s * T_a_b[..., 1]
    y = s * T_a_b[..., 0] - c * T_a_b[..., 1]
    return np.stack([x, y, wrap(-T_a_b[..., 2])], axis=-1)


def between(T_w_a, T_w_b) -> np.ndarray:
    """T_a_b = T_w_a^-1 * T_w_b: the motion from pose a to pose b, in a's frame."""
    return compose(inverse(T_w_a), T_w_b)


def transform_points(T_a_b, pts_b) -> np.ndarray:
    """Points [n, 2] in frame b -> frame a."""
    T_a_b = np.asarray(T_a_b, float)
    pts_b = np.asarray(pts_b, float)
    c, s = np.cos(T_a_b[2]), np.sin(T_a_b[2])
    out = np.empty_like(pts_b)
    out[:, 0] = T_a_b[0] + c * pts_b[:, 0] - s * pts_b[:, 1]
    out[:, 1] = T_a_b[1] + s * pts_b[:, 0] + c * pts_b[:, 1]
    return out
