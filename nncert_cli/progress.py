"""What a long computation does now, for whoever shows it (the CLI's status line).

The library names its stages, `report("bounding the residual, 1234 tiles")`, and never prints: a
caller that shows progress installs a callback with `reporting(callback)`, which receives each
stage as one line of text. Nested stages read as one line: inside `stage("iteration 3")`, that
report reaches the callback as "iteration 3: bounding the residual, 1234 tiles".

With no callback installed, `report` and `stage` cost one context-variable lookup. Reports from
inside a loop pass `often=True` and reach the callback at most every INTERVAL seconds, so that a
callback that redraws a terminal costs nothing measurable; every other report reaches it at once.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field

__all__ = ["INTERVAL", "report", "reporting", "stage"]

INTERVAL = 0.2  # seconds between two reports from inside a loop (often=True)


@dataclass
class _Clock:
    """When the callback last received a report (shared by every nested stage of one install)."""

    last: float = field(default_factory=lambda: -float("inf"))


@dataclass(frozen=True)
class _Reporter:
    callback: Callable[[str], None]
    prefix: str
    clock: _Clock

    def send(self, text: str, often: bool) -> None:
        now = time.monotonic()
        if often and now - self.clock.last < INTERVAL:
            return
        self.clock.last = now
        self.callback(self._joined(text))

    def within(self, name: str) -> _Reporter:
        return _Reporter(self.callback, self._joined(name), self.clock)

    def _joined(self, text: str) -> str:
        return f"{self.prefix}: {text}" if self.prefix else text


_current: ContextVar[_Reporter | None] = ContextVar("nncert_progress", default=None)


def report(text: str, *, often: bool = False) -> None:
    """Tell the installed callback (if any) what runs now.

    Parameters
    ----------
    text : str
        The stage, with its counts ("neuron splits, 56 domains").
    often : bool
        A report from inside a loop: dropped when the last one was under INTERVAL seconds ago.
    """
    reporter = _current.get()
    if reporter is not None:
        reporter.send(text, often)


@contextmanager
def stage(name: str) -> Iterator[None]:
    """Reports inside read as "name: ..."; `name` itself is reported on entry."""
    reporter = _current.get()
    if reporter is None:
        yield
        return
    reporter.send(name, False)
    token = _current.set(reporter.within(name))
    try:
        yield
    finally:
        _current.reset(token)


@contextmanager
def reporting(callback: Callable[[str], None]) -> Iterator[None]:
    """Install `callback` (it receives each stage as one line of text) for the code inside.

    Parameters
    ----------
    callback : callable
        Called with the stage's text; it should be quick (the CLI updates its status line).
    """
    token = _current.set(_Reporter(callback, "", _Clock()))
    try:
        yield
    finally:
        _current.reset(token)
