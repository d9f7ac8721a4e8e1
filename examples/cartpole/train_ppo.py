"""Train a PPO cart-pole policy on the nonlinear model of nncert_cli.loop.cartpole and export it.

Usage (from the repository root):

    python examples/cartpole/train_ppo.py                       # full run from config.yaml
    python examples/cartpole/train_ppo.py --timesteps 5000 --out-dir /tmp/cp_smoke
    python examples/cartpole/train_ppo.py --activation Tanh --timesteps 400000 \
        --prefix cartpole_tanh        # the shipped Tanh case (SB3's default activation), ~5 CPU min

Outputs (in --out-dir, default nncert_cli/data; names start with --prefix, default cartpole):
  <prefix>_policy.pt  plain float64 state dict of
                      Sequential(Linear(4,16), act, Linear(16,16), act, Linear(16,1)),
                      act the activation (ReLU unless --activation says otherwise),
                      mapping state / obs_scale to the action in [-1, 1] units
                      (force = clip(force_scale * action, -force_scale, force_scale)).
  <prefix>_ppo.zip    the SB3 model (without rollout buffer), if it is under 1 MB; its
                      metadata records the activation, so nncert reads it without being told.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from nncert_cli.loop import cartpole  # noqa: E402

HERE = Path(__file__).resolve().parent
DEFAULT_CONFIG = HERE / "config.yaml"
DEFAULT_OUT = REPO / "nncert_cli" / "data"


class CartPoleEnv(gym.Env):
    """Cart-pole on the nonlinear Euler model with a continuous force action."""

    metadata = {"render_modes": []}

    def __init__(self, env_cfg: dict, reward_cfg: dict):
        super().__init__()
        if abs(float(env_cfg.get("tau", 0.02)) - cartpole.CartPoleParams().tau) > 1e-12:
            raise ValueError("tau is fixed by nncert_cli.loop.cartpole.CartPoleParams")
        self.obs_scale = np.asarray(env_cfg["obs_scale"], dtype=np.float64)
        self.force_scale = float(env_cfg["force_scale"])
        self.a_low, self.a_high = (float(v) for v in env_cfg["action_clip"])
        self.init_low = float(env_cfg["init_low"])
        self.init_high = float(env_cfg["init_high"])
        self.eta_limit = float(env_cfg["eta_limit"])
        self.theta_limit = float(env_cfg["theta_limit_deg"]) * np.pi / 180.0
        self.max_steps = int(env_cfg["max_episode_steps"])

        self.Q = np.diag(np.asarray(reward_cfg["Q"], dtype=np.float64))
        self.R = float(reward_cfg["R"])
        x_lim = np.asarray(reward_cfg["x_lim"], dtype=np.float64)
        u_lim = float(reward_cfg["u_lim"])
        self.cost_norm = float(x_lim @ self.Q @ x_lim + self.R * u_lim**2)

        self.action_space = gym.spaces.Box(self.a_low, self.a_high, (1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32)
        self.state = np.zeros(4)
        self.t = 0

    def _obs(self) -> np.ndarray:
        return (self.state / self.obs_scale).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(self.init_low, self.init_high, size=4)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], self.a_low, self.a_high))
        u = self.force_scale * a
        x = self.state
        cost = float(x @ self.Q @ x + self.R * u * u)
        reward = 2.0 - cost / self.cost_norm
        self.state = cartpole.step(x, np.asarray(u))
        self.t += 1
        eta, theta = self.state[0], self.state[2]
        terminated = bool(abs(eta) > self.eta_limit or abs(theta) > self.theta_limit)
        truncated = bool(self.t >= self.max_steps and not terminated)
        return self._obs(), reward, terminated, truncated, {}


class ProgressLog(BaseCallback):
    """Print episode statistics and throughput once per rollout."""

    def __init__(self):
        super().__init__()
        self.t0 = time.time()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.ep_info_buffer
        if buf:
            lens = [e["l"] for e in buf]
            rews = [e["r"] for e in buf]
            dt = time.time() - self.t0
            print(
                f"steps {self.num_timesteps:>8d}  ep_len {np.mean(lens):7.1f}  ep_rew {np.mean(rews):8.2f}"
                f"  {self.num_timesteps / max(dt, 1e-9):6.0f} steps/s  {dt:7.1f}s",
                flush=True,
            )


def actor_sequential(model: PPO, activation: type[torch.nn.Module]) -> torch.nn.Sequential:
    """The deterministic actor (policy_net then action_net) as a float64 Sequential."""
    pn = model.policy.mlp_extractor.policy_net
    lins = [m for m in pn if isinstance(m, torch.nn.Linear)] + [model.policy.action_net]
    acts = [m for m in pn if not isinstance(m, torch.nn.Linear)]
    assert len(lins) == 3 and all(type(m) is activation for m in acts) and len(acts) == 2
    net = torch.nn.Sequential(
        torch.nn.Linear(4, 16), activation(), torch.nn.Linear(16, 16), activation(), torch.nn.Linear(16, 1)
    ).double()
    with torch.no_grad():
        for dst, src in zip((net[0], net[2], net[4]), lins):
            dst.weight.copy_(src.weight.detach().double())
            dst.bias.copy_(src.bias.detach().double())
    return net


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    ap.add_argument("--timesteps", type=int, default=None, help="override total_timesteps")
    ap.add_argument("--seed", type=int, default=None, help="override seed")
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT)
    ap.add_argument(
        "--activation",
        choices=["ReLU", "Tanh"],
        default=None,
        help="hidden activation (default: the config's; Tanh is SB3's own default)",
    )
    ap.add_argument("--prefix", default="cartpole", help="output file names start with this")
    ap.add_argument("--config-out", type=Path, default=None, help="write the effective config here")
    args = ap.parse_args(argv)

    cfg = yaml.safe_load(args.config.read_text())
    if args.timesteps is not None:
        cfg["total_timesteps"] = int(args.timesteps)
    if args.seed is not None:
        cfg["seed"] = int(args.seed)
    if args.activation is not None:
        cfg["ppo"]["policy_kwargs"]["activation_fn"] = args.activation
    seed = int(cfg["seed"])
    total = int(cfg["total_timesteps"])

    torch.set_num_threads(1)
    env = CartPoleEnv(cfg["env"], cfg["reward"])
    env = gym.wrappers.RecordEpisodeStatistics(env)

    ppo_cfg = copy.deepcopy(cfg["ppo"])
    pk = ppo_cfg.pop("policy_kwargs")
    pk["activation_fn"] = getattr(torch.nn, pk["activation_fn"])
    pk["net_arch"] = dict(pk["net_arch"])
    model = PPO("MlpPolicy", env, policy_kwargs=pk, seed=seed, device="cpu", verbose=0, **ppo_cfg)
    print(model.policy, flush=True)

    t0 = time.time()
    model.learn(total_timesteps=total, callback=ProgressLog())
    wall = time.time() - t0
    print(f"training done: {model.num_timesteps} steps in {wall:.1f}s ({model.num_timesteps / wall:.0f} steps/s)")

    # Export the deterministic actor and check it against SB3's own deterministic predict.
    net = actor_sequential(model, pk["activation_fn"])
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(256, 4)).astype(np.float32)
    sb3_act, _ = model.predict(obs, deterministic=True)
    with torch.no_grad():
        mine = net(torch.as_tensor(obs, dtype=torch.float64)).numpy()
    lo, hi = cfg["env"]["action_clip"]
    err = np.max(np.abs(np.clip(mine, lo, hi) - sb3_act))
    print(f"export check: max |clip(net(obs)) - sb3 predict| = {err:.2e}")
    assert err < 1e-5, err

    args.out_dir.mkdir(parents=True, exist_ok=True)
    state_dict = {k: v.detach().clone() for k, v in net.state_dict().items()}
    assert list(state_dict) == ["0.weight", "0.bias", "2.weight", "2.bias", "4.weight", "4.bias"]
    pt_path = args.out_dir / f"{args.prefix}_policy.pt"
    torch.save(state_dict, pt_path)
    print(f"saved {pt_path}")

    zip_path = args.out_dir / f"{args.prefix}_ppo.zip"
    model.save(zip_path, exclude=["rollout_buffer", "ep_info_buffer", "ep_success_buffer"])
    size = os.path.getsize(zip_path)
    if size >= 1_000_000:
        zip_path.unlink()
        print(f"SB3 zip is {size} bytes (>= 1 MB): not kept")
    else:
        print(f"saved {zip_path} ({size} bytes)")

    if args.config_out is not None:
        args.config_out.write_text(yaml.safe_dump(cfg, sort_keys=False))
        print(f"wrote effective config to {args.config_out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
