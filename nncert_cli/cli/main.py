"""The `nncert` click group, and the one place errors become exit codes (codes in cli/exits.py).

The commands live one per module and import only cli/app.py. This module names them and imports
a command's module only when that command runs (or its own --help is asked for): `nncert --help`
and `nncert --version` load click and nothing of numpy, rich or the library.
"""

from __future__ import annotations

import importlib
import os
import sys

import click

from nncert_cli import __version__
from nncert_cli.cli.exits import EXIT_FAIL, EXIT_FAULT, EXIT_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED, PARAMETER_OF
from nncert_cli.errors import ArgumentError, FaultError, NNCertError

__all__ = ["main"]

# name -> (module defining `command`, the line `nncert --help` shows for it). The line is set on
# the command when its module loads, so this table is the only place it is written.
COMMANDS = {
    "attack": ("nncert_cli.cli.attack_cmd", "Designed attacks at one level: the peaks they reach."),
    "batch": ("nncert_cli.cli.batch_cmd", "Certify or attack many specs or policies at once."),
    "bisect": ("nncert_cli.cli.bisect_cmd", "The largest certified attack level, per limit and method."),
    "certify": ("nncert_cli.cli.certify_cmd", "Certify at one attack level: bounds that hold for ever."),
    "learn": ("nncert_cli.cli.learn_cmd", "Learn a plant and its model error from data."),
    "montecarlo": ("nncert_cli.cli.montecarlo_cmd", "Random persistent attacks: the peaks they reach."),
}


class InputError(click.ClickException):
    exit_code = EXIT_INPUT


class RunFault(click.ClickException):
    exit_code = EXIT_FAULT


class NNCertGroup(click.Group):
    def list_commands(self, ctx) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module, short_help = COMMANDS[name]
        command = importlib.import_module(module).command
        command.short_help = short_help
        return command

    def format_commands(self, ctx, formatter) -> None:
        # The listing reads the table, so `nncert --help` imports no command module.
        with formatter.section("Commands"):
            formatter.write_dl([(name, COMMANDS[name][1]) for name in self.list_commands(ctx)])

    def main(self, *args, **kwargs):
        # click prints usage errors over several lines; nncert promises one.
        try:
            return super().main(*args, standalone_mode=False, **kwargs) or 0
        except KeyboardInterrupt:  # outside click's own catch (e.g. while an error is reported)
            click.echo("Error: interrupted", err=True)
            sys.exit(EXIT_INTERRUPTED)
        except click.exceptions.Abort as exc:
            # click turns Ctrl-C into Abort; an interrupted run exits 130, like any interrupted program.
            if isinstance(exc.__context__, KeyboardInterrupt) or isinstance(exc.__cause__, KeyboardInterrupt):
                click.echo("Error: interrupted", err=True)
                sys.exit(EXIT_INTERRUPTED)
            click.echo("Error: aborted", err=True)
            sys.exit(EXIT_FAIL)
        except click.ClickException as exc:
            click.echo(f"Error: {' '.join(exc.format_message().split())}", err=True)
            sys.exit(exc.exit_code)

    def invoke(self, ctx):
        import numpy as np  # only once a command runs: --help and --version do without it

        try:
            # Overflow is detected and reported by value (inconclusive, or a NumericError);
            # numpy's RuntimeWarnings about it would only be noise on stderr.
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                return super().invoke(ctx)
        except ArgumentError as exc:
            raise InputError(" ".join(self._argument_message(ctx, exc).split())) from None
        except NNCertError as exc:
            raise InputError(" ".join(str(exc).split())) from None  # always one line
        except FaultError as exc:
            raise RunFault(" ".join(str(exc).split())) from None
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
