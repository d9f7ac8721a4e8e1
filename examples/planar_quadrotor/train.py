"""Train a planar-quadrotor policy from scratch: a 2x64 ReLU network, by gradient descent on
the cost of simulated flights under spoofed position measurements.

    python examples/planar_quadrotor/train.py [--out PATH] [--seed 0] [--iters 600]

Not a clone: no expert is shown to the network. Each iteration flies a batch of 6-second
trajectories of the sampled plant (examples/planar_quadrotor/model.py, zero-order hold at
dt = 0.05 s) from random starts, with a random attack on the px and pz measurements (square
waves of random level up to 0.3 m and random period, the kind of signal that excites the
loop), and differentiates the flights' cost through the plant (the model is known, so the
policy gradient is exact: backpropagation through time). The cost is the LQR cost of the
expert in clone_lqr.py, sum x'Qx + u'Ru, plus a penalty on controls beyond 80% of the spec's
limits (thrust 5 N, torque 0.5 N m), which bends the policy away from linear at large
deviations. The network sees y / Y_BOX (the spec's policy.input.scale); its output is in N
and N m. Seeded; about two and a half minutes on one thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import model  # noqa: E402

U_LIM = np.array([5.0, 0.5])  # the spec's limits on thrust (N) and torque (N m)
X0_BOX = np.array([0.4, 0.4, 0.2, 0.5, 0.5, 1.0])  # random starts
W_MAX = 0.3  # m, the attack level of the training flights
STEPS = 120  # 6 s at dt = 0.05


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "trained.pt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=600)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--width", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    A, B = (torch.tensor(M, dtype=torch.float32) for M in model.discrete())
    D_w = torch.tensor(model.D_W, dtype=torch.float32)
    Q = torch.tensor(np.diag(model.Q_LQR), dtype=torch.float32)
    R = torch.tensor(np.diag(model.R_LQR), dtype=torch.float32)
    inv_box = torch.tensor(1.0 / model.Y_BOX, dtype=torch.float32)
    u_soft = torch.tensor(0.8 * U_LIM, dtype=torch.float32)
    net = torch.nn.Sequential(
        torch.nn.Linear(6, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, args.width),
        torch.nn.ReLU(),
        torch.nn.Linear(args.width, 2),
    )
    with torch.no_grad():  # start near zero output: the first flights drift, they do not blow up
        net[4].weight.mul_(0.1)
        net[4].bias.zero_()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.iters)
    t = np.arange(STEPS)

    def flights(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        x0 = rng.uniform(-1, 1, size=(n, 6)) * X0_BOX
        level = rng.uniform(0, W_MAX, size=(n, 2, 1))
        period = rng.integers(4, 120, size=(n, 2, 1))
        phase = rng.integers(0, 120, size=(n, 2, 1))
        w = level * np.where(((t + phase) // period) % 2 == 0, 1.0, -1.0)  # (n, 2, STEPS)
        return torch.tensor(x0, dtype=torch.float32), torch.tensor(w, dtype=torch.float32)

    def cost(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        total = torch.zeros(())
        for k in range(STEPS):
            y = x + w[:, :, k] @ D_w.T
            u = net(y * inv_box)
            over = torch.relu(u.abs() - u_soft)
            total = total + ((x**2) @ Q + (u**2) @ R + 100.0 * (over**2).sum(dim=1)).mean()
            x = x @ A.T + u @ B.T
        return total / STEPS

    start = time.perf_counter()
    for it in range(args.iters):
        x0, w = flights(args.batch)
        loss = cost(x0, w)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        if it % 250 == 0 or it == args.iters - 1:
            print(f"iteration {it}: cost {loss.item():.4f} ({time.perf_counter() - start:.0f} s)")
    x0, w = flights(1024)
    with torch.no_grad():
        final = cost(x0, w).item()
        u0 = net(torch.zeros(1, 6))[0]
    torch.save(net.state_dict(), args.out)
    print(f"cost on 1024 fresh flights: {final:.4f}; pi(0) = {u0.numpy().round(5).tolist()}; wrote {args.out}")


if __name__ == "__main__":
    main()
