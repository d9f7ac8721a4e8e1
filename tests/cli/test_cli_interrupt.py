"""An interrupted run (Ctrl-C) exits 130 with one line, in every command; click's own Abort
(e.g. a declined prompt) keeps exit 1."""

from __future__ import annotations

import click
import pytest

from nncert_cli import api


@pytest.mark.parametrize("command, function", [("certify", "certify"), ("attack", "attack"), ("bisect", "bisect")])
def test_keyboard_interrupt_exits_130(cli, case, monkeypatch, command, function):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(api, function, interrupted)
    result = cli(command, case)
    assert result.exit_code == 130, (result.exit_code, result.output)
    assert result.stderr.strip().splitlines()[-1] == "Error: interrupted"
    assert result.stdout == ""


def test_an_abort_that_is_no_interrupt_still_exits_1(cli, case, monkeypatch):
    def declined(*args, **kwargs):
        raise click.exceptions.Abort()

    monkeypatch.setattr(api, "certify", declined)
    result = cli("certify", case)
    assert result.exit_code == 1 and result.stderr.strip() == "Error: aborted"
