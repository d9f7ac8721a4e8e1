"""Train the gallery's ACC policy: a ReLU network cloned from a saturated discrete LQR gain.

Usage (from anywhere):  python examples/acc/train.py [--steps 3000] [--out examples/acc/policy.pt]

The LQR gain is computed on the zero-order-hold model nncert certifies (python-control c2d of
examples/acc/model.py at dt = 0.1 s); the network (3 -> 32 -> 32 -> 1, ReLU) is fitted to K x on
states drawn from the operating box (the network sees x / BOX: policy.input.scale in the spec),
and the spec applies the actuator's saturation
(policy.output.clip = +-3 m/s^2). Runs in well under a minute on one thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import control
import numpy as np
import scipy.linalg
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import model  # noqa: E402

BOX = np.array([8.0, 4.0, 3.0])  # gap error (m), relative speed (m/s), acceleration (m/s^2)


def lqr_gain() -> np.ndarray:
    sysd = control.c2d(control.ss(model.A, model.B, np.eye(3), 0), model.DT, method="zoh")
    A, B = np.asarray(sysd.A), np.asarray(sysd.B)
    Q, R = np.diag([4.0, 1.0, 0.1]), np.array([[1.0]])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "policy.pt")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    K = lqr_gain()
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 32), torch.nn.ReLU(), torch.nn.Linear(32, 32), torch.nn.ReLU(), torch.nn.Linear(32, 1)
    ).double()
    # Biases start positive, so most neurons are active around the equilibrium: the network is
    # then nearly linear where the loop lives, and its kinks (where neurons switch) lie outside.
    with torch.no_grad():
        for layer in (net[0], net[2]):
            layer.bias.fill_(2.0)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    started = time.perf_counter()
    for _ in range(args.steps):
        # Half the batch near the equilibrium, where the certificate lives, half over the box.
        x = rng.uniform(-1, 1, (512, 3)) * BOX * np.where(rng.random((512, 1)) < 0.5, 0.1, 1.0)
        target = torch.from_numpy(x @ K.T)
        loss = torch.mean((net(torch.from_numpy(x / BOX)) - target) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    x = rng.uniform(-1, 1, (4096, 3)) * BOX
    with torch.no_grad():
        err = np.abs(net(torch.from_numpy(x / BOX)).numpy() - x @ K.T).max()
    torch.save({k: v.detach().clone() for k, v in net.state_dict().items()}, args.out)
    print(
        f"K = {np.array2string(K, precision=4)}; max |pi(x) - K x| over the box {err:.4f} m/s^2; "
        f"{args.steps} steps in {time.perf_counter() - started:.1f} s -> {args.out}"
    )


if __name__ == "__main__":
    main()
