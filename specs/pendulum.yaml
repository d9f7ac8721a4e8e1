# An inverted pendulum on its true nonlinear dynamics, with an LQR controller (Q = diag(10, 1),
# R = 1) behaviour-cloned into a 2x32 ReLU network (examples/pendulum/clone_lqr.py).
# x = [theta, omega] (rad, rad/s, theta = 0 upright), Euler step dt = 0.05 s, g/l = 9.81,
# damping c = 0.1, u the torque per unit inertia. The attack is on the angle measurement; the
# requirement is |theta| <= 0.5 rad, where sin(theta) falls 4% below theta.
# `certify --plant nonlinear` certifies the dynamics below; A and B are their Jacobian at the origin.
nncert: 1
name: pendulum
units:
  name: rad
plant:
  state_names: [theta, omega]
  dynamics:
    x_next:
      - "theta + dt*omega"
      - "omega + dt*(g_l*sin(theta) - c*omega + u0)"
    params: {dt: 0.05, g_l: 9.81, c: 0.1}
  D_w: [1.0, 0.0]              # y = x + D_w w: the angle measurement is attacked
limits:
  x: {theta: 0.5}
attack:
  w_inf: 0.05
watch: theta
policy:
  file: ../examples/pendulum/lqr_clone.pt   # relative to this file
  activation: relu             # a state dict does not record its activations: say which
