"""Checks on the exported cart-pole policy (nncert_cli/data/cartpole_policy.pt).

    python examples/cartpole/check_policy.py [--policy PATH] [--config PATH] [--activation Tanh]

(a) closed loop u = clip(force_scale * net(x / obs_scale), -force_scale, force_scale) on the
    NONLINEAR model from random initial states in [-0.05, 0.05]^4 for many steps;
(b) the equilibrium x* = [eta*, 0, 0, 0] of the linearised closed loop, pi(x*) = 0;
(c) the Jacobian K0 of the force map at x* (w.r.t. the unscaled state) and rho(A + B K0).
Exits non-zero if (a), (b) or (c) fails.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import yaml
from scipy.optimize import brentq

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from nncert_cli.loop import cartpole  # noqa: E402

HERE = Path(__file__).resolve().parent


ACTIVATIONS = {"ReLU": torch.nn.ReLU, "Tanh": torch.nn.Tanh}


def load_net(path: Path, activation: str = "ReLU") -> torch.nn.Sequential:
    sd = torch.load(path, map_location="cpu", weights_only=True)
    act = ACTIVATIONS[activation]
    net = torch.nn.Sequential(
        torch.nn.Linear(4, 16), act(), torch.nn.Linear(16, 16), act(), torch.nn.Linear(16, 1)
    ).double()
    net.load_state_dict(sd)
    return net.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", type=Path, default=REPO / "nncert_cli" / "data" / "cartpole_policy.pt")
    ap.add_argument("--config", type=Path, default=HERE / "config.yaml")
    ap.add_argument("--n-init", type=int, default=100)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--activation", choices=sorted(ACTIVATIONS), default="ReLU", help="the hidden activation")
    args = ap.parse_args(argv)

    cfg = yaml.safe_load(args.config.read_text())["env"]
    scale = np.asarray(cfg["obs_scale"], dtype=np.float64)
    fs = float(cfg["force_scale"])
    a_lo, a_hi = (float(v) for v in cfg["action_clip"])
    eta_lim = float(cfg["eta_limit"])
    th_lim = float(cfg["theta_limit_deg"]) * np.pi / 180.0
    net = load_net(args.policy, args.activation)
    np.set_printoptions(precision=6, suppress=False, linewidth=120)

    def action(x: np.ndarray) -> np.ndarray:  # unclipped action units, x (..., 4)
        with torch.no_grad():
            return net(torch.as_tensor(x / scale, dtype=torch.float64)).numpy()[..., 0]

    def force(x: np.ndarray) -> np.ndarray:
        return fs * np.clip(action(x), a_lo, a_hi)

    ok = True
    print(f"policy {args.policy}")
    print(f"obs_scale {scale.tolist()}  force = {fs} * clip(net(x/obs_scale), {a_lo}, {a_hi})")

    # (a) nonlinear closed loop
    rng = np.random.default_rng(args.seed)
    x = rng.uniform(float(cfg["init_low"]), float(cfg["init_high"]), size=(args.n_init, 4))
    alive = np.ones(args.n_init, dtype=bool)
    max_abs = np.zeros((args.n_init, 4))
    max_abs_u = 0.0
    tail = max(args.steps // 10, 1)
    tail_max = np.zeros((args.n_init, 4))
    for k in range(args.steps):
        u = force(x)
        max_abs_u = max(max_abs_u, float(np.max(np.abs(u[alive])))) if alive.any() else max_abs_u
        x = cartpole.step(x, u)
        max_abs = np.maximum(max_abs, np.where(alive[:, None], np.abs(x), 0.0))
        if k >= args.steps - tail:
            tail_max = np.maximum(tail_max, np.abs(x))
        alive &= (np.abs(x[:, 0]) <= eta_lim) & (np.abs(x[:, 2]) <= th_lim)
        x = np.where(alive[:, None], x, 0.0)  # freeze failed runs (counted as failures)
    n_ok = int(alive.sum())
    print(f"(a) nonlinear closed loop, {args.n_init} initial states in U[-0.05,0.05]^4, {args.steps} steps:")
    print(f"    success {n_ok}/{args.n_init}")
    print(
        f"    max |theta| = {np.rad2deg(max_abs[:, 2].max()):.4f} deg,  max |eta| = {max_abs[:, 0].max():.4f} m,"
        f"  max |u| = {max_abs_u:.4f} N"
    )
    print(
        f"    last {tail} steps: max |eta| = {tail_max[alive, 0].max() if n_ok else np.nan:.6f} m,"
        f"  max |theta| = {np.rad2deg(tail_max[alive, 2].max()) if n_ok else np.nan:.3e} deg"
    )
    ok &= n_ok == args.n_init

    # (b) equilibrium of the linearised closed loop: A x* + B pi(x*) = x* with x* = [eta*, 0, 0, 0]
    def f(eta: float) -> float:
        return float(action(np.array([eta, 0.0, 0.0, 0.0])))

    grid = np.linspace(-10.0, 10.0, 40001)
    vals = action(np.stack([grid, 0 * grid, 0 * grid, 0 * grid], -1))
    idx = np.nonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))[0]
    print(f"(b) sign changes of pi([eta,0,0,0]) on eta in [-10, 10]: {len(idx)}")
    if len(idx) == 0:
        print("    no root: FAIL")
        return 1
    roots = [brentq(f, grid[i], grid[i + 1], xtol=1e-15, rtol=1e-15) for i in idx]
    eta_star = min(roots, key=abs)
    if len(roots) > 1:
        print(f"    roots {roots}; using the one nearest 0")
    x_star = np.array([eta_star, 0.0, 0.0, 0.0])
    u_star = float(force(x_star))
    print(f"    x* = {x_star}")
    print(f"    u* = pi(x*) = {u_star:.3e} N  (action {f(eta_star):.3e})")

    # (c) Jacobian of the force map at x* (w.r.t. the unscaled state) and rho(A + B K0)
    xt = torch.tensor(x_star, dtype=torch.float64, requires_grad=True)
    a = net(xt / torch.as_tensor(scale))[0]
    assert a_lo < float(a.detach()) < a_hi
    (g,) = torch.autograd.grad(a, xt)
    K0 = fs * g.numpy()[None, :]
    # Analytic cross-check: fs * W3 D2 W2 D1 W1 diag(1/scale), D the activation's derivative
    W1, b1 = net[0].weight.detach().numpy(), net[0].bias.detach().numpy()
    W2, b2 = net[2].weight.detach().numpy(), net[2].bias.detach().numpy()
    W3 = net[4].weight.detach().numpy()
    tanh = args.activation == "Tanh"
    sigma = np.tanh if tanh else (lambda z: np.maximum(z, 0.0))
    dsigma = (lambda z: 1.0 - np.tanh(z) ** 2) if tanh else (lambda z: (z > 0).astype(float))
    z1 = W1 @ (x_star / scale) + b1
    z2 = W2 @ sigma(z1) + b2
    K_an = fs * W3 @ np.diag(dsigma(z2)) @ W2 @ np.diag(dsigma(z1)) @ W1 @ np.diag(1 / scale)
    assert np.allclose(K0, K_an, rtol=1e-10, atol=1e-12)
    margin = min(np.min(np.abs(z1)), np.min(np.abs(z2)))
    A, B = cartpole.linearised()
    Acl = A + B @ K0
    eig = np.linalg.eigvals(Acl)
    rho = float(np.max(np.abs(eig)))
    print(f"(c) K0 = {K0[0]}  (N per unit of [eta, eta_dot, theta, theta_dot])")
    if tanh:
        print(f"    max |pre-activation| at x* = {max(np.abs(z1).max(), np.abs(z2).max()):.3e}")
    else:
        print(
            f"    active ReLUs: layer1 {int((z1 > 0).sum())}/16, layer2 {int((z2 > 0).sum())}/16;"
            f" min |pre-activation| at x* = {margin:.3e}"
        )
    print(f"    eig(A + B K0) = {eig}")
    print(f"    |eig| = {np.abs(eig)}")
    print(f"    rho(A + B K0) = {rho:.6f}  ->  {'OK' if rho < 1 else 'FAIL'}")
    ok &= rho < 1
    print("ALL CHECKS PASSED" if ok else "SOME CHECK FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
