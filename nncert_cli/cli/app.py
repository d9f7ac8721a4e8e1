"""What every command shares: the two consoles, common options, output and progress.

Streams (the Unix convention): stdout carries the result, a table and its summary for people or,
with --json, exactly one JSON document; stderr carries progress (on a terminal only), warnings
and errors. `-o/--output FILE` writes the JSON document to FILE as well, whichever is printed.

Exit codes (cli/exits.py): 0 certified / no limit broken, 1 not certified, inconclusive or a
limit broken, 2 bad input (one `Error:` line on stderr), 3 an internal error (a bug).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click
from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from nncert_cli.errors import NNCertError
from nncert_cli.levels.bisection import parse_levels
from nncert_cli.progress import reporting
from nncert_cli.spec.loader import Spec, default_spec_path, load_spec

# Tables keep their shape in files and CI logs too (rich would fall back to 80 columns).
stdout = Console(width=None if sys.stdout.isatty() else 110)
stderr = Console(stderr=True, width=None if sys.stderr.isatty() else 110)


class AliasedOption(click.Option):
    """An option with old spellings that still parse but are not shown (`--T` for `--horizon`)."""

    def __init__(self, *args, hidden_aliases: tuple[str, ...] = (), **kwargs):
        names = list(args[0]) if args else []
        super().__init__([*names, *hidden_aliases], *args[1:], **kwargs)
        self.hidden_aliases = tuple(hidden_aliases)

    def _shown(self) -> list[str]:
        return [o for o in self.opts if o not in self.hidden_aliases]

    def get_help_record(self, ctx):
        opts, self.opts = self.opts, self._shown()
        try:
            return super().get_help_record(ctx)
        finally:
            self.opts = opts

    def get_error_hint(self, ctx) -> str:
        return " / ".join(f"'{o}'" for o in self._shown())


def spec_argument(f):
    return click.argument("spec", required=False, type=click.Path(dir_okay=True, path_type=Path))(f)


def w_option(f):
    return click.option(
        "--w", "w", type=float, default=None, help="Attack level w_inf, in the spec's units (overrides attack.w_inf)."
    )(f)


def target_option(verb: str):
    return click.option(
        "--target",
        default=None,
        help=f"Component to {verb}: an index of the watched signal, x[i], y[i], u[i] or a state name "
        "(default: every component with a limit; the worst one decides).",
    )


def plant_option(
    f=None, *, help: str = "Simulate the spec's linear plant or its nonlinear one (plant.dynamics or simulator)."
):
    """--plant linear|nonlinear; plant_option(help=...) for another help text."""
    from nncert_cli.loop.simulate import PLANTS

    def decorate(f):
        return click.option("--plant", type=click.Choice(PLANTS), default="linear", show_default=True, help=help)(f)

    return decorate if f is None else decorate(f)


CERTIFY_PLANT_HELP = (
    "Certify the spec's linear model, or its true nonlinear plant (plant.dynamics; the remainder "
    "of the linearisation is bounded over the certified set)."
)


def output_options(f):
    """--json (the document on stdout instead of the table) and -o/--output FILE (the document to FILE)."""
    f = click.option(
        "--output",
        "-o",
        "output",
        type=click.Path(dir_okay=False, path_type=Path),
        default=None,
        help="Write the JSON document to FILE (as well as the table, or the JSON with --json).",
    )(f)
    return click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout, nothing else.")(f)


class LimitsType(click.ParamType):
    """--xlim: '50', '10,20,50' or '10:100:10' (bisect); one number where `single` (certify).
    Both read it with the same parser, so a bad value reads the same in every command."""

    name = "limits"

    def __init__(self, single: bool = False):
        self.single = single

    def convert(self, value, param, ctx):
        if isinstance(value, (list, float)):
            return value
        try:
            levels = parse_levels(str(value))
        except ValueError as exc:
            self.fail(str(exc), param, ctx)
        if self.single:
            if len(levels) != 1:
                self.fail(f"expected one limit, got {len(levels)} ({value!r})", param, ctx)
            return levels[0]
        return levels


def resolve_spec(spec_path: Path | None, w: float | None = None) -> Spec:
    """Load SPEC (the shipped cart-pole when omitted); CLI options override the YAML."""
    spec = load_spec(spec_path if spec_path is not None else default_spec_path())
    if w is not None:
        spec = spec.with_w(w)
    return spec


def emit(doc: dict, *, as_json: bool, output: Path | None, render: Callable[[], None]) -> None:
    """The result: JSON to `output` when given; then JSON on stdout, or `render()` the table."""
    from nncert_cli.report import dumps

    text = dumps(doc)
    if output is not None:
        write_text(output, text + "\n", "--output")
    if as_json:
        click.echo(text)
    else:
        render()


def write_text(path: Path, text: str, option: str) -> None:
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise NNCertError(f"Invalid value for '{option}': cannot write {path} ({exc.strerror or exc})") from None


class Status:
    """A progress line on stderr (on a terminal only): what runs now, how long it has taken,
    and a bar where the number of steps is known. Off a terminal every call is a no-op.

    The line reads "description — stage": the description is the command's (update), the stage
    the library's (nncert_cli.progress, through `stage`), cleared when the description changes."""

    def __init__(self, progress: Progress | None, task, description: str = ""):
        self._progress, self._task, self._description = progress, task, description

    def update(
        self,
        description: str | None = None,
        *,
        advance: float = 0.0,
        total: float | None = None,
        completed: float | None = None,
    ) -> None:
        if self._progress is None:
            return
        if description is not None:
            self._description = description
        fields: dict[str, Any] = {"description": description, "total": total, "completed": completed}
        self._progress.update(self._task, advance=advance, **{k: v for k, v in fields.items() if v is not None})

    def stage(self, text: str) -> None:
        """Show the library's stage after the description (the callback of progress.reporting)."""
        if self._progress is not None:
            self._progress.update(self._task, description=f"{self._description} — {text}")

    @property
    def shown(self) -> str | None:
        """The line's text now (None off a terminal)."""
        if self._progress is None:
            return None
        return next(t.description for t in self._progress.tasks if t.id == self._task)


@contextmanager
def status(description: str, total: float | None = None) -> Iterator[Status]:
    """The status line (Status) while the block runs; on a terminal, the library's progress
    reports (nncert_cli.progress) show on it as well. Off a terminal nothing is installed."""
    console = stderr
    if not console.is_terminal:
        yield Status(None, None)
        return
    columns = (
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f}" if total is not None else ""),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True) as progress:
        line = Status(progress, progress.add_task(description, total=total), description)
        with reporting(line.stage):
            yield line


class Stopwatch:
    """Seconds since construction, for the timing line under a table."""

    def __init__(self):
        self.started = time.perf_counter()

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.started
