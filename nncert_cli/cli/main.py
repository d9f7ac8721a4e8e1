"""The `nncert` click group, and the one place errors become exit codes (codes in cli/app.py).

The commands live one per module and import only cli/app.py; this module imports them and adds
them to the group, so nothing imports back into it.
"""

from __future__ import annotations

import os
import sys

import click
import numpy as np

from nncert_cli import __version__
from nncert_cli.cli import attack_cmd, batch_cmd, bisect_cmd, certify_cmd, learn_cmd, montecarlo_cmd
from nncert_cli.cli.app import EXIT_FAIL, EXIT_INPUT, EXIT_INTERNAL, PARAMETER_OF
from nncert_cli.errors import ArgumentError, NNCertError


class InputError(click.ClickException):
    exit_code = EXIT_INPUT


class NNCertGroup(click.Group):
    def main(self, *args, **kwargs):
        # click prints usage errors over several lines; nncert promises one.
        try:
            return super().main(*args, standalone_mode=False, **kwargs) or 0
        except click.exceptions.Abort:
            click.echo("Error: aborted", err=True)
            sys.exit(EXIT_FAIL)
        except click.ClickException as exc:
            click.echo(f"Error: {' '.join(exc.format_message().split())}", err=True)
            sys.exit(exc.exit_code)

    def invoke(self, ctx):
        try:
            # Overflow is detected and reported by value (inconclusive, or a NumericError);
            # numpy's RuntimeWarnings about it would only be noise on stderr.
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                return super().invoke(ctx)
        except ArgumentError as exc:
            raise InputError(" ".join(self._argument_message(ctx, exc).split())) from None
        except NNCertError as exc:
            raise InputError(" ".join(str(exc).split())) from None  # always one line
        except (click.ClickException, click.exceptions.Exit, click.exceptions.Abort, SystemExit):
            raise
        except Exception as exc:  # a bug of ours: still one line, with a way to see more
            if os.environ.get("NNCERT_DEBUG"):
                raise
            click.echo(f"Error: internal error ({type(exc).__name__}: {exc}); set NNCERT_DEBUG=1 for details", err=True)
            sys.exit(EXIT_INTERNAL)

    def _argument_message(self, ctx, exc: ArgumentError) -> str:
        """The library names its argument ('T'); the user typed an option ('--horizon')."""
        command = self.get_command(ctx, ctx.invoked_subcommand) if ctx.invoked_subcommand else None
        wanted = PARAMETER_OF.get(exc.argument, exc.argument)
        for param in getattr(command, "params", ()):
            if param.name == wanted and isinstance(param, click.Option):
                return f"Invalid value for {param.get_error_hint(ctx)}: {exc.message}"
        return str(exc)


@click.group(cls=NNCertGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="nncert")
def main() -> None:
    """Certify a neural-network control policy in a linear feedback loop under persistent l-inf attack."""


for _module in (certify_cmd, bisect_cmd, attack_cmd, montecarlo_cmd, learn_cmd, batch_cmd):
    main.add_command(_module.command)
