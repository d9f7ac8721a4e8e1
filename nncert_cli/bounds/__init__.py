"""Bounds of the network over a set: CROWN (`crown`) and its back-substitution (`backsub`)."""
