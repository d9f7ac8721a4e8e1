"""nncert: certify a neural-network control policy in a feedback loop under persistent attack.

The front door of the library (the package `nncert_cli` holds the modules):

    import nncert
    cert = nncert.certify("specs/cartpole.yaml", w=1.0)             # spec units throughout
    nl = nncert.certify("specs/pendulum.yaml", plant="nonlinear")    # the true plant (plant.dynamics)
    levels = nncert.bisect("specs/cartpole.yaml", "10:100:10", methods=["alg1", "support"])
    hit = nncert.attack("specs/cartpole.yaml", w=8.0, method="best")  # every limited component
    runs = nncert.montecarlo("specs/cartpole.yaml", w=5.0, steps=100_000)
    cert.to_dict()                                                   # == `nncert certify --json`

Every call takes a spec path, a Spec or a dict, and `policy=` an nn.Sequential of Linear layers
and activations or a list of (W, b) pairs in memory. Errors are ValueErrors of the kinds below.
"""

from nncert_cli import __version__
from nncert_cli.api import (
    BisectResult,
    CertifyResult,
    SweepResult,
    attack,
    bisect,
    certify,
    load,
    montecarlo,
    policy_network,
)
from nncert_cli.errors import ArgumentError, DataError, NNCertError, NumericError, PolicyError, SpecError
from nncert_cli.spec.loader import Spec, default_spec_path, load_spec

__all__ = [
    "ArgumentError",
    "BisectResult",
    "CertifyResult",
    "DataError",
    "NNCertError",
    "NumericError",
    "PolicyError",
    "Spec",
    "SpecError",
    "SweepResult",
    "__version__",
    "attack",
    "bisect",
    "certify",
    "default_spec_path",
    "load",
    "load_spec",
    "montecarlo",
    "policy_network",
]
