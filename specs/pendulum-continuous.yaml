# The inverted pendulum of specs/pendulum.yaml in continuous time: dtheta/dt = omega,
# domega/dt = g/l sin(theta) - c omega + u, sampled every dt = 0.05 s with the torque held
# (a zero-order hold), the same LQR clone in the loop. `certify --plant nonlinear` encloses the
# sampled map of the flow (bounds/flow.py); A and B are the flow's linearisation at the origin,
# discretised. The attack is on the angle measurement; |theta| <= 0.5 rad.
nncert: 1
name: pendulum-continuous
units:
  name: rad
plant:
  state_names: [theta, omega]
  continuous: true
  dt: 0.05
  dynamics:
    dx:
      - "omega"
      - "g_l*sin(theta) - c*omega + u0"
    params: {g_l: 9.81, c: 0.1}
  D_w: [1.0, 0.0]              # y = x + D_w w: the angle measurement is attacked
limits:
  x: {theta: 0.5}
attack:
  w_inf: 0.05
watch: theta
policy:
  file: ../examples/pendulum/lqr_clone.pt   # relative to this file
  activation: relu             # a state dict does not record its activations: say which
