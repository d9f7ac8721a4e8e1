"""Behaviour-clone an LQR controller of the inverted pendulum into a 2x32 ReLU network.

    python examples/pendulum/clone_lqr.py [--out PATH] [--seed 0] [--steps 6000]

The plant of specs/pendulum.yaml, linearised at the upright position: theta+ = theta + dt omega,
omega+ = omega + dt (g/l theta - c omega + u), dt = 0.05, g/l = 9.81, c = 0.1. The expert is the
discrete LQR gain for Q = diag(10, 1), R = 1 (u = K x); the network is trained on uniform samples
of the measurement box |y| <= Y_BOX by mean squared error, in float32 (the certificate reads the
weights as float64). About 30 s on one thread.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

HERE = Path(__file__).resolve().parent
DT, G_L, C = 0.05, 9.81, 0.1
A = np.array([[1.0, DT], [DT * G_L, 1.0 - DT * C]])
B = np.array([[0.0], [DT]])
Y_BOX = np.array([1.2, 4.0])  # theta (rad), omega (rad/s): beyond the certified set


def lqr_gain(Q: np.ndarray | None = None, R: np.ndarray | None = None) -> np.ndarray:
    """u = K x with K = -(R + B'PB)^-1 B'PA (default Q = diag(10, 1), R = 1): the expert the network imitates."""
    Q = np.diag([10.0, 1.0]) if Q is None else Q
    R = np.eye(1) if R is None else R
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "lqr_clone.pt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--width", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    K = lqr_gain()
    net = torch.nn.Sequential(
        torch.nn.Linear(2, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, 1),
    )
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    Kt = torch.tensor(K, dtype=torch.float32)
    for _ in range(args.steps):
        y = torch.tensor(rng.uniform(-1, 1, size=(512, 2)) * Y_BOX, dtype=torch.float32)
        loss = ((net(y) - y @ Kt.T) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    y = torch.tensor(rng.uniform(-1, 1, size=(200_000, 2)) * Y_BOX, dtype=torch.float32)
    with torch.no_grad():
        err = (net(y) - y @ Kt.T).abs()
        u0 = net(torch.zeros(1, 2)).item()
    torch.save(net.state_dict(), args.out)
    print(f"K_lqr = {K.round(6).tolist()}; clone error over the box: max {err.max():.4f}, mean {err.mean():.4f}")
    print(f"pi(0) = {u0:.5f}; wrote {args.out}")


if __name__ == "__main__":
    main()
