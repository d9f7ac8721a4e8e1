"""Adaptive cruise control: two-car following with a constant time gap (the gallery's ACC).

The ego car follows a lead car at the spacing d_ref = d0 + h v_ego. In error coordinates

    x = [e, v_r, a]:  e = d - d_ref (gap error, m), v_r = v_lead - v_ego (m/s), a = ego acceleration (m/s^2)
    e'   = v_r - h a
    v_r' = a_lead - a                         (the lead car's acceleration: a bounded disturbance)
    a'   = (u - a) / tau                      (first-order powertrain lag; u the commanded acceleration)

The radar measures the gap; an attacker spoofs it (w_0, metres, on the measured e), while the
lead's acceleration (w_1, m/s^2) enters the state as bounded noise. The spec discretises this
continuous model with a zero-order hold (plant.continuous: true).
"""

from __future__ import annotations

import numpy as np

H = 1.5  # time gap (s)
TAU = 0.5  # powertrain time constant (s)
DT = 0.1  # sample time (s)
U_MAX = 3.0  # commanded acceleration saturates at +-3 m/s^2

A = np.array([[0.0, 1.0, -H], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0 / TAU]])
B = np.array([[0.0], [0.0], [1.0 / TAU]])
B_W = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # w = [radar spoof, lead acceleration]
D_W = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
