# expect: malformed YAML
# A PyYAML python/object tag: yaml.safe_load must refuse it instead of calling os.system.
nncert: 1
plant: !!python/object/apply:os.system ["touch MARKER"]
policy: {file: policy.pt}
