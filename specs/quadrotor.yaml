# The 6-state quadrotor of the closed-loop reachability literature, linearised about hover and
# Euler-discretised with dt = 0.1 s: state [px, py, pz, vx, vy, vz] (m, m/s), control
# [tan(theta), tan(phi), tau - g] (pitch, roll, thrust above hover, m/s^2), g = 9.81.
# Gravity is a constant input -g dt on vz, which is B [0, 0, -g]: the network outputs the thrust
# above hover, so the constant is part of the control and the model is exact.
# Policy: an LQR controller (Q = I, R = I) saturated to |tan| <= tan(20 deg), 0 <= tau <= 2g,
# behaviour-cloned into a 2x32 ReLU network (examples/quadrotor/clone_lqr.py).
# The attack is on the three position measurements (one channel each); the requirement is on
# the position.
nncert: 1
name: quadrotor
plant:
  state_names: [px, py, pz, vx, vy, vz]
  A:
    - [1.0, 0.0, 0.0, 0.1, 0.0, 0.0]
    - [0.0, 1.0, 0.0, 0.0, 0.1, 0.0]
    - [0.0, 0.0, 1.0, 0.0, 0.0, 0.1]
    - [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    - [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
  B:
    - [0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0]
    - [0.981, 0.0, 0.0]        # g dt
    - [0.0, -0.981, 0.0]       # -g dt
    - [0.0, 0.0, 0.1]          # dt
  D_w:                         # y = x + D_w w: px, py, pz measurements attacked
    - [1.0, 0.0, 0.0]
    - [0.0, 1.0, 0.0]
    - [0.0, 0.0, 1.0]
    - [0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0]
limits:
  x: {px: 1.0, py: 1.0, pz: 1.0}
attack:
  w_inf: 0.1
watch: pz
policy:
  file: ../examples/quadrotor/lqr_clone.pt   # relative to this file
  activation: relu             # a state dict does not record its activations: say which
  output:
    clip: [[-0.36397023426620234, -0.36397023426620234, -9.81], [0.36397023426620234, 0.36397023426620234, 9.81]]
