# Adaptive cruise control (gallery): two-car following at a constant time gap of 1.5 s.
# x = [gap error e (m), relative speed v_lead - v_ego (m/s), ego acceleration (m/s^2)], the
# continuous-time model of examples/acc/model.py, sampled at dt = 0.1 s by a zero-order hold.
# The radar's distance is spoofed (w[0], metres); the lead car's acceleration is bounded noise
# (w[1], m/s^2). The policy is a ReLU clone of a discrete LQR gain (examples/acc/train.py),
# saturated at +-3 m/s^2 like the actuator.
nncert: 1
name: acc
units:
  x: [m, m/s, m/s^2]
  w: [m, m/s^2]
  u: [m/s^2]
plant:
  state_names: [gap_error, rel_speed, accel]
  continuous: true
  dt: 0.1
  A:
    - [0.0, 1.0, -1.5]         # e' = v_r - h a
    - [0.0, 0.0, -1.0]         # v_r' = a_lead - a
    - [0.0, 0.0, -2.0]         # a' = (u - a) / tau, tau = 0.5 s
  B: [0.0, 0.0, 2.0]
  B_w: [[0.0, 0.0], [0.0, 1.0], [0.0, 0.0]]   # the lead's acceleration drives v_r
  D_w: [[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]   # the radar's gap is spoofed
limits:
  x: {gap_error: 5.0}          # stay within 5 m of the desired gap
attack:
  w_inf: 0.1                   # metres of radar spoofing
  noise: {1: 0.05}             # the lead's acceleration, |a_lead| <= 0.05 m/s^2, not scaled by --w
initial:
  box: {gap_error: 0.5, rel_speed: 0.2}   # the loop may start 0.5 m and 0.2 m/s off its equilibrium
watch: gap_error
policy:
  file: ../examples/acc/policy.pt
  activation: relu             # a state dict does not record its activations: say which
  input:
    scale: [0.125, 0.25, 0.3333333333333333]   # the network sees x / [8 m, 4 m/s, 3 m/s^2] (train.py BOX)
  output:
    clip: [-3.0, 3.0]
