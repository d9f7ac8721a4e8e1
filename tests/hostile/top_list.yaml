# expect: spec: expected a mapping, got list
- nncert: 1
- plant: {A: [[0.5]], B: [1.0]}
