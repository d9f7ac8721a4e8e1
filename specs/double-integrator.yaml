# The double integrator of the closed-loop reachability literature, with an LQR controller
# (Q = I, R = 1) behaviour-cloned into a 2x32 ReLU network (examples/double_integrator/clone_lqr.py).
# x = [position, velocity], dt = 1; the attack is on the position measurement; the requirement
# is on the position and on the control (|u| <= 3).
nncert: 1
name: double-integrator
plant:
  state_names: [position, velocity]
  A:
    - [1.0, 1.0]
    - [0.0, 1.0]
  B: [0.5, 1.0]
  D_w: [1.0, 0.0]              # y = x + D_w w: the position measurement is attacked
limits:
  x: {position: 2.0}
  u: [3.0]
attack:
  w_inf: 1.0
watch: position
policy:
  file: ../examples/double_integrator/lqr_clone.pt   # relative to this file
  activation: relu             # a state dict does not record its activations: say which
