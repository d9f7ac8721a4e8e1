# Lane keeping (gallery): the 4-state lateral model of a car at 20 m/s on a straight road
# (examples/lane_keeping/model.py), continuous-time matrices from a MATLAB file, sampled at
# dt = 0.05 s by a zero-order hold. The camera's lateral-offset measurement is attacked
# (w, in cm); the requirement: stay within 0.5 m of the lane centre, steer at most 15 degrees.
# The policy is a ReLU clone of a discrete LQR gain (examples/lane_keeping/train.py); the true
# car, with saturating tyres, is the simulator for attacks on `--plant nonlinear` and `learn`.
nncert: 1
name: lane-keeping
units:
  x: [m, m/s, deg, deg/s]
  w: [cm]
  u: [deg]
plant:
  state_names: [e_y, e_y_dot, e_psi, e_psi_dot]
  continuous: true
  dt: 0.05
  A: {file: ../examples/lane_keeping/plant.mat, key: A}
  B: {file: ../examples/lane_keeping/plant.mat, key: B}
  D_w: [1.0, 0.0, 0.0, 0.0]    # y = x + D_w w: the camera's e_y is attacked (w in m in the plant; the spec counts it in cm)
limits:
  x: {e_y: 0.5}
  u: [15.0]
attack:
  w_inf: 5.0                   # cm of camera offset
initial:
  box: {e_y: 0.1, e_psi: 1.0}  # start up to 10 cm and 1 degree off the lane
watch: e_y
simulator: ../examples/lane_keeping/model.py:step
policy:
  file: ../examples/lane_keeping/policy.pt
  activation: relu             # a state dict does not record its activations: say which
  input:
    scale: [1.0, 0.5, 5.0, 2.0]  # the network sees x / [1 m, 2 m/s, 0.2 rad, 0.5 rad/s] (train.py BOX)
