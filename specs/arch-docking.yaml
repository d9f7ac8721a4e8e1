# ARCH-COMP's spacecraft docking (AINNCS category, since 2022), rebuilt from its public model
# file: the network examples/arch_docking/model.onnx (see the README there): a linear input map,
# two tanh layers of 256, a linear layer to 4 and a projection to (F_x, F_y), squashed by tanh
# (so |F| <= 1 N per axis). Its inputs are the four states.
# The benchmark's dynamics, the Clohessy-Wiltshire equations of the deputy about the chief in
# its orbit (linear; m = 12 kg, mean motion n = 0.001027 rad/s), sampled at the benchmark's
# control period of 1 s:
#     s_x'' = 2 n s_y' + 3 n^2 s_x + F_x / m,    s_y'' = -2 n s_x' + F_y / m
# The benchmark's requirement, |v| <= 0.2 + 2 n |s| (speeds in m/s, positions in m), is not
# linear; nncert checks the regular octagon inscribed in the disc |v| <= 0.2 (its corners on the
# circle: |v_x|, |v_y| <= 0.2 cos(pi/8), |v_x +- v_y| <= 0.2 sqrt(2) cos(pi/8)), which implies it
# everywhere. The attacker spoofs the relative position the deputy measures by up to w metres.
# The network does not stabilise the loop's rest point (nncert says so): what the attack and
# Monte Carlo reach is the honest answer here, not a certificate.
nncert: 1
name: arch-docking
units:
  x: [m, m, m/s, m/s]
  y: [m, m, m/s, m/s]
  w: [m, m]
  u: [N, N]
plant:
  state_names: [s_x, s_y, v_x, v_y]
  continuous: true
  dt: 1.0
  A:
    - [0.0, 0.0, 1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
    - [3.164187e-06, 0.0, 0.0, 0.002054]   # 3 n^2, 2 n (n = 0.001027)
    - [0.0, 0.0, -0.002054, 0.0]
  B:
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [0.08333333333333333, 0.0]   # 1 / m
    - [0.0, 0.08333333333333333]
  D_w: [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]   # the measured position is spoofed
limits:
  x: {v_x: 0.1847, v_y: 0.1847}   # 0.2 cos(pi/8) = 0.18478, rounded down
  z:
    - {row: {v_x: 1.0, v_y: 1.0}, lo: -0.2613, hi: 0.2613, name: v_diag}   # 0.2 sqrt(2) cos(pi/8) = 0.26131, rounded down
    - {row: {v_x: 1.0, v_y: -1.0}, lo: -0.2613, hi: 0.2613, name: v_anti}
attack:
  w_inf: 0.1                       # metres of position spoofing
watch: v_x
policy:
  file: ../examples/arch_docking/model.onnx
