# expect: spec: expected a mapping, got str
just some words, not a spec
