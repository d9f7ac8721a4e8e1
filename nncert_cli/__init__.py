"""nncert: certify a neural-network control policy in a feedback loop under persistent attack."""

__version__ = "0.1.0"
