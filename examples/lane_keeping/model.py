"""Lane keeping (gallery): the 4-state lateral model of a car at constant speed, and its
nonlinear simulator.

x = [e_y (lateral offset, m), e_y' (m/s), e_psi (heading error, rad), e_psi' (rad/s)],
u = front steering angle (rad), speed V_X = 20 m/s, a straight road. With linear tyres
(F = C alpha) this is the bicycle model in error coordinates (Rajamani, Vehicle Dynamics and
Control, Sec. 2.5), written continuous in `continuous_model`; the spec reads its matrices from
plant.mat, as a MATLAB user keeps them, and samples them at DT by a zero-order hold.

`step` is the true plant for attacks and `nncert learn`: the same car with saturating tyres,
F = F_MAX tanh(C alpha / F_MAX), integrated by RK4 over the sample with the steering held.
The camera's lateral-offset measurement is attacked.
"""

from __future__ import annotations

import numpy as np

M, IZ, LF, LR = 1573.0, 2873.0, 1.1, 1.58  # kg, kg m^2, m, m
CF, CR = 80000.0, 80000.0  # cornering stiffness per tyre (N/rad)
F_MAX = 6000.0  # lateral force each tyre can give (N)
V_X = 20.0  # m/s
DT = 0.05  # s
SUBSTEPS = 4


def continuous_model() -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of x' = A x + B u with linear tyres."""
    a22 = -(2 * CF + 2 * CR) / (M * V_X)
    a23 = (2 * CF + 2 * CR) / M
    a24 = (-2 * CF * LF + 2 * CR * LR) / (M * V_X)
    a42 = -(2 * CF * LF - 2 * CR * LR) / (IZ * V_X)
    a43 = (2 * CF * LF - 2 * CR * LR) / IZ
    a44 = -(2 * CF * LF**2 + 2 * CR * LR**2) / (IZ * V_X)
    A = np.array([[0, 1, 0, 0], [0, a22, a23, a24], [0, 0, 0, 1], [0, a42, a43, a44]], dtype=np.float64)
    B = np.array([[0.0], [2 * CF / M], [0.0], [2 * CF * LF / IZ]])
    return A, B


def _derivative(x: np.ndarray, delta: np.ndarray) -> np.ndarray:
    e_y_dot, e_psi, e_psi_dot = x[:, 1], x[:, 2], x[:, 3]
    v_y = e_y_dot - V_X * e_psi  # lateral velocity in the car's frame (straight road)
    alpha_f = delta - (v_y + LF * e_psi_dot) / V_X
    alpha_r = -(v_y - LR * e_psi_dot) / V_X
    f_f = F_MAX * np.tanh(CF * alpha_f / F_MAX)
    f_r = F_MAX * np.tanh(CR * alpha_r / F_MAX)
    return np.stack([e_y_dot, (2 * f_f + 2 * f_r) / M, e_psi_dot, (2 * LF * f_f - 2 * LR * f_r) / IZ], axis=1)


def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """x+ after DT with the steering u (N, 1) held: x (N, 4) -> (N, 4)."""
    delta = u[:, 0]
    h = DT / SUBSTEPS
    for _ in range(SUBSTEPS):
        k1 = _derivative(x, delta)
        k2 = _derivative(x + 0.5 * h * k1, delta)
        k3 = _derivative(x + 0.5 * h * k2, delta)
        k4 = _derivative(x + h * k3, delta)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x
