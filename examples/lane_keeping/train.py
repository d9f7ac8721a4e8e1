"""Train the gallery's lane-keeping policy and write the plant file the spec reads.

Usage (from anywhere):  python examples/lane_keeping/train.py [--steps 4000]

Writes, beside this file:
  plant.mat   A, B of the continuous model (model.continuous_model), as MATLAB keeps them;
  policy.pt   a plain state dict of Sequential(Linear(4, 24), ReLU, Linear(24, 24), ReLU,
              Linear(24, 1)), the network seeing x / BOX (policy.input.scale in the spec).
The network is fitted to a discrete LQR gain (on the zero-order-hold model at DT) over states
drawn from the operating box, plus states visited by the nonlinear simulator under the network
itself (one round of DAgger), so it matches the expert where the loop goes. Well under a minute.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import control
import numpy as np
import scipy.io
import scipy.linalg
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import model  # noqa: E402

BOX = np.array([1.0, 2.0, 0.2, 0.5])  # m, m/s, rad, rad/s


def lqr_gain() -> np.ndarray:
    A, B = model.continuous_model()
    sysd = control.c2d(control.ss(A, B, np.eye(4), 0), model.DT, method="zoh")
    Ad, Bd = np.asarray(sysd.A), np.asarray(sysd.B)
    Q, R = np.diag([10.0, 1.0, 10.0, 1.0]), np.array([[20.0]])
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    return -np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


def fit(net, states: np.ndarray, K: np.ndarray, steps: int, rng) -> float:
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        x = states[rng.integers(0, len(states), 512)]
        loss = torch.mean((net(torch.from_numpy(x / BOX)) - torch.from_numpy(x @ K.T)) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return float(loss.detach())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", type=Path, default=HERE)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    started = time.perf_counter()
    A, B = model.continuous_model()
    scipy.io.savemat(args.out_dir / "plant.mat", {"A": A, "B": B})
    K = lqr_gain()
    net = torch.nn.Sequential(
        torch.nn.Linear(4, 24), torch.nn.ReLU(), torch.nn.Linear(24, 24), torch.nn.ReLU(), torch.nn.Linear(24, 1)
    ).double()
    with torch.no_grad():  # neurons start active around the equilibrium (see examples/acc/train.py)
        for layer in (net[0], net[2]):
            layer.bias.fill_(2.0)
    box = rng.uniform(-1, 1, (20000, 4)) * BOX * np.where(rng.random((20000, 1)) < 0.5, 0.1, 1.0)
    fit(net, box, K, args.steps // 2, rng)
    # DAgger: states the nonlinear car visits under the network, labelled by the expert.
    x = rng.uniform(-1, 1, (200, 4)) * BOX * 0.5
    visited = []
    with torch.no_grad():
        for _ in range(100):
            u = net(torch.from_numpy(x / BOX)).numpy()
            x = model.step(x, u)
            visited.append(x.copy())
    visited = np.concatenate(visited)
    visited = visited[np.all(np.abs(visited) <= BOX, axis=1)]
    loss = fit(net, np.concatenate([box, visited]), K, args.steps - args.steps // 2, rng)
    check = rng.uniform(-1, 1, (4096, 4)) * BOX
    with torch.no_grad():
        err = np.abs(net(torch.from_numpy(check / BOX)).numpy() - check @ K.T).max()
    torch.save({k: v.detach().clone() for k, v in net.state_dict().items()}, args.out_dir / "policy.pt")
    print(
        f"K = {np.array2string(K, precision=4)}; last loss {loss:.2e}; max |pi(x) - K x| over the box "
        f"{err:.4f} rad; {time.perf_counter() - started:.1f} s -> {args.out_dir}"
    )


if __name__ == "__main__":
    main()
