# The double integrator of double-integrator.yaml on a slope: a constant push (gravity along
# the slope, or a steady wind) that the linear model carries as an affine term,
#     x+ = A x + B u + offset,   offset = B g = [-0.05, -0.1]   (g = -0.1 held over the step)
# The same LQR clone has to hold it: the loop rests where pi(x*) = 0.1, off the origin
# (position x* = -0.25), and everything is certified and attacked around that point.
nncert: 1
name: double-integrator-gravity
plant:
  state_names: [position, velocity]
  A:
    - [1.0, 1.0]
    - [0.0, 1.0]
  B: [0.5, 1.0]
  offset: [-0.05, -0.1]        # x+ = A x + B u + offset
  D_w: [1.0, 0.0]              # the position measurement is attacked
limits:
  x: {position: 2.0}
  u: [3.0]
attack:
  w_inf: 0.05
watch: position
policy:
  file: ../examples/double_integrator/lqr_clone.pt
  activation: relu
