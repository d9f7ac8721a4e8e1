# expect: malformed YAML
nncert: 1
name: "unclosed
plant: {A: [[0.5]], B: [1.0]}
policy: {file: policy.pt}
