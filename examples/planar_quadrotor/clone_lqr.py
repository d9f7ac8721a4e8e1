"""Behaviour-clone the LQR controller of the planar quadrotor into a 2x64 ReLU network.

    python examples/planar_quadrotor/clone_lqr.py [--out PATH] [--seed 0] [--steps 6000]

The expert is the discrete LQR gain of examples/planar_quadrotor/model.py (zero-order hold at
dt = 0.05 s, Q = diag(1, 1, 1, 0.1, 0.1, 0.01), R = diag(0.1, 10)), unsaturated. The network
sees y / Y_BOX (the spec's policy.input.scale) and outputs the control in N and N m; it is
trained by mean squared error, each output relative to its size over the box, on uniform
samples of the measurement box, in float32 (the certificate reads the weights as float64).
About a minute on one thread.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "lqr_clone.pt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--width", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    K = model.lqr_gain()
    net = torch.nn.Sequential(
        torch.nn.Linear(6, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, 2),
    )
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    # The network sees s = y / Y_BOX, so the expert in its coordinates is u = (K diag(Y_BOX)) s.
    Ks = torch.tensor(K * model.Y_BOX, dtype=torch.float32)
    scale = torch.tensor(1.0 / np.abs(K * model.Y_BOX).sum(axis=1), dtype=torch.float32)
    for _ in range(args.steps):
        s = torch.tensor(rng.uniform(-1, 1, size=(512, 6)), dtype=torch.float32)
        loss = (((net(s) - s @ Ks.T) * scale) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    s = torch.tensor(rng.uniform(-1, 1, size=(200_000, 6)), dtype=torch.float32)
    with torch.no_grad():
        err = (net(s) - s @ Ks.T).abs().max(dim=0).values
        u0 = net(torch.zeros(1, 6))[0]
    torch.save(net.state_dict(), args.out)
    print(f"K_lqr =\n{K.round(4)}")
    print(f"clone error over the box (max per output): {err.numpy().round(4).tolist()}")
    print(f"pi(0) = {u0.numpy().round(5).tolist()}; wrote {args.out}")


if __name__ == "__main__":
    main()
