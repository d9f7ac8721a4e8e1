# Adaptive cruise control with a safe following distance (gallery): acc-following.yaml's loop
# (absolute coordinates). x = [gap D (m), ego speed v (m/s), ego acceleration a (m/s^2)]; the
# lead car drives at 20 m/s, which enters the model as a constant term:
#     D' = 20 - v,   v' = a,   a' = (u - a) / 0.5       (continuous time, sampled at dt = 0.1 s)
# so `plant.offset` carries it (discretised with the same zero-order hold as u). The policy is
# acc.yaml's LQR clone: it sees the gap error D - 10 - 1.5 v, the relative speed 20 - v and a,
# here through C and `policy.input.offset`. Its own equilibrium: v* = 20 m/s, D* = 40 m.
# The requirement is a safe following distance, a limit on a combination of the states:
#     D >= 10 + 1.4 v   (the gap never shorter than 10 m plus 1.4 s of travel at the ego speed)
nncert: 1
name: acc-safe-gap
units:
  x: [m, m/s, m/s^2]
  y: [m, m/s, m/s^2]
  w: [m, m/s]
  u: [m/s^2]
plant:
  state_names: [D, v, a]
  continuous: true
  dt: 0.1
  A:
    - [0.0, -1.0, 0.0]         # D' = v_lead - v
    - [0.0, 0.0, 1.0]          # v' = a
    - [0.0, 0.0, -2.0]         # a' = (u - a) / tau, tau = 0.5 s
  B: [0.0, 0.0, 2.0]
  offset: [20.0, 0.0, 0.0]     # the lead's speed, 20 m/s
  B_w: [[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]   # the lead's speed varies by a little (w[1], m/s)
  C:
    - [1.0, -1.5, 0.0]         # D - h v (h = 1.5 s)
    - [0.0, -1.0, 0.0]         # -v
    - [0.0, 0.0, 1.0]          # a
  D_w: [[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]   # the radar's gap is spoofed (w[0], m)
limits:
  z:                           # lo <= row . x <= hi over the states (in their units), by name
    - {row: {D: 1.0, v: -1.4}, lo: 10.0, name: safe_gap}   # D - 1.4 v >= 10 (at x*: 40 - 28 = 12)
attack:
  w_inf: 0.1                   # metres of radar spoofing
  noise: {1: 0.05}             # the lead's speed varies by up to 0.05 m/s, not scaled by --w
watch: safe_gap
policy:
  file: ../examples/acc/policy.pt
  activation: relu
  input:
    offset: [10.0, -20.0, 0.0]   # the network sees [D - 10 - 1.5 v, 20 - v, a] ...
    scale: [0.125, 0.25, 0.3333333333333333]   # ... / [8 m, 4 m/s, 3 m/s^2] (examples/acc/train.py BOX)
  output:
    clip: [-3.0, 3.0]
certify:
  start: {D: 40.0, v: 20.0}    # where the equilibrium search starts (at 0 the policy saturates)
