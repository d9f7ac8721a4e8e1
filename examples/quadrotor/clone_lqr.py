"""Behaviour-clone an LQR controller of the 6-state quadrotor into a 2x32 ReLU network.

    python examples/quadrotor/clone_lqr.py [--out PATH] [--seed 0] [--steps 8000]

The quadrotor of the closed-loop reachability literature, linearised about hover:
state [px, py, pz, vx, vy, vz], control [tan(theta), tan(phi), tau] (pitch, roll, thrust),
    d/dt p = v,   d/dt v = [g tan(theta), -g tan(phi), tau - g],
Euler-discretised with dt = 0.1. Gravity is a constant input, -g dt on vz: it equals B times
the control [0, 0, -g], so the loop is x+ = A x + B (u - [0, 0, g]) and the network is trained
to output u - [0, 0, g] = [tan(theta), tan(phi), tau - g] (exact, no approximation; the spec
reads that output directly). The expert is the discrete LQR gain for Q = I, R = I, saturated
to the actuator ranges |tan| <= tan(20 deg) and 0 <= tau <= 2g (so |tau - g| <= g): the spec
declares the same clip on the network's output. Trained by mean squared error on uniform
samples of the measurement box. About a minute on one thread.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

HERE = Path(__file__).resolve().parent
G, DT = 9.81, 0.1
TAN_MAX = float(np.tan(np.deg2rad(20.0)))
U_MAX = np.array([TAN_MAX, TAN_MAX, G])
Y_BOX = np.array([2.0, 2.0, 2.0, 2.0, 2.0, 2.0])  # beyond what the attacks of the spec reach


def plant() -> tuple[np.ndarray, np.ndarray]:
    Ac = np.zeros((6, 6))
    Ac[:3, 3:] = np.eye(3)
    Bc = np.zeros((6, 3))
    Bc[3, 0], Bc[4, 1], Bc[5, 2] = G, -G, 1.0
    return np.eye(6) + DT * Ac, DT * Bc


def lqr_gain() -> np.ndarray:
    A, B = plant()
    Q, R = np.eye(6), np.eye(3)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "lqr_clone.pt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--width", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    K = lqr_gain()
    net = torch.nn.Sequential(
        torch.nn.Linear(6, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, 3),
    )
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    Kt = torch.tensor(K, dtype=torch.float32)
    lim = torch.tensor(U_MAX, dtype=torch.float32)
    scale = 1.0 / lim  # each output's error relative to its actuator range

    def expert(y):
        return torch.maximum(torch.minimum(y @ Kt.T, lim), -lim)

    for _ in range(args.steps):
        y = torch.tensor(rng.uniform(-1, 1, size=(512, 6)) * Y_BOX, dtype=torch.float32)
        loss = (((net(y) - expert(y)) * scale) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    y = torch.tensor(rng.uniform(-1, 1, size=(200_000, 6)) * Y_BOX, dtype=torch.float32)
    with torch.no_grad():
        err = (net(y) - expert(y)).abs().max(dim=0).values
        u0 = net(torch.zeros(1, 6))[0]
    torch.save(net.state_dict(), args.out)
    print(f"K_lqr =\n{K.round(4)}")
    print(f"clone error over the box (max per output): {err.numpy().round(4).tolist()}")
    print(f"pi(0) = {u0.numpy().round(5).tolist()}; wrote {args.out}")


if __name__ == "__main__":
    main()
