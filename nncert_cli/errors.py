"""The one exception family of nncert, by kind. Only the CLI turns these into exit codes.

Every kind is also a ValueError (bad input, not a bug), so a library caller may write
`except ValueError`. Messages name the library's own field or argument (`attack.w_inf`,
`horizon`), never a command-line option: the CLI, which knows its options, adds those.

    NNCertError                  base: a problem with the user's input nncert names in one line
      SpecError                  the YAML spec (a file or a dict) is malformed
      PolicyError                the policy (a file, a module or weight arrays) does not fit
      DataError                  trajectory data for `learn` is malformed
      ArgumentError              a function argument (a CLI option) is out of its range
      NumericError               the input cannot be represented in float64 (overflow)

    FaultError                   not the input and not a bug: the run itself broke (a worker
                                 process killed); the CLI gives it an exit code of its own
"""

from __future__ import annotations

__all__ = [
    "ArgumentError",
    "DataError",
    "FaultError",
    "NNCertError",
    "NumericError",
    "PolicyError",
    "SpecError",
    "require_file",
]


class NNCertError(ValueError):
    """Base class: a problem with the user's input that nncert can name in one line."""


class SpecError(NNCertError):
    """The YAML spec (or a value overriding it) is malformed."""


class PolicyError(NNCertError):
    """The policy file cannot be read as a network that fits the spec."""


class DataError(NNCertError):
    """Trajectory data for `nncert learn` is malformed."""


class ArgumentError(NNCertError):
    """An argument of a library call is out of range: `argument` names the parameter (e.g.
    'horizon', 'w_inf', 'target'), `message` says what was expected. str() is
    'argument: message'; the CLI shows the option that set the argument instead."""

    def __init__(self, argument: str, message: str):
        super().__init__(f"{argument}: {message}")
        self.argument = argument
        self.message = message


class NumericError(NNCertError):
    """A value the computation needs overflows float64 (e.g. a policy whose Jacobian is inf):
    the input cannot be represented, so there is nothing sound to compute."""


class FaultError(RuntimeError):
    """The run broke for a reason outside nncert and its input (a worker process killed by a
    signal or the out-of-memory killer): one line, and what was done before it is kept."""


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
