"""Where output goes and how it reads: tables on stdout, one JSON document with
--json, the same document in -o FILE, nothing on stderr off a terminal; numbers printed with the
digits that decide a verdict; one message for a bad --xlim everywhere; hidden old spellings."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nncert_cli.cli.render import fmt_against

REPO = Path(__file__).resolve().parents[2]
FAST = {
    "certify": ["--w", "1"],
    "bisect": ["--xlim", "50", "--method", "alg1", "--tol", "0.05"],
    "attack": ["--w", "2", "--horizon", "300"],
    "montecarlo": ["--w", "2", "--steps", "5000"],
}


def strict_json(text: str) -> dict:
    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def without_timing(text: str) -> str:
    """The table and summary without the run's timing line ('... in 0.17 s'), which varies."""
    return "\n".join(line for line in text.splitlines() if not line.rstrip().endswith(" s"))


def nncert(*args, cwd=None) -> subprocess.CompletedProcess:
    """The real entry point in a fresh process (stdout and stderr are pipes, not a terminal)."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-m", "nncert_cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=300,
        check=False,
    )


@pytest.mark.parametrize("command", sorted(FAST))
def test_table_on_stdout_json_alone_and_the_same_document_in_the_output_file(command, cli, case, tmp_path):
    table = cli(command, case, *FAST[command])
    assert table.exit_code in (0, 1), table.output
    assert table.stderr == ""  # no progress off a terminal, no timing line on stderr
    assert table.stdout.strip() and "{" not in table.stdout.splitlines()[0]
    out = tmp_path / f"{command}.json"
    as_json = cli(command, case, *FAST[command], "--json", "-o", out)
    assert as_json.exit_code == table.exit_code
    assert as_json.stderr == ""
    doc = strict_json(as_json.stdout)  # exactly one document: json.loads refuses trailing text
    assert doc["schema"] == f"nncert/{command}/v1"
    assert strict_json(out.read_text()) == doc
    # -o without --json: the table on stdout and the document in the file.
    out2 = tmp_path / f"{command}-2.json"
    both = cli(command, case, *FAST[command], "--output", out2)
    assert without_timing(both.stdout) == without_timing(table.stdout)
    assert strict_json(out2.read_text()) == doc


def test_unwritable_output_file_is_an_input_error(cli, case, tmp_path):
    result = cli("certify", case, "--json", "-o", tmp_path / "missing" / "x.json")
    assert result.exit_code == 2 and "Traceback" not in result.stderr
    assert result.stderr.startswith("Error: Invalid value for '--output': cannot write")
    plot = cli("bisect", case, "--xlim", "50", "--method", "alg1", "--plot", tmp_path / "missing" / "f.png")
    assert plot.exit_code == 2 and plot.stderr.startswith("Error: Invalid value for '--plot': cannot write")


def test_redirected_bisect_leaves_its_table_in_the_file(case, tmp_path):
    """`nncert bisect ... > res.txt` through a real process: the table is in the file."""
    target = tmp_path / "res.txt"
    with target.open("w") as fh:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        proc = subprocess.run(
            [sys.executable, "-m", "nncert_cli", "bisect", str(case), *FAST["bisect"]],
            stdout=fh,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            timeout=300,
        )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    text = target.read_text()
    assert "alg1 w*" in text and "limit" in text and "relative tolerance" in text
    assert "\x1b[" not in text  # no terminal colour codes in a file


@pytest.mark.parametrize("command", sorted(FAST))
def test_json_through_a_real_process_is_one_document(command, case):
    proc = nncert(command, case, *FAST[command], "--json")
    assert proc.returncode in (0, 1), proc.stderr
    assert proc.stderr == ""
    assert strict_json(proc.stdout)["schema"] == f"nncert/{command}/v1"


# ----------------------------------------------------------------------------- decisive digits
@pytest.mark.parametrize(
    "value,limit,shown",
    [
        (49.998, 50.0, "49.998"),  # 4 digits would read '50': touching the limit
        (49.99999, 50.0, "49.99999"),
        (50.0004, 50.0, "50.0004"),
        (50.0, 50.0, "50"),
        (12.345678, 50.0, "12.35"),  # far from the limit: the usual 4 digits
        (0.1203, None, "0.1203"),
    ],
)
def test_numbers_keep_the_digits_that_decide_against_the_limit(value, limit, shown):
    assert fmt_against(value, limit) == shown


def test_printed_peak_compares_with_the_printed_limit_as_the_numbers_do():
    for value in (49.9995, 49.99995, 50.00001, 49.0, 51.0, 1e-9 + 50.0, 50.0 - 1e-12):
        text = fmt_against(value, 50.0)
        assert (float(text) < 50.0) == (value < 50.0) and (float(text) > 50.0) == (value > 50.0), (value, text)


def test_attack_table_shows_a_peak_just_under_its_limit_with_its_digits(cli, case):
    """A limit placed just above the sign attack's peak: the table must not print 'peak 50, limit 50'."""
    doc = strict_json(cli("attack", case, "--w", "5", "--horizon", "300", "--json").stdout)
    peak = doc["max_deviation"]
    limited = case.parent / "limited.yaml"
    text = case.read_text().replace("theta: 50", f"theta: {peak * (1 + 4e-5)!r}")
    limited.write_text(text)
    result = cli("attack", limited, "--w", "5", "--horizon", "300")
    assert result.exit_code == 0, result.output
    summary = result.stdout.split("peak of |theta| ")[1]
    shown_peak, shown_limit = summary.split(" at step")[0], summary.split("limit ")[1].split(",")[0]
    assert float(shown_peak) < float(shown_limit), summary


