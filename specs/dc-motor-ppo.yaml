# DC motor position loop with an SB3 PPO policy as a new user trains it: SB3's default network
# (MlpPolicy, Tanh 64-64), raw observations, the action clipped to the action space
# (examples/dc_motor/train.py).
# The motor is the textbook second-order model theta'' = (K_m V - theta') / tau (armature
# inductance neglected), tau = 0.1 s, K_m = 1 rad/s per V, sampled at dt = 0.01 s by a zero-order
# hold: with a = exp(-dt / tau),
#   A = [[1, tau (1 - a)], [0, a]],  B = K_m [dt - tau (1 - a), 1 - a].
# x = [angle (rad), rate (rad/s)], u = voltage (V). The encoder's angle is spoofed (D_w = e1);
# the requirement is on the angle.
nncert: 1
name: dc-motor-ppo
units:
  x: [rad, rad/s]
  w: [rad]
  u: [V]
plant:
  state_names: [angle, rate]
  A:
    - [1.0, 0.009516258196404039]
    - [0.0, 0.9048374180359596]
  B: [0.0004837418035959617, 0.09516258196404037]
  D_w: [1.0, 0.0]              # y = x + D_w w: the angle measurement is attacked
limits:
  x: {angle: 0.2}
attack:
  w_inf: 0.01                  # rad of encoder spoofing
watch: angle
policy:
  file: ../examples/dc_motor/ppo.zip   # an SB3 zip: it records its activation (Tanh)
  output:
    scale: 12.0                # action in [-1, 1] -> voltage (V)
    clip: [-12.0, 12.0]        # SB3's predict clips the action to the action space: a saturation
