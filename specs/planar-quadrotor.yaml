# The planar quadrotor (x-z plane) linearised about hover, examples/planar_quadrotor/model.py:
# state [px, pz, theta, vx, vz, omega] (m, rad, m/s, rad/s), control [thrust above hover (N),
# pitch torque (N m)], mass 1 kg, pitch inertia 0.02 kg m^2, g = 9.81:
#   px' = vx, pz' = vz, theta' = omega, vx' = -g theta, vz' = u0 / m, omega' = u1 / I,
# sampled by a zero-order hold at dt = 0.05 s (continuous: true).
# Policy: the discrete LQR gain (Q = diag(1, 1, 1, 0.1, 0.1, 0.01), R = diag(0.1, 10)),
# behaviour-cloned into a 2x64 ReLU network that sees y / Y_BOX
# (examples/planar_quadrotor/clone_lqr.py). The px and pz measurements are spoofed (w in m);
# the requirement: |px| <= 0.5 m, |pz| <= 0.6 m, |theta| <= 0.5 rad, |thrust| <= 5 N,
# |torque| <= 0.5 N m.
nncert: 1
name: planar-quadrotor
units:
  x: [m, m, rad, m/s, m/s, rad/s]
  w: [m, m]
  u: [N, N m]
plant:
  state_names: [px, pz, theta, vx, vz, omega]
  continuous: true
  dt: 0.05
  A:
    - [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]     # px' = vx
    - [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]     # pz' = vz
    - [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]     # theta' = omega
    - [0.0, 0.0, -9.81, 0.0, 0.0, 0.0]   # vx' = -g theta (the tilted thrust)
    - [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]     # vz' = u0 / m
    - [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]     # omega' = u1 / I
  B:
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [1.0, 0.0]                         # 1 / m
    - [0.0, 50.0]                        # 1 / I
  D_w:                                   # y = x + D_w w: the px and pz measurements are spoofed
    - [1.0, 0.0]
    - [0.0, 1.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
limits:
  x: {px: 0.5, pz: 0.6, theta: 0.5}
  u: [5.0, 0.5]                          # thrust (N), torque (N m)
attack:
  w_inf: 0.03                      # m of spoofing: certified (see docs/reproduction.md for each method's level)
watch: px
policy:
  file: ../examples/planar_quadrotor/lqr_clone.pt   # relative to this file
  activation: relu                       # a state dict does not record its activations: say which
  input:
    scale: [0.6666666666666666, 0.6666666666666666, 1.6666666666666667, 0.6666666666666666, 0.8333333333333334, 0.3333333333333333]   # y / Y_BOX (model.py)
