# Training config for the cart-pole PPO policy (examples/cartpole/train_ppo.py).
# The exported network maps the SCALED observation x / obs_scale to an action in
# [-1, 1] units; the applied force is clip(force_scale * action, -force_scale, force_scale).

seed: 0
total_timesteps: 2000000

env:
  tau: 0.02                        # Euler step of nncert_cli.loop.cartpole.step (fixed there)
  obs_scale: [2.4, 3.0, 0.21, 3.0] # observation = state / obs_scale (no VecNormalize)
  force_scale: 10.0                # force (N) = force_scale * action
  action_clip: [-1.0, 1.0]         # action units (force clipped to [-10, 10] N)
  init_low: -0.05                  # initial state ~ U[init_low, init_high]^4
  init_high: 0.05
  eta_limit: 2.4                   # terminate when |eta| > eta_limit (m)
  theta_limit_deg: 12.0            # terminate when |theta| > theta_limit_deg
  max_episode_steps: 1000          # truncation

# Modified quadratic reward r = 2 - (x'Qx + u'Ru) / (x_lim'Q x_lim + u_lim'R u_lim),
# with u the force in N.
reward:
  Q: [1.0, 0.1, 10.0, 0.1]         # diagonal of Q
  R: 0.01                          # force units (N^-2)
  x_lim: [2.4, 3.0, 0.21, 3.0]
  u_lim: 10.0

ppo:
  learning_rate: 0.0003
  n_steps: 2048
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs:
    net_arch:
      pi: [16, 16]
      vf: [64, 64]
    activation_fn: ReLU
    log_std_init: -0.5
