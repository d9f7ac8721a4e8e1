"""The one exception family of nncert. Only the CLI turns these into exit codes."""


class NNCertError(Exception):
    """Base class: a problem with the user's input that nncert can name in one line."""


class SpecError(NNCertError):
    """The YAML spec (or a value overriding it) is malformed."""


class PolicyError(NNCertError):
    """The policy file cannot be read as a ReLU MLP that fits the spec."""


class DataError(NNCertError):
    """Trajectory data for `nncert learn` is malformed."""
