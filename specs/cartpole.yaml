# The cart-pole case study of the paper (Appendix B), with the shipped PPO policy.
# Linearised Euler model around the upright pole, tau = 0.02 s, g = 9.8, M = 1, m = 0.1, l = 0.5.
# The attack is on the pole-angle measurement (D_w = e3); the requirement is on the pole angle.
nncert: 1
name: cartpole
units:
  # The paper's normalisation: attack level and x / y limits in multiples of 0.014 degrees.
  scale: 2.443460952792061e-04   # radians
  name: 0.014 deg
plant:
  state_names: [eta, eta_dot, theta, theta_dot]
  A:
    - [1.0, 0.02, 0.0, 0.0]
    - [0.0, 1.0, -0.014341463414634152, 0.0]   # -3 m g tau / (4M + m)
    - [0.0, 0.0, 1.0, 0.02]
    - [0.0, 0.0, 0.3155121951219513, 1.0]      # 3 (M + m) g tau / ((4M + m) l)
  B: [0.0, 0.019512195121951223, 0.0, -0.02926829268292683]   # 4 tau/(4M+m), -3 tau/((4M+m) l)
  D_w: [0.0, 0.0, 1.0, 0.0]    # y = x + D_w w: the angle measurement is attacked
  # The true plant: the nonlinear Euler model of Appendix B (u0 is the force, N), the same as
  # `simulator: cartpole`; `certify --plant nonlinear` certifies it.
  dynamics:
    x_next:
      - "eta + tau*eta_dot"
      - "eta_dot + tau*(4/3*m*l**2*theta_dot**2*sin(theta) - m*g*l*sin(theta)*cos(theta) + 4/3*l*u0)
         / (4/3*(M + m)*l - m*l*cos(theta)**2)"
      - "theta + tau*theta_dot"
      - "theta_dot + tau*(-m*l*theta_dot**2*sin(theta)*cos(theta) + (M + m)*g*sin(theta) - cos(theta)*u0)
         / (4/3*(M + m)*l - m*l*cos(theta)**2)"
    params: {g: 9.8, M: 1.0, m: 0.1, l: 0.5, tau: 0.02}
limits:
  x: {theta: 50}
attack:
  w_inf: 1.0
watch: theta
simulator: cartpole            # the true nonlinear plant, for `--plant nonlinear`
policy:
  file: ../nncert_cli/data/cartpole_policy.pt   # relative to this file
  activation: relu             # a state dict does not record its activations: say which
  input:
    scale: [0.4166666666666667, 0.3333333333333333, 4.761904761904762, 0.3333333333333333]  # 1 / obs_scale
  output:
    scale: 10.0                # action in [-1, 1] -> force in N
    clip: [-10.0, 10.0]        # the environment clips the action: a saturation
