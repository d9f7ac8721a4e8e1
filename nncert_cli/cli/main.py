"""The `nncert` click group, shared options, and the one place errors become exit codes.

Exit codes: 0 certified / safe, 1 not certified, inconclusive, or broken by an attack,
2 bad input (a one-line message on stderr, never a traceback), 3 an internal error.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click
from rich.console import Console

from nncert_cli import __version__
from nncert_cli.errors import NNCertError
from nncert_cli.spec import Spec, default_spec_path, load_spec

EXIT_OK, EXIT_FAIL, EXIT_INPUT, EXIT_INTERNAL = 0, 1, 2, 3

# Tables keep their shape in CI logs too (rich would fall back to 80 columns off a terminal).
stderr = Console(stderr=True, width=None if sys.stderr.isatty() else 110)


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
            return super().invoke(ctx)
        except NNCertError as exc:
            raise InputError(" ".join(str(exc).split())) from None  # always one line
        except (click.ClickException, click.exceptions.Exit, click.exceptions.Abort, SystemExit):
            raise
        except Exception as exc:  # a bug of ours: still one line, with a way to see more
            if os.environ.get("NNCERT_DEBUG"):
                raise
            click.echo(f"Error: internal error ({type(exc).__name__}: {exc}); set NNCERT_DEBUG=1 for details",
                       err=True)
            sys.exit(EXIT_INTERNAL)


@click.group(cls=NNCertGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="nncert")
def main() -> None:
    """Certify a ReLU control policy in a linear feedback loop under persistent l-inf attack."""


def spec_argument(f):
    return click.argument("spec", required=False, type=click.Path(dir_okay=True, path_type=Path))(f)


def target_option(verb: str):
    return click.option(
        "--target",
        default=None,
        help=f"Component to {verb}: an index of the watched signal, x[i], y[i], u[i] "
        "or a state name (default: the spec's watch).",
    )


def plant_option(f):
    from nncert_cli.simulate import PLANTS

    return click.option(
        "--plant",
        type=click.Choice(PLANTS),
        default="linear",
        show_default=True,
        help="Simulate the spec's linear plant or its nonlinear simulator.",
    )(f)


def resolve_spec(spec_path: Path | None, w: float | None = None) -> Spec:
    """Load SPEC (the shipped cart-pole when omitted); CLI options override the YAML."""
    spec = load_spec(spec_path if spec_path is not None else default_spec_path())
    if w is not None:
        spec = spec.with_w(w)
    return spec


def emit_json(doc: dict) -> None:
    from nncert_cli.report import dumps

    click.echo(dumps(doc))


def register() -> None:
    """Import the command modules: each adds its command to `main`."""
    from nncert_cli.cli import (  # noqa: F401
        attack_cmd,  # noqa: F401
        batch_cmd,  # noqa: F401
        bisect_cmd,
        certify_cmd,
        learn_cmd,  # noqa: F401
        montecarlo_cmd,  # noqa: F401
    )


register()
