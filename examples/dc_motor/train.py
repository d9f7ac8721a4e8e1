"""Train an SB3 PPO policy on the DC motor of specs/dc-motor-ppo.yaml, as a new user would.

SB3's defaults throughout: ``PPO("MlpPolicy", env)`` (Tanh 64-64 actor and critic, default
hyperparameters), the raw state as the observation, an action in [-1, 1] that the environment
clips and scales to the voltage. The plant is the spec's own discrete-time linear model, read
from the spec, so the certified loop is the trained one.

Usage (from the repository root; about 2 CPU minutes, deterministic for a given seed):

    python examples/dc_motor/train.py                      # writes examples/dc_motor/ppo.zip
    python examples/dc_motor/train.py --timesteps 4096 --out /tmp/dc_smoke.zip

Output: the SB3 model without its rollout buffer (its metadata records the Tanh activation, so
nncert reads it without being told).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import PPO

HERE = Path(__file__).resolve().parent
SPEC = HERE.parents[1] / "specs" / "dc-motor-ppo.yaml"


class DCMotorEnv(gym.Env):
    """x[t+1] = A x + B u with u = V_max clip(a, -1, 1); reward -(angle^2 + 0.01 rate^2 + 0.001 a^2)."""

    metadata = {"render_modes": []}

    def __init__(self, A: np.ndarray, B: np.ndarray, v_max: float, steps: int = 200):
        super().__init__()
        self.A, self.B, self.v_max, self.steps = A, B, v_max, steps
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
        self.x = np.zeros(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform([-1.0, -2.0], [1.0, 2.0])  # rad, rad/s
        self.t = 0
        return self.x.astype(np.float32), {}

    def step(self, action):
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        reward = -float(self.x[0] ** 2 + 0.01 * self.x[1] ** 2 + 0.001 * a * a)
        self.x = self.A @ self.x + self.B * (self.v_max * a)
        self.t += 1
        return self.x.astype(np.float32), reward, False, self.t >= self.steps, {}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=81920)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "ppo.zip")
    args = ap.parse_args(argv)

    spec = yaml.safe_load(SPEC.read_text())
    A = np.asarray(spec["plant"]["A"], dtype=np.float64)
    B = np.asarray(spec["plant"]["B"], dtype=np.float64)
    v_max = float(spec["policy"]["output"]["scale"])

    torch.set_num_threads(1)
    env = gym.wrappers.RecordEpisodeStatistics(DCMotorEnv(A, B, v_max))
    model = PPO("MlpPolicy", env, seed=args.seed, device="cpu", verbose=0)
    t0 = time.time()
    model.learn(total_timesteps=args.timesteps)
    rew = np.mean([e["r"] for e in model.ep_info_buffer]) if model.ep_info_buffer else float("nan")
    print(f"{model.num_timesteps} steps in {time.time() - t0:.0f} s; mean episode reward {rew:.2f}")
    model.save(args.out, exclude=["rollout_buffer", "ep_info_buffer", "ep_success_buffer"])
    print(f"saved {args.out} ({args.out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
