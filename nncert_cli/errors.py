"""The one exception family of nncert. Only the CLI turns these into exit codes."""


class NNCertError(Exception):
    """Base class: a problem with the user's input that nncert can name in one line."""


class SpecError(NNCertError):
    """The YAML spec (or a value overriding it) is malformed."""


class PolicyError(NNCertError):
    """The policy file cannot be read as a ReLU MLP that fits the spec."""


class DataError(NNCertError):
    """Trajectory data for `nncert learn` is malformed."""


def require_file(path, what: str, error: type[NNCertError]) -> None:
    """Raise `error` unless `path` names an existing regular file ('what' names it: 'spec file')."""
    try:
        exists, is_file = path.exists(), path.is_file()
    except (OSError, ValueError) as exc:  # e.g. a name too long for the file system
        raise error(f"{path}: cannot access the {what} ({getattr(exc, 'strerror', None) or exc})") from None
    if not exists:
        raise error(f"{what} not found: {path}")
    if not is_file:
        raise error(f"{what} is not a regular file: {path}")
