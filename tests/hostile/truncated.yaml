# expect: malformed YAML
# The base spec cut off in the middle of a flow sequence, as an interrupted copy leaves it.
nncert: 1
name: truncated
plant:
  A:
    - [1.0, 0.02, 0.0, 0.0]
    - [0.0, 1.0, -0.014341463414634152, 0.0]
    - [0.0, 0.0, 1.0, 0.
