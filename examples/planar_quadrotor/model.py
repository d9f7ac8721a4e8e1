"""The planar quadrotor about hover (x-z plane): six states, two controls.

    state x = [px, pz, theta, vx, vz, omega]: position (m), pitch (rad), their rates
    control u = [thrust above hover (N), torque (N m)]

The nonlinear model m px'' = -F sin(theta), m pz'' = F cos(theta) - m g, I theta'' = tau with
F = m g + u_0, linearised about hover (theta = 0, F = m g):

    px' = vx,  pz' = vz,  theta' = omega,
    vx' = -g theta,  vz' = u_0 / m,  omega' = u_1 / I,

sampled at DT by a zero-order hold (the spec's plant.continuous: true does the same). The
position sensor is spoofed: the attacker adds w = [w_px, w_pz] to the measured px and pz.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

G = 9.81  # m/s^2
MASS = 1.0  # kg
INERTIA = 0.02  # kg m^2 (about the pitch axis)
DT = 0.05  # s

A_C = np.zeros((6, 6))
A_C[0, 3] = A_C[1, 4] = A_C[2, 5] = 1.0
A_C[3, 2] = -G
B_C = np.zeros((6, 2))
B_C[4, 0] = 1.0 / MASS
B_C[5, 1] = 1.0 / INERTIA
D_W = np.zeros((6, 2))
D_W[0, 0] = D_W[1, 1] = 1.0  # y = x + D_W w: px and pz measurements attacked

# Where the policies are trained: beyond what the attacks of the specs reach (|y| per measurement).
Y_BOX = np.array([1.5, 1.5, 0.6, 1.5, 1.2, 3.0])
# The LQR weights of the expert (examples/planar_quadrotor/clone_lqr.py).
Q_LQR = np.diag([1.0, 1.0, 1.0, 0.1, 0.1, 0.01])
R_LQR = np.diag([0.1, 10.0])


def discrete() -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the zero-order hold at DT: the exponential of [[A_C, B_C], [0, 0]] DT."""
    M = np.zeros((8, 8))
    M[:6, :6], M[:6, 6:] = A_C, B_C
    E = scipy.linalg.expm(M * DT)
    return E[:6, :6], E[:6, 6:]


def lqr_gain() -> np.ndarray:
    """u = K x, K = -(R + B'PB)^-1 B'PA on the sampled plant (Q_LQR, R_LQR)."""
    A, B = discrete()
    P = scipy.linalg.solve_discrete_are(A, B, Q_LQR, R_LQR)
    return -np.linalg.solve(R_LQR + B.T @ P @ B, B.T @ P @ A)
