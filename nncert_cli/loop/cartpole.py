"""The cart-pole of Appendix B: nonlinear Euler model and its linearisation.

State x = [eta, eta_dot, theta, theta_dot] (m, m/s, rad, rad/s), input u = force (N).
Parameters are the paper's (stable-baselines defaults): g = 9.8, M = 1, m = 0.1, l = 0.5,
tau = 0.02 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nncert_cli.types import Matrix

STATE_NAMES = ("eta", "eta_dot", "theta", "theta_dot")
# The paper's normalisation unit for attack level and limits: 0.014 degrees, in radians.
ANGLE_UNIT = 0.014 * np.pi / 180.0


@dataclass(frozen=True)
class CartPoleParams:
    g: float = 9.8
    M: float = 1.0
    m: float = 0.1
    l: float = 0.5
    tau: float = 0.02


def accelerations(x, u, p: CartPoleParams = CartPoleParams()):
    """(eta_ddot, theta_ddot) of Appendix B for states x (..., 4) and forces u (...,).

    Works on numpy arrays and torch tensors alike (only arithmetic and sin/cos of the
    array's own namespace are used).
    """
    xp = _namespace(x)
    theta, theta_dot = x[..., 2], x[..., 3]
    s, c = xp.sin(theta), xp.cos(theta)
    denom = 4.0 / 3.0 * (p.M + p.m) * p.l - p.m * p.l * c**2
    eta_ddot = (4.0 / 3.0 * p.m * p.l**2 * theta_dot**2 * s - p.m * p.g * p.l * s * c + 4.0 / 3.0 * p.l * u) / denom
    theta_ddot = (-p.m * p.l * theta_dot**2 * s * c + (p.M + p.m) * p.g * s - c * u) / denom
    return eta_ddot, theta_ddot


def step(x, u, p: CartPoleParams = CartPoleParams()):
    """One Euler step of the nonlinear cart-pole (Appendix B); x (..., 4), u (...,)."""
    xp = _namespace(x)
    eta_ddot, theta_ddot = accelerations(x, u, p)
    # Positional axis: numpy's `axis` and torch's `dim` are both the second argument.
    return xp.stack(
        [
            x[..., 0] + p.tau * x[..., 1],
            x[..., 1] + p.tau * eta_ddot,
            x[..., 2] + p.tau * x[..., 3],
            x[..., 3] + p.tau * theta_ddot,
        ],
        -1,
    )


def linearised(p: CartPoleParams = CartPoleParams()) -> tuple[Matrix, Matrix]:
    """(A, B) of the linearised discrete model around the origin (Appendix B, eq. linear_disc)."""
    g, M, m, l, tau = p.g, p.M, p.m, p.l, p.tau
    A = np.array(
        [
            [1.0, tau, 0.0, 0.0],
            [0.0, 1.0, -3.0 * m * g * tau / (4.0 * M + m), 0.0],
            [0.0, 0.0, 1.0, tau],
            [0.0, 0.0, 3.0 * (M + m) * g * tau / ((4.0 * M + m) * l), 1.0],
        ]
    )
    B = np.array([[0.0], [4.0 * tau / (4.0 * M + m)], [0.0], [-3.0 * tau / ((4.0 * M + m) * l)]])
    return A, B


def _namespace(x):
    if isinstance(x, np.ndarray):
        return np
    import torch

    return torch
