"""The policy u = pi(y): the network, its activations, the affine folds, and `readers/` for the files users save."""