def test_not_certified_table_says_last_iterate(cli, case):
    result = cli("certify", case, "--w", "40")
    assert result.exit_code == 1
    header = result.stdout.splitlines()[1]
    assert "last iterate" in header and "bound" not in header
    assert "no bound holds" in result.stdout
    assert "bound" in cli("certify", case, "--w", "1").stdout.splitlines()[1]


# ------------------------------------------------------------------------------ one --xlim message
@pytest.mark.parametrize("bad", ["abc", "0", "-1", "nan", ""])
def test_bad_xlim_reads_the_same_in_certify_and_bisect(bad, cli, case):
    messages = []
    for command in ("certify", "bisect"):
        result = cli(command, case, "--xlim", bad)
        assert result.exit_code == 2 and result.stdout == ""
        line = result.stderr.strip().splitlines()[-1]
        assert line.startswith("Error: Invalid value for '--xlim': ")
        messages.append(line)
    assert messages[0] == messages[1]


# ------------------------------------------------------------------------- option names, aliases
def test_horizon_has_its_old_spelling_hidden(cli, case):
    new = cli("attack", case, "--w", "2", "--horizon", "200", "--json")
    old = cli("attack", case, "--w", "2", "--T", "200", "--json")
    assert new.exit_code == 0 and new.stdout == old.stdout and strict_json(new.stdout)["T"] == 200
    help_text = cli("attack", "--help").stdout
    assert "--horizon" in help_text and "--T" not in help_text


def test_learn_horizon_has_its_old_spellings_hidden(cli, tmp_path):
    runs = [
        strict_json(
            cli("learn", "--episodes", 5, opt, 12, "--bootstrap", 3, "-o", tmp_path / f"{i}.yaml", "--json").stdout
        )
        for i, opt in enumerate(("--horizon", "--steps", "-T"))
    ]
    assert all(r["steps"] == 12 for r in runs)
    help_text = cli("learn", "--help").stdout
    assert "--horizon" in help_text and "-T" not in help_text and "--steps" not in help_text


def test_option_errors_name_the_option_typed(cli, case):
    for args, expect in (
        (["attack", case, "--target", "omega"], "Invalid value for '--target': expected a state name"),
        (["montecarlo", case, "--target", "u[4]"], "Invalid value for '--target': u[4] is out of range"),
        (["attack", case, "--w", "-1"], "Invalid value for '--w': expected a nonnegative number"),
        (["attack", case, "--horizon", "0"], "Invalid value for '--horizon'"),
        (["bisect", case, "--xlim", "50", "--method", "magic"], "Invalid value for '--method': unknown method"),
    ):
        result = cli(*args)
        assert result.exit_code == 2, (args, result.output)
        assert expect in result.stderr, (args, result.stderr)
        assert "\n" not in result.stderr.strip()


def test_bracketed_text_is_printed_not_taken_for_markup(cli, case):
    """rich reads '[sign]' as a style tag: the titles must escape it."""
    assert "nncert attack [sign]" in cli("attack", case, "--w", "2", "--horizon", "100").stdout
    assert "nncert montecarlo [uniform]" in cli("montecarlo", case, "--w", "2", "--steps", "2000").stdout
