# ARCH-COMP's adaptive cruise control (AINNCS category, since 2019), rebuilt from its public
# model file: the 5 x 20 ReLU controller examples/arch_acc/controller_5_20.onnx (see the README
# there), inputs (v_set, T_gap, v_ego, D_rel, v_rel) with v_set = 30 m/s and T_gap = 1.4 s.
# The benchmark's cars, each x_i' = v_i, v_i' = g_i, g_i' = -2 g_i + 2 a_i - mu v_i^2 (mu = 1e-4):
# here the lead drives at a steady 20 m/s (its throttle a_lead = mu 20^2 / 2 holds the speed
# against the friction term) and the ego follows. The states are the benchmark's six less the
# pair's common position (an integrator that nothing feeds back; every requirement sees only
# D = x_lead - x_ego), and mu v^2 is linearised at 20 m/s, -mu v^2 ~ mu 20^2 - 2 mu 20 v, its
# constant part as plant.offset (the certificate holds for this linearised loop; the neglected
# mu (v - 20)^2 is 1e-4 m/s^3 per (m/s)^2 of speed deviation):
#     D' = v_L - v_E,  v_L' = g_L,  g_L' = -2 g_L - 0.004 v_L + 0.08,
#     v_E' = g_E,      g_E' = -2 g_E - 0.004 v_E + 0.04 + 2 u          (sampled at 0.1 s)
# The controller's own rest point behind a 20 m/s lead: D* = 43.27 m (nncert finds it).
# Requirement: the benchmark's safe distance D >= D_default + T_gap v_ego = 10 + 1.4 v_ego, for
# ever, while an attacker spoofs the radar's range D_rel by up to w metres.
nncert: 1
name: arch-acc
units:
  x: [m, m/s, m/s^2, m/s, m/s^2]
  y: [m/s, s, m/s, m, m/s]
  w: [m]
  u: [m/s^2]
plant:
  state_names: [D, v_lead, g_lead, v_ego, g_ego]
  continuous: true
  dt: 0.1                          # the benchmark's control period
  A:
    - [0.0, 1.0, 0.0, -1.0, 0.0]     # D' = v_lead - v_ego
    - [0.0, 0.0, 1.0, 0.0, 0.0]      # v_lead' = g_lead
    - [0.0, -0.004, -2.0, 0.0, 0.0]  # g_lead' = -2 g_lead + 2 a_lead - mu v_lead^2, linearised
    - [0.0, 0.0, 0.0, 0.0, 1.0]      # v_ego' = g_ego
    - [0.0, 0.0, 0.0, -0.004, -2.0]  # g_ego' = -2 g_ego + 2 u - mu v_ego^2, linearised
  B: [0.0, 0.0, 0.0, 0.0, 2.0]
  offset: [0.0, 0.0, 0.08, 0.0, 0.04]   # 2 a_lead + mu 20^2 and mu 20^2 (a_lead = 0.02 m/s^2)
  C:                               # the network's inputs less their constants (policy.input.offset)
    - [0.0, 0.0, 0.0, 0.0, 0.0]      # v_set (30 m/s)
    - [0.0, 0.0, 0.0, 0.0, 0.0]      # T_gap (1.4 s)
    - [0.0, 0.0, 0.0, 1.0, 0.0]      # v_ego
    - [1.0, 0.0, 0.0, 0.0, 0.0]      # D_rel
    - [0.0, 1.0, 0.0, -1.0, 0.0]     # v_rel = v_lead - v_ego
  D_w: [[0.0], [0.0], [0.0], [1.0], [0.0]]   # the radar's range D_rel is spoofed (w[0], m)
limits:
  z:
    - {row: {D: 1.0, v_ego: -1.4}, lo: 10.0, name: safe_gap}   # D - 1.4 v_ego >= 10 (at x*: 15.27)
attack:
  w_inf: 0.03                      # metres of range spoofing (certified; see docs/gallery.md)
watch: safe_gap
policy:
  file: ../examples/arch_acc/controller_5_20.onnx
  input:
    # The network sees [30, 1.4, v_ego, D_rel, v_rel]: the constants come in as -offset. The
    # MATLAB export also subtracts 1 from every input (its AverageImage; the benchmark's .mat
    # network, which every tool reads, has no such term): the extra -1 here undoes it.
    offset: [-31.0, -2.4, -1.0, -1.0, -1.0]
certify:
  start: {D: 43.3, v_lead: 20.0, v_ego: 20.0}   # near the rest point (several lie behind the lead)
