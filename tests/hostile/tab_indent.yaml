# expect: malformed YAML
# A tab used for indentation (YAML forbids tabs there).
nncert: 1
plant:
	A: [[1.0]]
	B: [1.0]
policy:
  file: policy.pt
