"""The closed loop: plant, problem, equilibrium, transfer matrices, initial set, what every
method needs first (`setup`), and the loop in time (`simulate`, `simulators`)."""
